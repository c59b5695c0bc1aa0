"""Training speed of every 2D-fit variant (``image2d.variants``), in steps per second.

    python bench/bench_image2d.py                          # 300 steps of every variant
    python bench/bench_image2d.py --variants garf siren --steps 1000
    python bench/bench_image2d.py --set image2d.size=128 --threads 2

Each variant runs ``pipeline.image2d.fit_image`` exactly as ``snakemake results/image2d/<name>``
does (same settings, same training loop), cut to ``--steps`` steps; steps/s is those steps
over the loop's own training seconds (the whole-image scoring every ``log_every`` steps is not
counted, as in ``metrics.json``); CPU ms/step is the process's CPU time (all threads) over the
whole fit divided by the steps, steadier than wall time on a machine shared with other jobs.
The last column projects the configured ``image2d.iterations`` at the wall rate. Then it times
GARF's Gaussian activation on one (batch, width) tensor, forward and backward, as the
pipeline computes it (one autograd Function) and as autograd's chain of elementwise ops did
before, against ``exp`` of a constant.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning threads on a shared CPU

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline import config  # noqa: E402
from pipeline.fields.mlp import Gaussian  # noqa: E402
from pipeline.image2d import fit_image  # noqa: E402


def best_ms(fn, repeats: int = 20) -> float:
    """Fastest of ``repeats`` calls, in ms (the minimum is the least disturbed by other jobs)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def autograd_chain_gaussian(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """The activation as it was before pipeline.models.nerf._GaussianFunction (for comparison)."""
    return torch.exp(torch.clamp(torch.square(x / sigma) * -0.5, min=-60.0))


def activation_timings(batch: int, width: int, sigma: float) -> dict[str, float]:
    """ms for exp(−1) on a constant tensor, and for the Gaussian forward and forward+backward
    on pre-activations spread like a trained GARF layer's (most far outside ±σ)."""
    torch.manual_seed(0)
    x = (torch.randn(batch, width) * 3.0).requires_grad_()
    grad = torch.randn(batch, width)
    act = Gaussian(sigma)
    const = torch.full((batch, width), -1.0)
    return {
        "exp(-1)": best_ms(lambda: torch.exp(const)),
        "gaussian forward": best_ms(lambda: act(x.detach())),
        "gaussian forward+backward": best_ms(lambda: act(x).backward(grad)),
        "before: forward": best_ms(lambda: autograd_chain_gaussian(x.detach(), sigma)),
        "before: forward+backward": best_ms(lambda: autograd_chain_gaussian(x, sigma).backward(grad)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--image", default="skimage:astronaut", help="image file or skimage:<name>")
    p.add_argument("--variants", nargs="*", default=None, help="variants to run (default: all)")
    p.add_argument("--steps", type=int, default=300, help="training steps per variant")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    settings = config.resolve(overrides=args.set)
    cfg = settings["image2d"]
    planned = cfg["iterations"]
    variants = args.variants or list(cfg["variants"])
    run_settings = config.deep_merge(settings, {"image2d": {"iterations": args.steps, "log_every": max(args.steps, 1)}})
    print(
        f"{cfg['size']}x{cfg['size']} target, batch {cfg['batch']}, {args.steps} steps per variant, "
        f"{torch.get_num_threads()} torch threads"
    )
    print(f"{'variant':<14}{'steps/s':>10}{'ms/step':>10}{'CPU ms/step':>13}{f'{planned} steps (s)':>20}")
    with tempfile.TemporaryDirectory() as tmp:
        for variant in variants:
            cpu = time.process_time()
            m = fit_image(args.image, Path(tmp) / variant, run_settings, variant, progress=False)
            cpu_ms = (time.process_time() - cpu) / m["iterations"] * 1e3
            rate = m["iterations"] / m["train_seconds"]
            print(f"{variant:<14}{rate:>10.1f}{1e3 / rate:>10.1f}{cpu_ms:>13.1f}{planned / rate:>20.0f}", flush=True)
    sigma = cfg["defaults"]["garf_sigma"]
    width = cfg["defaults"]["width"]
    print(f"GARF activation on a {cfg['batch']}x{width} tensor (sigma {sigma}), best of 20:")
    for name, ms in activation_timings(cfg["batch"], width, sigma).items():
        print(f"  {name:<28}{ms:8.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
