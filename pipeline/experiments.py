"""Tables and plots of the seed's experiments: the 2D image fits and the NeRF ablation.

Stages ``image2d_report`` and ``ablation_report`` read the runs' own outputs (metrics and logs)
and write one folder each, atomically: ``table.md``, ``table.csv``, ``metrics.json`` and plots.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import PipelineError  # noqa: E402
from pipeline.io import atomic_dir, to_uint8, write_json  # noqa: E402
from pipeline.records import MetricsRecord


def read_json(path: Path, stage: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PipelineError(stage, f"cannot read {path}: {exc}") from None


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def write_table(out_dir: Path, columns: list[str], rows: list[list], title: str) -> None:
    with open(out_dir / "table.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([columns, *rows])

    def fmt(v) -> str:
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = [f"# {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    (out_dir / "table.md").write_text("\n".join(lines) + "\n")


def image2d_report(runs: list[Path], out_dir: Path) -> dict:
    """Combine 2D-fit runs (folders written by ``fit_image``) into a table, curves and a strip
    of reconstructions next to the target."""
    stage = "image2d_report"
    runs = [Path(r) for r in runs]
    metrics = [read_json(r / "metrics.json", stage) for r in runs]
    source = metrics[0]["source"]
    from pipeline.image2d import load_target

    size = int(np.asarray(iio.imread(runs[0] / "reconstruction.png")).shape[0])
    target = load_target(source, size)
    with atomic_dir(out_dir) as tmp:
        rows = [
            [
                m["variant"],
                m["psnr"],
                m["iterations"],
                m["train_seconds"],
                m["parameters"],
                m["settings"]["activation"],
                m["settings"]["pe_freqs"],
                m["settings"]["hidden"],
                m["settings"]["width"],
            ]
            for m in metrics
        ]
        write_table(
            tmp,
            [
                "variant",
                "psnr_db",
                "iterations",
                "train_seconds",
                "parameters",
                "activation",
                "pe_freqs",
                "hidden_layers",
                "width",
            ],
            rows,
            f"2D image fit: {source} at {size}×{size}",
        )
        plot_fit_curves(runs, metrics, source, tmp / "psnr.png")
        plot_reconstructions(runs, metrics, target, tmp / "reconstructions.png")
        iio.imwrite(tmp / "target.png", to_uint8(target))
        for run, m in zip(runs, metrics):
            shutil.copyfile(run / "reconstruction.png", tmp / f"{m['variant']}.png")
        summary = {"source": source, "size": size, "variants": {m["variant"]: m for m in metrics}}
        write_json(tmp / "metrics.json", summary)
    return summary


def ablation_report(runs: list[tuple[str, Path, Path]], out_dir: Path) -> dict:
    """Combine NeRF ablation runs, each (variant, train folder, evaluation folder)."""
    stage = "ablation_report"
    rows, curves, summary = [], [], {}
    for variant, train_dir, eval_dir in runs:
        m = dataclasses.asdict(MetricsRecord.read(Path(eval_dir) / "metrics.json", stage))
        log = read_csv(Path(train_dir) / "train_log.csv")
        summary[variant] = {
            k: m[k]
            for k in (
                "psnr",
                "ssim",
                "num_views",
                "iterations",
                "train_seconds",
                "render_seconds_per_view",
                "image_size",
                "model",
            )
        }
        rows.append(
            [
                variant,
                m["model"],
                m["psnr"],
                m["ssim"],
                m["iterations"],
                m["train_seconds"],
                m["render_seconds_per_view"],
            ]
        )
        curves.append((variant, log))
    size = runs and summary[runs[0][0]]["image_size"]
    views = runs and summary[runs[0][0]]["num_views"]
    steps = sorted({s["iterations"] for s in summary.values()})
    steps_text = f"{steps[0]:,} steps each" if len(steps) == 1 else "steps as listed"
    with atomic_dir(out_dir) as tmp:
        write_table(
            tmp,
            ["variant", "model", "test_psnr_db", "test_ssim", "iterations", "train_seconds", "render_s_per_view"],
            rows,
            f"NeRF ablation: {steps_text}, {size[1]}×{size[0]} images, {views} test views",
        )
        # The same curves against seconds (what each variant costs) and against steps (what it
        # learns per step, the same on any machine).
        for axis, name, label in (
            ("seconds", "psnr_vs_time.png", "training seconds"),
            ("iteration", "psnr_vs_steps.png", "training step"),
        ):
            plot_curves(curves, axis, label, tmp / name)
        plot_render_strip(runs, summary, tmp / "renders.png")
        write_json(tmp / "metrics.json", {"variants": summary})
    return summary


def plot_fit_curves(runs: list[Path], metrics: list[dict], source: str, path: Path) -> None:
    """PSNR against iterations of each 2D-fit variant."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for run, m in zip(runs, metrics):
        log = read_csv(run / "log.csv")
        ax.plot([r["iteration"] for r in log], [r["psnr"] for r in log], label=m["variant"])
    ax.set(xlabel="iteration", ylabel="PSNR (dB), whole image", title=f"2D fit of {source}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_reconstructions(runs: list[Path], metrics: list[dict], target: np.ndarray, path: Path) -> None:
    """The target beside each variant's reconstruction."""
    fig, axes = plt.subplots(1, len(runs) + 1, figsize=(2.6 * (len(runs) + 1), 2.9))
    axes[0].imshow(target)
    axes[0].set_title(f"target\n{target.shape[1]}×{target.shape[0]}", fontsize=9)
    for ax, run, m in zip(axes[1:], runs, metrics):
        ax.imshow(iio.imread(run / "reconstruction.png"))
        ax.set_title(f"{m['variant']}\n{m['psnr']:.2f} dB", fontsize=9)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")  # keeps the two-line titles
    plt.close(fig)


def plot_render_strip(runs: list[tuple[str, Path, Path]], summary: dict, path: Path) -> None:
    """The first test view of every variant, prediction beside truth, one above the other."""
    first = sorted((Path(runs[0][2]) / "renders").glob("*.png"))[0].name
    strip = [iio.imread(Path(e) / "renders" / first) for _, _, e in runs]
    fig, axes = plt.subplots(len(strip), 1, figsize=(4, 2.1 * len(strip)))
    for ax, img, (variant, _, _) in zip(np.atleast_1d(axes), strip, runs):
        ax.imshow(img)
        ax.set_title(f"{variant}: {summary[variant]['psnr']:.2f} dB (prediction | truth)", fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_curves(curves: list[tuple[str, list[dict]]], axis: str, label: str, path: Path) -> None:
    """Train-batch PSNR of every variant against the train_log.csv column ``axis``."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for variant, log in curves:
        ax.plot([r[axis] for r in log], [r["train_psnr"] for r in log], label=variant)
    ax.set(xlabel=label, ylabel="train-batch PSNR (dB)", title=f"PSNR against {label}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="report folder (replaced as a whole)")
    parser.add_argument(
        "--run",
        action="append",
        default=[],
        required=True,
        help="image2d: a fit_image folder; ablation: VARIANT=TRAIN_DIR,EVAL_DIR (repeat)",
    )
    parser.add_argument("--kind", choices=["image2d", "ablation"], required=True)


def run(args: argparse.Namespace) -> None:
    if args.kind == "image2d":
        summary = image2d_report([Path(r) for r in args.run], Path(args.out))
        best = max(summary["variants"].values(), key=lambda m: m["psnr"])
        print(f"[image2d_report] best: {best['variant']} {best['psnr']:.2f} dB -> {args.out}")
        return
    runs = []
    for item in args.run:
        variant, _, dirs = item.partition("=")
        train_dir, _, eval_dir = dirs.partition(",")
        if not (variant and train_dir and eval_dir):
            raise PipelineError("ablation_report", f"--run expects VARIANT=TRAIN_DIR,EVAL_DIR, got {item!r}")
        runs.append((variant, Path(train_dir), Path(eval_dir)))
    ablation_report(runs, Path(args.out))
    print(f"[ablation_report] {len(runs)} variants -> {args.out}")
