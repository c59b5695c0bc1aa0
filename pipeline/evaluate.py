"""Stage ``evaluate``: a trained model -> PSNR/SSIM on the test split, renders and a video.

Writes ``results/<scene>/`` as one unit (built in a temporary folder, then renamed):
``metrics.json``, ``renders/<view>.png`` (prediction | ground truth), ``depth/<view>.png``,
``video.mp4`` (novel views along ``evaluate.path``: an orbit, the capture's own path or a
nerfstudio camera_path.json), a copy of ``train_log.csv``, ``run.json`` (the
versions and full settings the result was made with) and ``report.html`` (one page with all
of it, plus the cameras and, for captures, the frame selection and SfM statistics; see
:mod:`pipeline.report`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from matplotlib import colormaps

from pipeline import PipelineError, __version__, appearance, camera_path
from pipeline.checkpoint import load_state, model_from_state, pick_device
from pipeline.config import STAGE_KEYS
from pipeline.dataset import load_split, read_split
from pipeline.io import atomic_dir, to_uint8, write_json
from pipeline.metrics import psnr, ssim
from pipeline.progress import bar
from pipeline.provenance import runtime, versions
from pipeline.records import MetricsRecord, check_run
from pipeline.render import render_image
from pipeline.report import StageClock, write_report

STAGE = "evaluate"
# zlib level of the render and depth PNGs: a Lego render|truth PNG took 60 ms at Pillow's default
# (6) and 33 ms at 1, 11 % larger (208 -> 231 kB); evaluate writes 400 of them.
PNG_LEVEL = 1


def colorize_depth(depth: np.ndarray, acc: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 turbo image; empty pixels (low opacity) white."""
    norm = np.clip((depth / np.maximum(acc, 1e-6) - near) / (far - near), 0.0, 1.0)
    rgb = colormaps["turbo"](1.0 - norm)[..., :3]  # near is warm
    rgb = rgb * acc[..., None] + (1.0 - acc[..., None])
    return to_uint8(rgb)


def view_name(file_path: str) -> str:
    return Path(file_path).stem


def evaluate(
    model_path: str | Path,
    data_dir: str | Path,
    out_dir: str | Path,
    settings: dict,
    *,
    train_log: str | Path | None = None,
    progress: bool = True,
    frames_json: str | Path | None = None,
    sfm_json: str | Path | None = None,
    points_ply: str | Path | None = None,
    benchmarks: list[str | Path] | None = None,
) -> dict:
    """Render the test split's every ``evaluate.every``-th view; write ``out_dir`` atomically.

    ``frames_json``, ``sfm_json``, ``points_ply`` (a capture's extract_frames and sfm outputs)
    and ``benchmarks`` (Snakemake's benchmark files of the stages before this one) only feed the
    report, which adds this stage's own time and peak memory as measured here.
    """
    clock = StageClock(STAGE)  # Snakemake writes this stage's benchmark file only after it ends
    cfg = settings["evaluate"]
    device = pick_device(settings["device"])
    state = load_state(Path(model_path))
    model = model_from_state(state, model_path).to(device).eval()
    split = load_test_split(data_dir, settings, state)
    render = render_options(settings, device)
    with atomic_dir(out_dir) as tmp:
        per_view, render_seconds = score_test_views(model, split, cfg, render, tmp, progress)
        video = render_video(model, split, cfg, render, data_dir, settings["downscale"], tmp)
        if train_log is not None and Path(train_log).exists():
            shutil.copyfile(train_log, tmp / "train_log.csv")
        metrics = metrics_record(per_view, render_seconds, split, cfg, state, model, video)
        # Checked before writing: a key the readers would refuse is a bug here, not a stale file.
        MetricsRecord.from_json(metrics, tmp / "metrics.json", STAGE, writing=True)
        write_json(tmp / "metrics.json", metrics)
        run = check_run(run_record(state, settings, device), tmp / "run.json", STAGE, writing=True)
        write_json(tmp / "run.json", run)
        # Written inside the same temporary folder, so the page and what it shows appear together.
        write_report(
            tmp,
            metrics,
            tmp / "train_log.csv" if (tmp / "train_log.csv").exists() else None,
            data_dir=data_dir,
            frames_json=frames_json,
            sfm_json=sfm_json,
            points_ply=points_ply,
            benchmarks=benchmarks,
            current_stage=clock.row(),
            title=Path(out_dir).name,
        )
    return metrics


def render_options(settings: dict, device) -> dict:
    """The keyword arguments of :func:`pipeline.render.render_image` for a test view, from the
    settings (``evaluate.samples``, ``evaluate.chunk``, ``background``)."""
    return dict(
        num_samples=settings["evaluate"]["samples"],
        background=1.0 if settings["background"] == "white" else 0.0,
        chunk=settings["evaluate"]["chunk"],
        device=device,
    )


def load_test_split(data_dir, settings: dict, state: dict):
    """The test split at the settings' size (a note when the model was trained at another)."""
    split = load_split(
        data_dir, "test", settings["downscale"], settings["background"], settings["near"], settings["far"]
    )
    if [split.height, split.width] != list(state["image_size"]):
        print(f"[evaluate] note: trained at {state['image_size']}, evaluating at {[split.height, split.width]}")
    return split


def score_test_views(model, split, cfg: dict, render: dict, out: Path, progress: bool):
    """Render every ``evaluate.every``-th test view, score it, write its render beside the
    ground truth and its depth map under ``out``; returns (per-view rows, seconds per render).

    A view's scores and PNGs are made in a second thread while the next view renders (~0.2 s
    a Lego view of mostly single-threaded encoding and filtering that would otherwise leave a
    core idle); at most two views wait there, so memory stays flat.
    """
    (out / "renders").mkdir()
    (out / "depth").mkdir()
    pending, render_seconds = [], []
    with ThreadPoolExecutor(1) as finisher:
        for i in bar(range(0, len(split), cfg["every"]), desc="evaluate", disable=not progress):
            t0 = time.perf_counter()
            rendered = render_image(
                model, split.height, split.width, split.K[i], split.c2w[i], split.near, split.far, **render
            )
            render_seconds.append(time.perf_counter() - t0)
            pred, gt = rendered["rgb"].numpy(), split.images[i].numpy()
            extra = {}
            if appearance.has_codes(model):  # per-image codes: also score a fitted code (pipeline/appearance.py)
                extra = appearance.appearance_scores(model, pred, split, i, render, cfg["ssim"])
            if len(pending) >= 2:
                pending[-2].result()  # (raises here what failed there)
            pending.append(
                finisher.submit(
                    finish_view, out, view_name(split.names[i]), pred, gt, rendered, split, cfg["ssim"], extra
                )
            )
        per_view = [p.result() for p in pending]
    return per_view, render_seconds


def finish_view(out: Path, name: str, pred, gt, rendered: dict, split, with_ssim: bool, extra: dict) -> dict:
    """Score one rendered test view and write its PNGs: its row of metrics.json's ``per_view``."""
    row = {"view": name, "psnr": psnr(pred, gt)}
    if with_ssim:
        row["ssim"] = ssim(pred, gt)
    row.update(extra)
    iio.imwrite(out / "renders" / f"{name}.png", to_uint8(np.concatenate([pred, gt], axis=1)), compress_level=PNG_LEVEL)
    depth = colorize_depth(rendered["depth"].numpy(), rendered["acc"].numpy(), split.near, split.far)
    iio.imwrite(out / "depth" / f"{name}.png", depth, compress_level=PNG_LEVEL)
    return row


def render_video(model, split, cfg: dict, render: dict, data_dir, downscale: int, out: Path) -> dict | None:
    """video.mp4 along ``evaluate.path`` (None: ``video_frames`` is 0); returns what it shows."""
    if cfg["video_frames"] <= 0:
        return None
    cameras = video_cameras(cfg, split, data_dir, downscale)
    write_video(out / "video.mp4", model, split, cameras, render)
    return {
        "path": cameras["path"],
        "frames": len(cameras["poses"]),
        "fps": cameras["fps"],
        "size": [cameras["height"], cameras["width"]],
    }


def metrics_record(
    per_view: list[dict], render_seconds: list[float], split, cfg: dict, state: dict, model, video: dict | None
) -> dict:
    """The contents of metrics.json."""
    return {
        "psnr": float(np.mean([r["psnr"] for r in per_view])),
        "ssim": float(np.mean([r["ssim"] for r in per_view])) if cfg["ssim"] else None,
        "num_views": len(per_view),
        "views": [r["view"] for r in per_view],
        "test_views_total": len(split),
        "every": cfg["every"],
        "per_view": per_view,
        "image_size": [split.height, split.width],
        "model": state["model_name"],
        "iterations": int(state["step"]),
        "train_seconds": float(state["seconds"]),
        "render_seconds_per_view": float(np.mean(render_seconds)),
        **model.sampling(cfg["samples"]),
        "appearance": appearance.summary(per_view),  # None without per-image codes
        "video": video,  # which camera path video.mp4 follows (None: no video)
        "ssim_settings": "11x11 Gaussian window, sigma 1.5 (mip-NeRF)",
        "lpips": None,  # needs network weights from the internet; not computed
        "pipeline_version": __version__,
        "torch_version": torch.__version__,
    }


def run_record(state: dict, settings: dict, device) -> dict:
    """The contents of run.json: what this result was made with (versions, both stages' settings)."""
    return {
        "versions": versions(),
        "train_settings": json.loads(state["settings"]) if "settings" in state else None,
        # what this stage read (the training's own settings are above, from the checkpoint)
        "evaluate_settings": {key: settings[key] for key in STAGE_KEYS["evaluate"]},
        "model_spec": state["model_spec"],
        # threads, device, CUDA/cuDNN: what else decides the weights' last bits (provenance.py)
        "train_runtime": state.get("runtime"),
        "evaluate_runtime": runtime(device),
    }


def video_scale(setting, downscale: int) -> float:
    """The video's size relative to the scored views (``evaluate.video_scale``); ``auto``: the
    stored frames' size, undoing ``downscale`` (a capture scored at half size still gets a
    full-size video)."""
    return float(downscale) if setting == "auto" else float(setting)


def video_cameras(cfg: dict, split, data_dir: str | Path, downscale: int = 1) -> dict:
    """The cameras of the video (``evaluate.path``, see :mod:`pipeline.camera_path`): ``path``
    (what was rendered), ``poses`` (F, 4, 4), ``K`` (F, 3, 3), ``height``, ``width``, ``fps``,
    at ``evaluate.video_scale`` × the scored views' size."""
    choice = camera_path.choose_path(cfg["path"], split.unbounded)
    scale = video_scale(cfg["video_scale"], downscale)
    height, width = max(2, round(split.height * scale)), max(2, round(split.width * scale))
    K = split.K[0].numpy().astype(np.float64).copy()
    K[0] *= width / split.width  # as the loader scales K with its images
    K[1] *= height / split.height
    frames, fps = cfg["video_frames"], float(cfg["video_fps"])
    if choice == "orbit":
        poses, Ks = camera_path.orbit(split.c2w[:, :3, 3].numpy(), K, frames, cfg["video_elevation_deg"])
    elif choice == "capture":
        poses, Ks = camera_path.along_capture(capture_cameras(data_dir), K, frames)
    else:
        poses, Ks, width, file_fps = camera_path.read_camera_path(choice, height)
        fps = file_fps or fps
    return {"path": choice, "poses": poses, "K": Ks, "height": height, "width": width, "fps": fps}


def capture_cameras(data_dir: str | Path) -> np.ndarray:
    """(N, 4, 4) every camera of the train and test splits, in capture (file name) order."""
    named = {}
    for split_name in ("train", "test"):
        cams = read_split(data_dir, split_name)
        for frame, c2w in zip(cams.frames, cams.c2w):
            named[str(frame.get("file_path"))] = c2w
    return np.stack([named[k] for k in sorted(named)])


def write_video(path: Path, model, split, cameras: dict, render: dict) -> None:
    """Render ``cameras`` (:func:`video_cameras`) into an H.264 video."""
    frames = []
    for c2w, K in bar(list(zip(cameras["poses"], cameras["K"])), desc="video", leave=False):
        out = render_image(
            model,
            cameras["height"],
            cameras["width"],
            torch.from_numpy(K).float(),
            torch.from_numpy(c2w).float(),
            split.near,
            split.far,
            **render,
        )
        frames.append(to_uint8(out["rgb"].numpy()))
    # H.264 wants even sizes; pad by edge replication rather than resample.
    h, w = frames[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    frames = [np.pad(f, pad, mode="edge") for f in frames]
    iio.imwrite(path, np.stack(frames), fps=cameras["fps"], codec="libx264", macro_block_size=1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments, add_threads_argument

    parser.add_argument("--model", required=True, help="model.pt written by the train stage")
    parser.add_argument("--data", required=True, help="Lego-style dataset folder (transforms_test.json)")
    parser.add_argument("--out", required=True, help="results folder to write (replaced as a whole)")
    parser.add_argument("--train-log", default=None, help="train_log.csv to copy beside the metrics")
    report = parser.add_argument_group("report (optional inputs of report.html)")
    report.add_argument("--frames-json", default=None, help="a capture's frames.json (extract_frames)")
    report.add_argument("--sfm-json", default=None, help="a capture's colmap/sfm.json (sfm)")
    report.add_argument("--points-ply", default=None, help="a capture's sparse points, colmap/points3D.ply")
    report.add_argument(
        "--benchmark",
        dest="benchmarks",
        action="append",
        default=[],
        metavar="TSV",
        help="a Snakemake benchmark file of an earlier stage of the scene (repeatable)",
    )
    add_threads_argument(parser)
    parser.add_argument("--no-progress", action="store_true")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args, use_threads

    use_threads(args)
    if not Path(args.model).exists():
        raise PipelineError(STAGE, f"{args.model} does not exist: run the train stage first")
    metrics = evaluate(
        args.model,
        args.data,
        args.out,
        settings_from_args(args),
        train_log=args.train_log,
        progress=not args.no_progress,
        frames_json=args.frames_json,
        sfm_json=args.sfm_json,
        points_ply=args.points_ply,
        benchmarks=args.benchmarks,
    )
    print(
        f"[evaluate] PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']}, {metrics['num_views']} views -> {args.out}"
    )
