"""``python -m pipeline <stage> ...``: every Snakemake rule runs one of these commands.

Each stage module defines ``add_arguments(parser)`` and ``run(args)``; modules are imported
only when their stage runs, so ``--help`` stays fast and one broken stage does not break all.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from pipeline import PipelineError, __version__

# stage -> (module, one-line help)
STAGES: dict[str, tuple[str, str]] = {
    "prepare_lego": ("pipeline.lego", "Lego (NeRF-synthetic) folder/archive/URL -> Lego-style dataset"),
    "demo_video": ("pipeline.synthetic", "render the synthetic demo scene into a video with known cameras"),
    "extract_frames": ("pipeline.video", "video or photo folder -> sharp, evenly spaced frames + frames.json"),
    "sfm": ("pipeline.sfm", "frames -> COLMAP sparse model (pycolmap): intrinsics and poses"),
    "to_transforms": ("pipeline.transforms", "COLMAP model -> Lego-style transforms_{train,val,test}.json"),
    "train": ("pipeline.train", "Lego-style dataset -> trained radiance field (checkpoint + log)"),
    "evaluate": ("pipeline.evaluate", "checkpoint -> PSNR/SSIM on the test views, their renders and depth maps"),
    "render_video": ("pipeline.render_video", "checkpoint -> video of novel views along evaluate.path"),
    "scene_report": ("pipeline.scene_report", "scores + video + training log -> results/<scene>/ with report.html"),
    "export": ("pipeline.export", "checkpoint -> coloured mesh (PLY, GLB), dense point cloud, cameras"),
    "view": (
        "pipeline.viewer",
        "trained scene -> a local web viewer (cameras, sparse points, the field rendered live)",
    ),
    "fit_image": ("pipeline.image2d", "fit a 2D image with an MLP on encoded pixel coordinates (one variant)"),
    "report": ("pipeline.experiments", "tables and plots of the 2D-fit variants or the NeRF ablation"),
}


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The config flags every stage that reads settings shares."""
    group = parser.add_argument_group("configuration")
    group.add_argument(
        "--config", dest="config_file", metavar="FILE", help="YAML file merged over workflow/config.yaml"
    )
    group.add_argument("--config-json", metavar="JSON", help="settings as JSON (what the rules pass)")
    group.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one key, e.g. --set train.iterations=100 (repeatable)",
    )
    group.add_argument("--scene", default=None, help="apply the `scenes:` overrides of this scene")


def thread_count(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """``--threads N`` of the stages that run torch on the CPU (see :func:`use_threads`)."""
    parser.add_argument(
        "--threads",
        type=thread_count,
        default=None,
        metavar="N",
        help="CPU threads for torch (the workflow passes its rule's threads, which --cores caps; "
        "default: torch's own, every core). Training's last bits depend on it",
    )


def add_model_stage_arguments(parser: argparse.ArgumentParser, data_help: str, out_help: str) -> None:
    """The flags of a stage that reads a trained model and its dataset (evaluate, render_video,
    export): ``--model``, ``--data``, ``--out``, ``--threads``, ``--no-progress`` and the config."""
    parser.add_argument("--model", required=True, help="model.pt written by the train stage")
    parser.add_argument("--data", required=True, help=data_help)
    parser.add_argument("--out", required=True, help=out_help)
    add_threads_argument(parser)
    parser.add_argument("--no-progress", action="store_true")
    add_config_arguments(parser)


def start_model_stage(args: argparse.Namespace, stage: str) -> dict:
    """Apply ``--threads``, check that ``--model`` exists; returns the settings."""
    use_threads(args)
    if not Path(args.model).exists():
        raise PipelineError(stage, f"{args.model} does not exist: run the train stage first")
    return settings_from_args(args)


def use_threads(args: argparse.Namespace) -> None:
    """Apply ``--threads`` before any torch work: Snakemake runs several jobs side by side on
    the cores it was given, and each must stay within its rule's share."""
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)


def settings_from_args(args: argparse.Namespace) -> dict:
    from pipeline import config

    return config.resolve(args.config_file, args.config_json, args.overrides, args.scene)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline",
        description="Phone video -> camera poses -> radiance field -> novel views.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="stages:\n" + "\n".join(f"  {name:<15} {text}" for name, (_, text) in STAGES.items()),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("stage", choices=list(STAGES), metavar="stage", help="one of the stages below")
    return parser


def stage_parser(stage: str) -> tuple[argparse.ArgumentParser, object]:
    """The argument parser of one stage and its module (imported now)."""
    module_name, text = STAGES[stage]
    module = importlib.import_module(module_name)
    sub = argparse.ArgumentParser(prog=f"python -m pipeline {stage}", description=text)
    module.add_arguments(sub)
    return sub, module


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not argv or argv[0].startswith("-"):
        parser.parse_args(argv or ["--help"])
        return 0
    stage = argv[0]
    if stage not in STAGES:
        parser.parse_args(argv[:1])  # prints the choices and exits 2
    sub, module = stage_parser(stage)
    args = sub.parse_args(argv[1:])
    try:
        module.run(args)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        # Disk full, permissions, a path that is a file: one line, not a traceback from deep down.
        where = f" {exc.filename}" if exc.filename else ""
        print(
            f"error: [{stage}] cannot access{where}: {exc.strerror or exc}. Check that the folder "
            "exists, is writable and the disk has space.",
            file=sys.stderr,
        )
        return 1
    return 0
