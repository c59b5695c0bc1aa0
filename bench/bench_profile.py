"""Where a training step of the fast model spends its time: a torch.profiler breakdown.

    python bench/bench_profile.py                         # Lego, profile steps 1,001-1,030
    python bench/bench_profile.py --after 300 --steps 20  # earlier (smaller grid, no final mask)
    python bench/bench_profile.py --set train.batch_rays=2048 --threads 1

Trains the default fast model on Lego (400×400, ``workflow/config.yaml``) for ``--after`` steps
unprofiled (the grid grows until step 700 and the mask last changes at 1,200), then profiles the
next ``--steps`` steps, and prints

* the share of the profiled wall time per phase: the gradient-free march, the field reads with
  gradients (density and appearance grids), the colour MLP, compositing, backward, the optimizer
  and the rest (ray sampling, Python);
* the operators that took most time (self CPU time, forward and backward);
* steps per second and CPU cores used (process CPU time over wall time) in the profiled window.

Run it alone on the machine: other load changes every figure. Writes ``bench/out/profile.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, schedule

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from profiling import phase_table, top_operators  # noqa: E402  (bench/profiling.py)

from pipeline import config  # noqa: E402  (after the path is set)
from pipeline.train import train  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "nerf_synthetic" / "lego"
# Phases are the record_function labels of pipeline/models/tensorf.py and pipeline/train.py.
PHASES = (
    "train.sample_rays",
    "tensorf.march",
    "tensorf.density",
    "tensorf.colour",
    "tensorf.composite",
    "train.backward",
    "train.optimizer",
    "tensorf.after_step",
)


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--after", type=int, default=1000, help="unprofiled steps first")
    parser.add_argument("--steps", type=int, default=30, help="profiled steps")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--top", type=int, default=15, help="operators to list")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="settings override, as for python -m pipeline train",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    args = parser.parse_args()
    if not (args.data / "transforms_train.json").exists():
        parser.error(f"{args.data} is not a Lego-style dataset (no transforms_train.json); pass --data")

    torch.set_num_threads(args.threads)
    total = args.after + args.steps
    settings = config.resolve(
        overrides=[
            "model=tensorf",
            f"train.iterations={total}",
            "train.log_every=1",
            f"train.checkpoint_every={total + 1}",
            "device=cpu",
            *args.set,
        ]
    )
    window = {}

    def on_log(done, seconds, model):
        prof.step()
        if done == args.after:
            window["start"] = (time.perf_counter(), cpu_seconds(), seconds)
        if done == total:
            window["end"] = (time.perf_counter(), cpu_seconds(), seconds)

    # skip_first: the profiler records nothing (and costs next to nothing) until --after.
    plan = schedule(skip_first=args.after, wait=0, warmup=0, active=args.steps, repeat=1)
    out_dir = args.out / "profile_run"
    with profile(activities=[ProfilerActivity.CPU], schedule=plan, record_shapes=False) as prof:
        train(args.data, out_dir, settings, progress=False, on_log=on_log)

    (w0, c0, s0), (w1, c1, s1) = window["start"], window["end"]
    events = prof.key_averages()
    print(
        f"profiled steps {args.after + 1}-{total}: {args.steps / (s1 - s0):.2f} steps/s (training clock), "
        f"{(c1 - c0) / (w1 - w0):.2f} CPU cores used, {args.threads} threads"
    )
    step_ms = 1e3 * (s1 - s0) / args.steps
    phases = phase_table(events, PHASES, args.steps, "step", step_ms)
    top = top_operators(events, args.steps, "step", args.top)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "after": args.after,
        "steps": args.steps,
        "threads": args.threads,
        "overrides": args.set,
        "steps_per_s": args.steps / (s1 - s0),
        "cores_used": (c1 - c0) / (w1 - w0),
        "step_ms": step_ms,
        "phases_ms": phases,
        "top_ops": top,
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
    }
    (args.out / "profile.json").write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out / 'profile.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
