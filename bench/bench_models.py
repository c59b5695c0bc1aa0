"""Side by side: the classic NeRF and the fast TensoRF on Lego, PSNR against training time.

    python bench/bench_models.py                      # 600 s each (~25 min in all)
    python bench/bench_models.py --budget 120         # a quick look
    python bench/bench_models.py --budget tensorf=120 --budget nerf=1500   # a budget per model
    # two settings of one model: a run is LABEL=MODEL, its overrides --set LABEL:KEY=VALUE
    python bench/bench_models.py --models tensorf,old=tensorf --budget 300 \
        --set old:tensorf.grid_lr=0.02 --set old:tensorf.network_lr=1e-3 --set old:tensorf.lr_decay=0.1

Each model trains with its config defaults (``model=<name>``, plus ``--set`` overrides) and
``train.time_budget_s`` = its budget (a benchmark measures time, so here, unlike in the
pipeline, the clock ends training). Run it alone on the machine: other load slows both models.
At fixed training times (log-spaced, evaluation time
excluded from the budget) the model is evaluated on the same fixed pixels of the same fixed
test views: ``--pixels`` random pixels (seed 0) of every ``--every``-th test view, PSNR per view
from those pixels, averaged over the views (``--pixels 0``: whole images, slow for NeRF).

Prints, per run, its steps, steps a second, the CPU cores its training kept busy (process CPU
time over training time, the evaluations left out) and its PSNR at each evaluation: PSNR against
seconds and against steps. Writes ``bench/out/models.csv`` (model, seconds, iteration, psnr; a
run's label as its model), ``bench/out/models.png`` (PSNR against seconds, log x) and
``bench/out/models.json`` (per run: steps, steps/s, cores; the times to reach ``--target`` dB and
the classic/fast ratio; if the classic model never gets there, the ratio is a lower bound).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline import config  # noqa: E402  (after the path is set)
from pipeline.dataset import load_split  # noqa: E402
from pipeline.metrics import mse_to_psnr  # noqa: E402
from pipeline.rays import rays_from_pixels  # noqa: E402
from pipeline.train import train  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "nerf_synthetic" / "lego"


class FixedViews:
    """The evaluation set: fixed pixels of fixed test views, rays ready on the CPU."""

    def __init__(self, data: Path, every: int, pixels: int, settings: dict):
        split = load_split(
            data, "test", settings["downscale"], settings["background"], settings["near"], settings["far"]
        )
        self.near, self.far = split.near, split.far
        self.background = 1.0 if settings["background"] == "white" else 0.0
        gen = torch.Generator().manual_seed(0)
        self.views = []
        h, w = split.height, split.width
        for i in range(0, len(split), every):
            if pixels > 0:
                idx = torch.randperm(h * w, generator=gen)[:pixels]
            else:
                idx = torch.arange(h * w)
            v, u = (idx // w).float() + 0.5, (idx % w).float() + 0.5
            o, d = rays_from_pixels(u, v, split.K[i], split.c2w[i])
            self.views.append((o, d, split.images[i].reshape(-1, 3)[idx]))

    @torch.no_grad()
    def psnr(self, model, num_samples: int, chunk: int = 4096) -> float:
        device = next(model.parameters()).device
        scores = []
        for o, d, target in self.views:
            preds = []
            for j in range(0, o.shape[0], chunk):
                oo, dd = o[j : j + chunk].to(device), d[j : j + chunk].to(device)
                n = torch.full((oo.shape[0],), self.near, device=device)
                f = torch.full((oo.shape[0],), self.far, device=device)
                preds.append(
                    model(oo, dd, n, f, num_samples=num_samples, perturb=False, background=self.background)["rgb"].cpu()
                )
            scores.append(mse_to_psnr(torch.mean((torch.cat(preds) - target) ** 2).item()))
        return float(np.mean(scores))


def time_points(budget: float, first: float = 5.0, factor: float = 1.4) -> list[float]:
    """Log-spaced evaluation times from ``first`` up to the budget (which is always included).

    >>> [round(t, 1) for t in time_points(10.0, 5.0, 1.5)]
    [5.0, 7.5, 10.0]
    """
    points, t = [], first
    while t < budget * 0.999:
        points.append(t)
        t *= factor
    return points + [budget]


def time_to_reach(rows: list[dict], target: float) -> float | None:
    """First time a model's PSNR curve reaches ``target``, interpolated linearly in log-time
    between the two evaluations that bracket it; None if it never does.

    >>> round(time_to_reach([{"seconds": 10, "psnr": 20}, {"seconds": 40, "psnr": 30}], 25), 6)
    20.0
    """
    prev = None
    for row in rows:
        if row["psnr"] >= target:
            if prev is None:
                return float(row["seconds"])
            a, b = math.log(prev["seconds"]), math.log(row["seconds"])
            frac = (target - prev["psnr"]) / (row["psnr"] - prev["psnr"])
            return float(math.exp(a + frac * (b - a)))
        prev = row
    return None


def run_model(name: str, args, views: FixedViews) -> tuple[list[dict], dict]:
    """Train run ``name`` (a label; its model is ``args.model_of[name]``) for its budget,
    evaluating at log-spaced times: (the rows, its figures)."""
    budget = args.budget[name]
    model_name = args.model_of[name]
    # The classic model keeps the seed's batch of 1024 rays (the config's 4096 suit the fast
    # model; at 4096 the 8x256 MLP manages a step every ~8 s here); --set LABEL:... overrides.
    classic = ["train.batch_rays=1024"] if model_name == "nerf" else []
    # The step count only has to be out of the budget's reach: the clock ends this run.
    overrides = (
        [
            f"model={model_name}",
            f"downscale={args.downscale}",
            f"train.time_budget_s={budget}",
            "train.iterations=10000000",
            "train.log_every=1",
            "train.checkpoint_every=1000000",
        ]
        + classic
        + args.set.get(name, [])
    )
    settings = config.resolve(overrides=overrides)
    points = time_points(budget, args.first)
    rows: list[dict] = []
    eval_seconds = [0.0]
    # CPU time of training between the first and the last step (log_every=1: on_log sees every
    # step), the evaluations' CPU time taken out: the cores training kept busy.
    marks: dict[str, tuple[float, float]] = {}  # "first" / "last" step: (CPU seconds, training seconds)
    eval_cpu = [0.0]

    def on_log(step: int, seconds: float, model) -> None:
        now = (time.process_time(), seconds)
        marks.setdefault("first", now)
        marks["last"] = now
        if not points or seconds < points[0]:
            return
        while points and seconds >= points[0]:
            points.pop(0)
        t0, c0 = time.perf_counter(), time.process_time()
        psnr = views.psnr(model, settings["evaluate"]["samples"])
        eval_seconds[0] += time.perf_counter() - t0
        eval_cpu[0] += time.process_time() - c0
        rows.append({"model": name, "seconds": round(seconds, 2), "iteration": step, "psnr": round(psnr, 3)})
        print(f"[bench] {name:8s} {seconds:7.1f} s  it {step:6d}  PSNR {psnr:6.2f} dB", flush=True)

    out = args.out / f"run_{name}"
    summary = train(args.data, out, settings, progress=False, on_log=on_log)
    if points or not rows or rows[-1]["iteration"] != summary["iterations"]:
        # The budget ran out between two evaluations (or iterations ended first): evaluate the end.
        from pipeline.checkpoint import load_state, model_from_state

        model = model_from_state(load_state(out / "model.pt"))
        psnr = views.psnr(model, settings["evaluate"]["samples"])
        rows.append(
            {
                "model": name,
                "seconds": round(summary["train_seconds"], 2),
                "iteration": summary["iterations"],
                "psnr": round(psnr, 3),
            }
        )
        print(
            f"[bench] {name:8s} {summary['train_seconds']:7.1f} s  it {summary['iterations']:6d}  "
            f"PSNR {psnr:6.2f} dB (end)",
            flush=True,
        )
    print(
        f"[bench] {name}: {summary['iterations']} iterations in {summary['train_seconds']:.0f} s "
        f"of training; {eval_seconds[0]:.0f} s of evaluation not counted",
        flush=True,
    )
    (cpu_first, s_first), (cpu_last, s_last) = marks["first"], marks["last"]
    figures = {
        "model": model_name,
        "overrides": args.set.get(name, []),
        "iterations": summary["iterations"],
        "train_seconds": round(summary["train_seconds"], 2),
        "steps_per_s": round(summary["iterations"] / max(summary["train_seconds"], 1e-9), 3),
        "cores": round((cpu_last - cpu_first - eval_cpu[0]) / (s_last - s_first), 2) if s_last > s_first else None,
        "final_psnr": rows[-1]["psnr"],
    }
    return rows, figures


def print_table(figures: dict[str, dict], reach: dict[str, float | None], target: float) -> None:
    """The runs side by side: steps, steps/s, cores, PSNR at the end and ``reach``, the seconds
    each took to ``target`` dB."""
    head = f"{'run':12s} {'model':8s} {'steps':>7s} {'steps/s':>8s} {'cores':>6s} {'PSNR':>7s}"
    print(f"[bench] {head} {'s to ' + str(target):>9s}")
    for name, f in figures.items():
        print(
            f"[bench] {name:12s} {f['model']:8s} {f['iterations']:7d} {f['steps_per_s']:8.2f} "
            f"{f['cores'] if f['cores'] is not None else float('nan'):6.2f} {f['final_psnr']:7.2f} "
            f"{reach[name] if reach[name] is not None else float('nan'):9.1f}"
        )


def plot(rows: list[dict], path: Path, target: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name in dict.fromkeys(r["model"] for r in rows):
        pts = [r for r in rows if r["model"] == name]
        ax.plot([r["seconds"] for r in pts], [r["psnr"] for r in pts], marker="o", ms=3, label=name)
    ax.axhline(target, color="grey", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("training time (s, evaluation excluded)")
    ax.set_ylabel("test PSNR (dB)")
    ax.set_title("Lego 400×400, same CPU")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def parse_budgets(items: list[str], names: list[str]) -> dict[str, float]:
    """``["600"]`` -> every model 600 s; ``["600", "nerf=1500"]`` -> nerf 1500 s, the rest 600 s.

    >>> parse_budgets(["120", "nerf=1500"], ["tensorf", "nerf"])
    {'tensorf': 120.0, 'nerf': 1500.0}
    """
    budgets = dict.fromkeys(names, 600.0)
    for item in items:
        name, sep, value = item.rpartition("=")
        for n in [name] if sep else names:
            budgets[n] = float(value)
    return budgets


def parse_runs(models: str) -> dict[str, str]:
    """``"tensorf,old=tensorf"`` -> ``{"tensorf": "tensorf", "old": "tensorf"}``: label -> model.

    >>> parse_runs("tensorf, nerf,old=tensorf")
    {'tensorf': 'tensorf', 'nerf': 'nerf', 'old': 'tensorf'}
    """
    runs = {}
    for item in (i.strip() for i in models.split(",")):
        if item:
            label, _, model = item.rpartition("=")
            runs[label or model] = model
    return runs


def parse_sets(items: list[str]) -> dict[str, list[str]]:
    """``["tensorf:train.batch_rays=2048"]`` -> ``{"tensorf": ["train.batch_rays=2048"]}``."""
    out: dict[str, list[str]] = {}
    for item in items:
        name, _, kv = item.partition(":")
        out.setdefault(name, []).append(kv)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="Lego-style dataset folder")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out")
    p.add_argument(
        "--budget",
        action="append",
        default=[],
        metavar="[MODEL=]SECONDS",
        help="training seconds of every model, or of one (repeatable; default 600)",
    )
    p.add_argument(
        "--models",
        default="tensorf,nerf",
        help="comma-separated runs: a model name, or LABEL=MODEL (overridden by --set LABEL:...)",
    )
    p.add_argument("--every", type=int, default=25, help="evaluate every k-th test view (25: 8 views)")
    p.add_argument("--pixels", type=int, default=4096, help="random pixels per view (0: all)")
    p.add_argument("--first", type=float, default=5.0, help="first evaluation time (s)")
    p.add_argument("--target", type=float, default=25.0, help="PSNR whose time to reach is compared")
    p.add_argument("--downscale", type=int, default=1)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="RUN:KEY=VALUE",
        help="config override for one run, e.g. nerf:train.batch_rays=2048",
    )
    args = p.parse_args(argv)
    args.set = parse_sets(args.set)
    args.out.mkdir(parents=True, exist_ok=True)

    args.model_of = parse_runs(args.models)
    names = list(args.model_of)
    args.budget = parse_budgets(args.budget, names)
    views = FixedViews(args.data, args.every, args.pixels, config.resolve(overrides=[f"downscale={args.downscale}"]))
    rows: list[dict] = []
    figures: dict[str, dict] = {}
    for name in names:
        run_rows, figures[name] = run_model(name, args, views)
        rows += run_rows
    reach = {n: time_to_reach([r for r in rows if r["model"] == n], args.target) for n in names}
    print_table(figures, reach, args.target)

    with open(args.out / "models.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["model", "seconds", "iteration", "psnr"])
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.out / "models.png", args.target)

    summary = {
        "runs": figures,
        "budget_s": args.budget,
        "target_psnr": args.target,
        "time_to_target_s": reach,
        "final_psnr": {n: [r for r in rows if r["model"] == n][-1]["psnr"] for n in names},
        "views": f"every {args.every}th test view, {args.pixels or 'all'} pixels each",
        "torch_threads": torch.get_num_threads(),
    }
    if "nerf" in reach and "tensorf" in reach:
        # A second, always measurable comparison: how long each took to reach the PSNR the
        # classic model ends with.
        classic_best = max(r["psnr"] for r in rows if r["model"] == "nerf")
        t_classic = time_to_reach([r for r in rows if r["model"] == "nerf"], classic_best)
        t_fast = time_to_reach([r for r in rows if r["model"] == "tensorf"], classic_best)
        summary["classic_best_psnr"] = classic_best
        summary["time_to_classic_best_s"] = {"nerf": t_classic, "tensorf": t_fast}
        if t_fast:
            summary["ratio_at_classic_best"] = t_classic / t_fast
            print(
                f"[bench] to reach nerf's best {classic_best:.2f} dB: nerf {t_classic:.0f} s, "
                f"tensorf {t_fast:.1f} s ({t_classic / t_fast:.0f}x sooner)"
            )
    if "nerf" in reach and "tensorf" in reach and reach["tensorf"]:
        if reach["nerf"] is not None:
            summary["ratio"] = reach["nerf"] / reach["tensorf"]
            text = f"tensorf reaches {args.target} dB {summary['ratio']:.0f}x sooner"
        else:
            summary["ratio_lower_bound"] = args.budget["nerf"] / reach["tensorf"]
            text = (
                f"nerf never reached {args.target} dB in {args.budget['nerf']:.0f} s: tensorf is at least "
                f"{summary['ratio_lower_bound']:.0f}x sooner"
            )
        summary["verdict"] = text
        print(f"[bench] {text}")
    (args.out / "models.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"[bench] wrote {args.out / 'models.csv'}, {args.out / 'models.png'}, {args.out / 'models.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
