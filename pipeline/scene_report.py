"""Stage ``scene_report``: the scores, the video and the training log -> ``results/<scene>/``.

Writes ``results/<scene>/`` as one unit (built in a temporary folder, then renamed): what the
evaluate stage wrote (``metrics.json``, ``renders/``, ``depth/``, ``run.json``), what
render_video wrote (``video.mp4``, ``video.json``), a copy of ``train_log.csv`` and
``report.html``, one page with all of it plus the cameras and, for captures, the frame selection
and SfM statistics (:mod:`pipeline.report`). The stages' files are hard links where the file
system allows (the renders are not stored twice), copies elsewhere; every stage replaces its
files rather than editing them, so a link never changes under the other name.
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

from pipeline import PipelineError
from pipeline.io import atomic_dir
from pipeline.records import VIDEO_RECORD, read_metrics, read_video
from pipeline.report import write_report

STAGE = "scene_report"


def scene_report(
    eval_dir: str | Path,
    video_dir: str | Path | None,
    out_dir: str | Path,
    *,
    train_log: str | Path | None = None,
    data_dir: str | Path | None = None,
    frames_json: str | Path | None = None,
    sfm_json: str | Path | None = None,
    points_ply: str | Path | None = None,
    benchmarks: list[str | Path] | None = None,
) -> Path:
    """Put ``eval_dir`` (evaluate's folder), ``video_dir`` (render_video's, or None) and
    ``train_log`` together in ``out_dir`` with its report.html; returns the page's path.

    ``data_dir`` (the dataset, for the camera plot), ``frames_json``, ``sfm_json``, ``points_ply``
    (a capture's extract_frames and sfm outputs) and ``benchmarks`` (Snakemake's benchmark files of
    the stages before this one) only feed the page.
    """
    eval_dir = Path(eval_dir)
    metrics = read_metrics(eval_dir / "metrics.json", STAGE)
    video = read_video(Path(video_dir) / VIDEO_RECORD, STAGE) if video_dir is not None else None
    with atomic_dir(out_dir) as tmp:
        link_tree(eval_dir, tmp)
        if video_dir is not None:
            link_tree(Path(video_dir), tmp)
        if train_log is not None:
            shutil.copyfile(train_log, tmp / "train_log.csv")
        write_report(
            tmp,
            metrics,
            tmp / "train_log.csv" if train_log is not None else None,
            video=video,
            data_dir=data_dir,
            frames_json=frames_json,
            sfm_json=sfm_json,
            points_ply=points_ply,
            benchmarks=benchmarks,
            title=Path(out_dir).name,
        )
    return Path(out_dir) / "report.html"


def link_tree(src: Path, dst: Path) -> None:
    """Every file under ``src`` at the same place under ``dst``: a hard link, else a copy. A
    name ``dst`` already holds is an error (two stages wrote the same file). Hidden files are
    not the stages' (Snakemake marks a folder output with ``.snakemake_timestamp``)."""
    for root, _, files in os.walk(src):
        target = dst / Path(root).relative_to(src)
        target.mkdir(parents=True, exist_ok=True)
        for name in (f for f in files if not f.startswith(".")):
            if (target / name).exists():
                raise PipelineError(STAGE, f"{Path(root) / name}: {target / name} came from another stage already")
            try:
                os.link(Path(root) / name, target / name)
            except OSError:  # another file system, or one without hard links
                shutil.copy2(Path(root) / name, target / name)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--eval", dest="eval_dir", required=True, help="the evaluate stage's folder (metrics.json)")
    parser.add_argument("--video", dest="video_dir", default=None, help="the render_video stage's folder (video.json)")
    parser.add_argument("--out", required=True, help="results folder to write (replaced as a whole)")
    parser.add_argument("--train-log", default=None, help="train_log.csv to copy beside the metrics and plot")
    parser.add_argument("--data", default=None, help="the dataset folder, for the camera plot")
    parser.add_argument("--frames-json", default=None, help="a capture's frames.json (extract_frames)")
    parser.add_argument("--sfm-json", default=None, help="a capture's colmap/sfm.json (sfm)")
    parser.add_argument("--points-ply", default=None, help="a capture's sparse points, colmap/points3D.ply")
    parser.add_argument(
        "--benchmark",
        dest="benchmarks",
        action="append",
        default=[],
        metavar="TSV",
        help="a Snakemake benchmark file of an earlier stage of the scene (repeatable)",
    )


def run(args: argparse.Namespace) -> None:
    for given, stage in ((args.eval_dir, "evaluate"), (args.video_dir, "render_video")):
        if given is not None and not Path(given).is_dir():
            raise PipelineError(STAGE, f"{given} is not a folder: run the {stage} stage first")
    if args.train_log is not None and not Path(args.train_log).exists():
        raise PipelineError(STAGE, f"{args.train_log} does not exist: run the train stage first")
    page = scene_report(
        args.eval_dir,
        args.video_dir,
        args.out,
        train_log=args.train_log,
        data_dir=args.data,
        frames_json=args.frames_json,
        sfm_json=args.sfm_json,
        points_ply=args.points_ply,
        benchmarks=args.benchmarks,
    )
    print(f"[{STAGE}] {args.out}: scores, renders, video and {page.name}")
