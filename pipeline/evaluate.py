"""Stage ``evaluate``: a trained model -> PSNR/SSIM on the test split and its renders.

Writes ``results/eval/<scene>/`` as one unit (built in a temporary folder, then renamed):
``metrics.json``, ``renders/<view>.png`` (prediction | ground truth), ``depth/<view>.png`` and
``run.json`` (the versions and full settings the result was made with). The video of novel
views is stage ``render_video`` (:mod:`pipeline.render_video`); stage ``scene_report``
(:mod:`pipeline.scene_report`) puts both and the report page together in ``results/<scene>/``.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch
from matplotlib import colormaps

from pipeline import PipelineError, __version__, appearance
from pipeline.checkpoint import load_state, model_from_state, pick_device
from pipeline.config import STAGE_KEYS
from pipeline.dataset import load_split
from pipeline.io import atomic_dir, to_uint8, write_json
from pipeline.metrics import psnr, ssim
from pipeline.progress import bar
from pipeline.provenance import runtime, versions
from pipeline.records import MetricsRecord, check_run
from pipeline.render import render_image

STAGE = "evaluate"
# How the render and depth PNGs are encoded (evaluate writes 400 for Lego): zlib level 1, every
# row "up"-filtered, run-length matches. A Lego render|truth PNG: 60 ms at Pillow's defaults (level
# 6, each row's filter chosen by trying all five), 26 ms at level 1, 13 ms and 4 % smaller (249 kB)
# so; its depth PNG 10 -> 4 ms (62 kB). Lossless whatever the settings.
PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP,
    cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
]  # fmt: skip


def colorize_depth(depth: np.ndarray, acc: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 turbo image; empty pixels (low opacity) white."""
    norm = np.clip((depth / np.maximum(acc, 1e-6) - near) / (far - near), 0.0, 1.0)
    rgb = colormaps["turbo"](1.0 - norm)[..., :3]  # near is warm
    rgb = rgb * acc[..., None] + (1.0 - acc[..., None])
    return to_uint8(rgb)


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as a PNG (``PNG_PARAMS``); its folder is the stage's
    temporary output, so the file needs no atomic write of its own."""
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), PNG_PARAMS)  # OpenCV: BGR
    if not ok:
        raise PipelineError(STAGE, f"could not encode {path.name} as PNG ({rgb.shape} {rgb.dtype})")
    path.write_bytes(data.tobytes())


def view_name(file_path: str) -> str:
    return Path(file_path).stem


def evaluate(
    model_path: str | Path, data_dir: str | Path, out_dir: str | Path, settings: dict, *, progress: bool = True
) -> dict:
    """Render the test split's every ``evaluate.every``-th view, score it; write ``out_dir``
    atomically; returns metrics.json's content."""
    cfg = settings["evaluate"]
    device = pick_device(settings["device"])
    state = load_state(Path(model_path))
    model = model_from_state(state, model_path).to(device).eval()
    split = load_test_split(data_dir, settings, state)
    render = render_options(settings, device)
    with atomic_dir(out_dir) as tmp:
        per_view, render_seconds = score_test_views(model, split, cfg, render, tmp, progress)
        metrics = metrics_record(per_view, render_seconds, split, cfg, state, model)
        # Checked before writing: a key the readers would refuse is a bug here, not a stale file.
        MetricsRecord.from_json(metrics, tmp / "metrics.json", STAGE, writing=True)
        write_json(tmp / "metrics.json", metrics)
        run = check_run(run_record(state, settings, device), tmp / "run.json", STAGE, writing=True)
        write_json(tmp / "run.json", run)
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


def load_test_split(data_dir, settings: dict, state: dict, stage: str = STAGE):
    """The test split at the settings' size (a note when the model was trained at another)."""
    split = load_split(
        data_dir, "test", settings["downscale"], settings["background"], settings["near"], settings["far"]
    )
    if [split.height, split.width] != list(state["image_size"]):
        print(f"[{stage}] note: trained at {state['image_size']}, evaluating at {[split.height, split.width]}")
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
    write_png(out / "renders" / f"{name}.png", to_uint8(np.concatenate([pred, gt], axis=1)))
    depth = colorize_depth(rendered["depth"].numpy(), rendered["acc"].numpy(), split.near, split.far)
    write_png(out / "depth" / f"{name}.png", depth)
    return row


def metrics_record(per_view: list[dict], render_seconds: list[float], split, cfg: dict, state: dict, model) -> dict:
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_model_stage_arguments

    add_model_stage_arguments(
        parser,
        "Lego-style dataset folder (transforms_test.json)",
        "folder to write the scores and renders in (replaced as a whole)",
    )


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import start_model_stage

    settings = start_model_stage(args, STAGE)
    metrics = evaluate(args.model, args.data, args.out, settings, progress=not args.no_progress)
    print(
        f"[evaluate] PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']}, {metrics['num_views']} views -> {args.out}"
    )
