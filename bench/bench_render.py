"""Render time per view and peak memory of a trained model.

    python bench/bench_render.py --model results/train/lego/model.pt          # 10 test views
    python bench/bench_render.py --model run/model.pt --views 200 --threads 2
    python bench/bench_render.py --model results/train/kitchen/model.pt --data data/kitchen
    python bench/bench_render.py --model results/train/colosseum/model.pt --data data/colosseum --appearance
    python bench/bench_render.py --model results/train/lego/model.pt --views 4 --threads 1 --profile  # its time

Renders test views at full size exactly as ``evaluate`` does (``render_image``, the config's
``evaluate.chunk``), and prints seconds per view (mean, min, max), this process's peak
resident memory and, for models that count their work (their outputs' ``counts``: the fast model), the
samples per pixel: density samples the march kept and samples that got a colour. Those two
numbers are what a view costs, whatever the machine: an unbounded capture has something in
every pixel, so its pixels cost more than Lego's, whose background rays end empty. The first
render is timed apart: it builds what the model caches for rendering (the summed density
volume, the dilated mask, the baked appearance features), once per ``evaluate`` run.
With ``--appearance`` (a model with per-image codes), it also times what ``evaluate`` adds per
view for the appearance protocol (:func:`pipeline.appearance.appearance_scores`: the code fitted
on the left half, the right half rendered with it). Training's peak memory: run the train stage
under ``/usr/bin/time -v``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from contextlib import nullcontext
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning threads on a shared CPU

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from profiling import phase_table, top_operators  # noqa: E402  (bench/profiling.py)

from pipeline import appearance, config  # noqa: E402
from pipeline.checkpoint import (  # noqa: E402
    load_state,
    model_from_state,  # noqa: E402
    pick_device,
)
from pipeline.dataset import load_split  # noqa: E402
from pipeline.evaluate import render_options  # noqa: E402
from pipeline.metrics import psnr  # noqa: E402
from pipeline.render import render_image  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "nerf_synthetic" / "lego"
# The record_function labels of a render (pipeline/models/tensorf.py; the march's parts, within
# tensorf.march, from pipeline/occupancy.py).
PHASES = (
    "tensorf.march",
    "occupancy.skip_empty",
    "occupancy.lookup",
    "occupancy.sigma",
    "tensorf.density",
    "tensorf.colour",
    "tensorf.composite",
)


class Counted(torch.nn.Module):
    """The model, adding up the ``counts`` of its outputs (density samples, coloured samples,
    rays) per call (from several rendering threads: render_rays' workers)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model
        self.counts = [0, 0, 0]
        self.lock = threading.Lock()

    def forward(self, *args, **kwargs):
        out = self.model(*args, **kwargs)
        with self.lock:
            for i, c in enumerate(out.get("counts", (0, 0, 0))):
                self.counts[i] += c
        return out


def render_views(model, split, indices: list[int], render: dict, with_appearance: bool, cfg: dict):
    """Render the test views ``indices`` as evaluate does: (seconds, PSNR, appearance-protocol
    seconds) per view."""
    seconds, scores, fit_seconds = [], [], []
    for i in indices:
        t0 = time.perf_counter()
        out = render_image(
            model,
            split.height,
            split.width,
            split.K[i],
            split.c2w[i],
            split.near,
            split.far,
            **render,
        )
        seconds.append(time.perf_counter() - t0)
        scores.append(psnr(out["rgb"].numpy(), split.images[i].numpy()))
        if with_appearance and appearance.has_codes(model.model):
            t0 = time.perf_counter()
            appearance.appearance_scores(model.model, out["rgb"].numpy(), split, i, render, cfg["ssim"])
            fit_seconds.append(time.perf_counter() - t0)
    return seconds, scores, fit_seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="model.pt written by the train stage")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--views", type=int, default=10, help="number of test views, evenly spread")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--appearance", action="store_true", help="also time the appearance protocol per view")
    p.add_argument(
        "--profile",
        action="store_true",
        help="also print where a view's time goes (torch.profiler; CPU time summed over threads: "
        "--threads 1 shows one core's work). The chunks then render one after another on this "
        "thread: the profiler does not see render_rays' worker threads",
    )
    p.add_argument("--top", type=int, default=12, help="operators to list with --profile")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    settings = config.resolve(overrides=args.set)
    device = pick_device(settings["device"])
    state = load_state(args.model)
    model = Counted(model_from_state(state).to(device).eval())
    split = load_split(
        args.data, "test", settings["downscale"], settings["background"], settings["near"], settings["far"]
    )
    cfg = settings["evaluate"]
    indices = np.linspace(0, len(split) - 1, min(args.views, len(split))).round().astype(int).tolist()
    render = render_options(settings, device)  # exactly as evaluate renders
    if args.profile:
        # torch.profiler records the thread that starts it: chunks rendered by render_rays' worker
        # threads would leave every phase at 0 ms (their operators then run on torch's threads).
        render["workers"] = 1
        print("[bench_render] --profile: chunks rendered one after another on this thread")
    # The first render builds what a model caches for rendering (the summed density volume, the
    # dilated mask, the baked appearance features): once per evaluate run, so timed on its own.
    t0 = time.perf_counter()
    render_views(model, split, indices[:1], render, False, cfg)
    first_s = time.perf_counter() - t0
    model.counts = [0, 0, 0]
    # The profiler slows small operators: with --profile every figure printed is under it.
    prof = profile(activities=[ProfilerActivity.CPU]) if args.profile else nullcontext()
    with prof:
        seconds, scores, fit_seconds = render_views(model, split, indices, render, args.appearance, cfg)
    if args.profile:
        events = prof.key_averages()
        print(f"[bench_render] under torch.profiler, {len(indices)} views:")
        phase_table(events, PHASES, len(indices), "view", 1e3 * float(np.mean(seconds)))
        top_operators(events, len(indices), "view", args.top)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rays = max(model.counts[2], 1)
    result = {
        "model": state["model_name"],
        "views": len(indices),
        "image_size": [split.height, split.width],
        "seconds_per_view": float(np.mean(seconds)),
        "min_s": float(np.min(seconds)),
        "max_s": float(np.max(seconds)),
        "psnr": float(np.mean(scores)),
        "peak_rss_mb": rss_mb,
        "density_samples_per_pixel": model.counts[0] / rays,
        "colour_samples_per_pixel": model.counts[1] / rays,
        "unbounded": bool(state["model_spec"].get("unbounded", False)),
        "threads": torch.get_num_threads(),
        "device": str(device),
        "appearance_seconds_per_view": float(np.mean(fit_seconds)) if fit_seconds else None,
        "first_render_s": first_s,
    }
    print(
        f"[bench_render] {result['model']}: {result['seconds_per_view']:.2f} s/view "
        f"(min {result['min_s']:.2f}, max {result['max_s']:.2f}) over {len(indices)} views of "
        f"{split.width}x{split.height}, PSNR {result['psnr']:.2f} dB, peak RSS {rss_mb:.0f} MB, "
        f"{result['threads']} threads on {device}; per pixel {result['density_samples_per_pixel']:.1f} "
        f"density / {result['colour_samples_per_pixel']:.1f} colour samples"
        f"{' (unbounded)' if result['unbounded'] else ''}"
        + (f"; appearance protocol {result['appearance_seconds_per_view']:.2f} s/view" if fit_seconds else "")
        + f"; the first render, with the caches, {first_s:.2f} s"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
