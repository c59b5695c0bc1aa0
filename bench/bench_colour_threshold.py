"""Training-step time at two colour thresholds, from one checkpoint, interleaved in one process.

    python bench/bench_colour_threshold.py --model results/train/colosseum/checkpoints/last.pt \\
        --data data/colosseum [--thresholds 1e-5 1e-3] [--rays 2048] [--rounds 6]

A training step colours only samples whose compositing weight exceeds the threshold
(``tensorf.weight_threshold``; 1e-5 during an unbounded scene's first ``tensorf.faint_steps``).
Each round runs one full step (forward, loss, backward, Adam) per threshold on fresh random rays;
the first round is not timed. Prints the median step time and the density / coloured samples a ray.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning threads on a shared CPU

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.checkpoint import load_state, model_from_state  # noqa: E402
from pipeline.dataset import load_split  # noqa: E402
from pipeline.train import RaySampler  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="a tensorf checkpoint (model.pt or checkpoints/last.pt)")
    p.add_argument("--data", required=True, help="its dataset folder")
    p.add_argument("--thresholds", type=float, nargs="+", default=[1e-5, 1e-3])
    p.add_argument("--rays", type=int, default=2048)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = model_from_state(load_state(Path(args.model))).train()
    split = load_split(args.data, "train")
    sampler = RaySampler(split, torch.device("cpu"))
    torch.manual_seed(0)
    optimizer = torch.optim.Adam(model.param_groups(5e-4))
    near, far = torch.full((args.rays,), split.near), torch.full((args.rays,), split.far)
    times: dict[float, list[float]] = {t: [] for t in args.thresholds}
    counts: dict[float, tuple] = {}
    for r in range(args.rounds):
        for threshold in args.thresholds:
            model._spec.update(weight_threshold=threshold, faint=False)
            origins, dirs, target = sampler.sample(args.rays)
            t0 = time.perf_counter()
            out = model(
                origins,
                dirs,
                near,
                far,
                perturb=True,
                background=1.0,
                image_index=sampler.last_image if model.per_image else None,
            )
            loss = model.loss(out, target)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if r:
                times[threshold].append(time.perf_counter() - t0)
            counts[threshold] = out["counts"]
    print(f"{args.model}: {args.rays} rays a step, {args.threads} threads, median of {args.rounds - 1} steps")
    for threshold, ts in times.items():
        density, coloured, rays = counts[threshold]
        print(
            f"  threshold {threshold:g}: {sorted(ts)[len(ts) // 2]:.3f} s a step, "
            f"{density / rays:.0f} density / {coloured / rays:.0f} coloured samples a ray"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
