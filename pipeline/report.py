"""The per-scene report: ``results/<scene>/report.html``, written by the scene_report stage.

One self-contained page that opens offline: plots are embedded as base64 PNGs; the renders,
depth maps, the orbit video and the raw files (metrics.json, train_log.csv, run.json) are
linked by relative paths inside the same results folder. Sections:

* metrics: mean and per-view PSNR/SSIM;
* training: PSNR and loss against seconds (``train_log.csv``);
* cameras: a 3D plot of the train/test cameras (and, for captures, the sparse SfM points);
* capture (captures only): frame selection (``frames.json``) and SfM statistics (``sfm.json``);
* stages: time and peak memory of each stage before the page, from Snakemake's ``benchmark:``
  files;
* renders: prediction | ground truth with the depth map, per view;
* video: the orbit of novel views.

Everything optional is skipped when its file is absent, so ``python -m pipeline scene_report``
without Snakemake still writes a report (without the capture and stage sections).
"""

from __future__ import annotations

import base64
import csv
import datetime as _dt
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from pipeline import PipelineError
from pipeline.io import read_ply, write_text
from pipeline.records import FRAME_BLURRY, FrameRecord, FramesRecord, SfmRecord

STAGE = "report"
REPORT_NAME = "report.html"
POSTER_NAME = "video_poster.png"
# Stage order of the pipeline, for the benchmark table (others follow alphabetically).
STAGE_ORDER = [
    "demo_video", "prepare_lego", "extract_frames", "sfm", "to_transforms", "train", "evaluate", "render_video",
    "scene_report",
]  # fmt: skip
MAX_POINTS = 5000  # sparse points drawn in the camera plot (a fixed subsample beyond this)
THUMB_PX = 128  # renders are shown about this tall (small ones enlarged, pixelated)

# ----------------------------------------------------------------------------- readers


def read_train_log(path: Path) -> dict[str, np.ndarray]:
    """train_log.csv as columns of floats."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {key: np.array([float(r[key]) for r in rows]) for key in rows[0]}


def read_benchmarks(files) -> list[dict]:
    """One row per benchmark file ``<stage>.tsv`` (Snakemake's ``benchmark:``: wall seconds, peak
    memory, CPU time), in pipeline order; a file of several repeats gives their mean. Only the
    files named are read: the workflow names those of the stages that made this result."""
    rows = []
    for tsv in sorted(Path(f) for f in files):
        with open(tsv, newline="") as f:
            records = list(csv.DictReader(f, delimiter="\t"))
        if not records:
            continue
        rows.append(
            {
                "stage": tsv.stem,
                "s": _mean(records, "s"),
                "max_rss_mb": _mean(records, "max_rss"),
                "cpu_time_s": _mean(records, "cpu_time"),
                "repeats": len(records),
            }
        )
    rank = {name: k for k, name in enumerate(STAGE_ORDER)}
    return sorted(rows, key=lambda r: (rank.get(r["stage"], len(rank)), r["stage"]))


def _mean(records: list[dict], key: str) -> float | None:
    """Mean of a benchmark column over its repeats (Snakemake writes NA or - where unknown)."""
    values = [float(r[key]) for r in records if r.get(key) not in (None, "", "NA", "-")]
    return float(np.mean(values)) if values else None


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PipelineError(
            STAGE, f"cannot read the {what} {path}: {exc}; rerun the stage that wrote it or leave it out"
        ) from None


# ----------------------------------------------------------------------------- plots


def _figure(width: float, height: float):
    # Figure + Agg canvas directly: no pyplot, so no global backend or figure state is touched.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png_data_uri(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def training_plot(log: dict[str, np.ndarray]) -> str:
    """PSNR and loss against training seconds, side by side (a data: URI)."""
    fig = _figure(10, 3.4)
    left, right = fig.subplots(1, 2)
    left.plot(log["seconds"], log["train_psnr"], color="tab:blue")
    left.set(xlabel="training seconds", ylabel="train-batch PSNR (dB)", title="PSNR")
    right.plot(log["seconds"], log["loss"], color="tab:red")
    right.set(xlabel="training seconds", ylabel="MSE loss", title="loss")
    if np.all(log["loss"] > 0):
        right.set_yscale("log")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png_data_uri(fig)


def _frustum_lines(c2w: np.ndarray, K: np.ndarray, width: int, height: int, size: float) -> np.ndarray:
    """(N, 8, 2, 3) line segments of the camera pyramids of depth ``size`` of cameras c2w
    (N, 4, 4) (OpenGL: they look down −z): centre to each image corner, then the image's edges."""
    u = np.array([0.0, width, width, 0.0])
    v = np.array([0.0, 0.0, height, height])
    d = np.stack([(u - K[0, 2]) / K[0, 0], -(v - K[1, 2]) / K[1, 1], -np.ones(4)], axis=1) * size  # (4, 3)
    corners = np.einsum("nij,kj->nki", c2w[:, :3, :3], d) + c2w[:, None, :3, 3]  # (N, 4, 3)
    centres = np.broadcast_to(c2w[:, None, :3, 3], corners.shape)
    rays = np.stack([centres, corners], axis=2)  # (N, 4, 2, 3)
    edges = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)
    return np.concatenate([rays, edges], axis=1)


def camera_plot(
    cameras: dict[str, tuple[np.ndarray, np.ndarray]],
    width: int,
    height: int,
    points: np.ndarray | None = None,
    colours: np.ndarray | None = None,
) -> str:
    """3D plot of camera pyramids per split (``{split: (c2w (N, 4, 4), K (3, 3))}``) and points."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection  # (also registers the 3d projection)

    fig = _figure(7.5, 6.5)
    ax = fig.add_subplot(projection="3d")
    centres = np.concatenate([c2w[:, :3, 3] for c2w, _ in cameras.values()])
    extent = float(np.ptp(centres, axis=0).max()) or 1.0
    palette = {"train": "tab:blue", "test": "tab:orange", "val": "tab:green"}
    for split, (c2w, K) in cameras.items():
        colour = palette.get(split, "tab:purple")
        # One collection of every pyramid's lines: a line artist each made Lego's 300 cameras
        # take ~6 s to plot and draw.
        segments = _frustum_lines(c2w, K, width, height, 0.06 * extent).reshape(-1, 2, 3)
        ax.add_collection3d(Line3DCollection(segments, colors=colour, linewidths=0.7))
        ax.scatter(c2w[:, 0, 3], c2w[:, 1, 3], c2w[:, 2, 3], color=colour, s=6, label=f"{split} ({len(c2w)})")
    shown = centres
    if points is not None and len(points):
        keep = np.arange(len(points))
        if len(points) > MAX_POINTS:
            keep = np.sort(np.random.default_rng(0).choice(len(points), MAX_POINTS, replace=False))
        pts = points[keep]
        # Far outliers (a few badly triangulated points) would shrink the plot to a dot.
        lo, hi = np.percentile(pts, [1, 99], axis=0)
        inside = np.all((pts >= lo - 0.1 * (hi - lo)) & (pts <= hi + 0.1 * (hi - lo)), axis=1)
        pts = pts[inside]
        c = colours[keep][inside] / 255.0 if colours is not None else "0.4"
        ax.scatter(
            pts[:, 0], pts[:, 1], pts[:, 2], c=c, s=1.5, depthshade=False, label=f"sparse points ({len(points)})"
        )
        shown = np.concatenate([shown, pts])
    mid = (shown.min(0) + shown.max(0)) / 2
    half = float(np.ptp(shown, axis=0).max()) / 2 * 1.05 or 1.0
    ax.set(
        xlim=(mid[0] - half, mid[0] + half),
        ylim=(mid[1] - half, mid[1] + half),
        zlim=(mid[2] - half, mid[2] + half),
        xlabel="x",
        ylabel="y",
        zlabel="z",
    )
    ax.set_box_aspect((1, 1, 1))
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return _png_data_uri(fig)


def sharpness_plot(frames: list[FrameRecord]) -> str | None:
    """Sharpness of every candidate video frame against time, kept frames marked, blurry
    (reason code ``blurry``) ones crossed."""
    rows = [f for f in frames if f.sharpness is not None and f.time_s is not None]
    if not rows:
        return None
    fig = _figure(10, 2.8)
    ax = fig.add_subplot()
    t = np.array([f.time_s for f in rows])
    s = np.array([f.sharpness for f in rows])
    kept = np.array([f.kept for f in rows])
    ax.plot(t, s, color="0.7", linewidth=0.8, label="all decoded frames")
    ax.scatter(t[kept], s[kept], color="tab:green", s=10, zorder=3, label="kept")
    blurry = np.array([f.reason_code == FRAME_BLURRY for f in rows])
    if blurry.any():
        ax.scatter(t[blurry], s[blurry], color="tab:red", marker="x", s=18, zorder=3, label="dropped: blurry")
    ax.set(xlabel="video time (s)", ylabel="sharpness (Laplacian variance)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png_data_uri(fig)


# ----------------------------------------------------------------------------- HTML pieces


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.{digits}f}" if abs(value) < 1e5 else f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(_fmt(v, digits) for v in value)
    if isinstance(value, dict):
        return ", ".join(f"{k}: {_fmt(v, digits)}" for k, v in value.items())
    return str(value)


def _table(header: list[str], rows: list[list], cls: str = "") -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_e(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _kv_table(pairs: list[tuple[str, object]]) -> str:
    body = "".join(f"<tr><th>{_e(k)}</th><td>{_e(_fmt(v))}</td></tr>" for k, v in pairs)
    return f'<table class="kv"><tbody>{body}</tbody></table>'


def _section(sid: str, title: str, content: str) -> str:
    return f'<section id="{sid}">\n<h2>{_e(title)}</h2>\n{content}\n</section>'


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2rem auto; max-width: 1180px;
       padding: 0 1rem; color: #222; line-height: 1.4; }
h1 { margin-bottom: 0.2rem; } h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2rem; margin-top: 2rem; }
.sub { color: #666; margin-top: 0; }
table { border-collapse: collapse; margin: 0.5rem 0; font-size: 0.9rem; }
th, td { border: 1px solid #ddd; padding: 0.2rem 0.6rem; text-align: left; vertical-align: top; }
thead th { background: #f3f3f3; } table.kv th { background: #f7f7f7; font-weight: 600; }
td { font-variant-numeric: tabular-nums; }
.headline { font-size: 1.25rem; margin: 0.5rem 0; } .headline b { font-size: 1.6rem; }
.cols { display: flex; flex-wrap: wrap; gap: 2rem; align-items: flex-start; }
.scroll { max-height: 22rem; overflow-y: auto; display: inline-block; }
img.plot { max-width: 100%; }
.grid { display: flex; flex-wrap: wrap; gap: 1rem; }
figure { margin: 0; border: 1px solid #e3e3e3; padding: 0.4rem; background: #fafafa; }
figure img { image-rendering: pixelated; display: inline-block; }
figcaption { font-size: 0.8rem; color: #444; margin-top: 0.2rem; }
video { max-width: 100%; background: #000; image-rendering: pixelated; }
.note { color: #666; font-size: 0.85rem; }
"""


# ----------------------------------------------------------------------------- sections


def _every(k: int) -> str:
    if k == 1:
        return "all of them"
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"every {k}{suffix}"


def _display_height(h: int, small: int) -> int:
    """Shown height of an ``h``-pixel image: small ones enlarged by a whole factor (crisp
    pixels), large ones shrunk to fit the page."""
    return h * math.ceil(small / h) if h < small else min(h, 2 * small)


def _metrics_section(metrics: dict) -> str:
    ssim = metrics.get("ssim")
    headline = (
        f'<p class="headline">PSNR <b>{metrics["psnr"]:.2f} dB</b>'
        + (f" &nbsp; SSIM <b>{ssim:.4f}</b>" if ssim is not None else "")
        + f" &nbsp; on {metrics['num_views']} of {metrics['test_views_total']} test views"
        f" ({_every(metrics['every'])})</p>"
    )
    has_ssim = any("ssim" in r for r in metrics["per_view"])
    rows = [[r["view"], r["psnr"]] + ([r.get("ssim")] if has_ssim else []) for r in metrics["per_view"]]
    rows.append(["mean", metrics["psnr"]] + ([ssim] if has_ssim else []))
    per_view = _table(["view", "PSNR (dB)"] + (["SSIM"] if has_ssim else []), rows, "metrics")
    h, w = metrics["image_size"]
    facts = _kv_table(
        [
            ("model", metrics.get("model")),
            ("iterations", metrics.get("iterations")),
            ("training time (s)", metrics.get("train_seconds")),
            ("image size", f"{w}×{h}"),
            ("render time per view (s)", metrics.get("render_seconds_per_view")),
            (
                "samples per ray",
                metrics.get("samples_per_ray")
                if metrics.get("samples_per_ray") is not None
                else f"steps of {metrics.get('step_size', 0):.4g} through the occupied grid",
            ),
            ("SSIM", metrics.get("ssim_settings")),
            ("LPIPS", "not computed (its network weights come from the internet)"),
        ]
    )
    links = (
        '<p class="note">Raw files: <a href="metrics.json">metrics.json</a> · '
        '<a href="run.json">run.json</a> (versions and settings)</p>'
    )
    return _section(
        "metrics",
        "Metrics",
        headline + f'<div class="cols"><div class="scroll">{per_view}</div>'
        f"<div>{facts}{links}</div></div>" + _appearance_table(metrics),
    )


def _appearance_table(metrics: dict) -> str:
    """With per-image appearance codes: the right-half scores with the mean code and with a
    code fitted on the left half, and the protocol in words ("" without codes)."""
    app = metrics.get("appearance")
    if not app:
        return ""
    has_ssim = "ssim_right_mean" in app
    rows = [
        [r["view"], r.get("psnr_right_mean"), r.get("psnr_right_fitted")]
        + ([r.get("ssim_right_mean"), r.get("ssim_right_fitted")] if has_ssim else [])
        for r in metrics["per_view"]
    ]
    rows.append(
        ["mean", app.get("psnr_right_mean"), app.get("psnr_right_fitted")]
        + ([app.get("ssim_right_mean"), app.get("ssim_right_fitted")] if has_ssim else [])
    )
    header = ["view", "PSNR, mean code", "PSNR, fitted code"] + (
        ["SSIM, mean code", "SSIM, fitted code"] if has_ssim else []
    )
    return (
        f"<h3>Per-image appearance (right half of each test view)</h3>{_table(header, rows, 'appearance')}"
        f'<p class="note">Protocol: {_e(app.get("protocol", ""))}.</p>'
    )


def _training_section(log_path: Path | None, linked: bool) -> str:
    if log_path is None or not log_path.exists():
        return _section("training", "Training", '<p class="note">No training log was given.</p>')
    log = read_train_log(log_path)
    if not log or len(log.get("seconds", [])) == 0:
        return _section("training", "Training", '<p class="note">The training log is empty.</p>')
    last = {k: float(v[-1]) for k, v in log.items()}
    text = (
        f"<p>{int(last['iteration'])} iterations in {last['seconds']:.1f} s; last logged train-batch PSNR "
        f"{last['train_psnr']:.2f} dB, loss {last['loss']:.5f}."
        + (' <a href="train_log.csv">train_log.csv</a>' if log_path.name == "train_log.csv" and linked else "")
        + "</p>"
    )
    return _section(
        "training", "Training", text + f'<img class="plot" alt="training curves" src="{training_plot(log)}">'
    )


def _camera_section(data_dir: Path | None, image_size: list[int], points_ply: Path | None) -> str:
    if data_dir is None:
        return ""
    from pipeline.dataset import frame_intrinsics, read_split

    h, w = image_size
    cameras, meta = {}, None
    for split in ("train", "test"):
        try:
            cams = read_split(data_dir, split)
        except PipelineError:
            continue
        meta = cams.meta
        K = frame_intrinsics(cams.meta, cams.frames[0], w, h)
        cameras[split] = (cams.c2w, K)
    if not cameras:
        return _section("cameras", "Cameras", f'<p class="note">No cameras could be read from {_e(data_dir)}.</p>')
    points = colours = None
    note = "The dataset's cameras (no sparse points: a synthetic or prepared dataset)."
    if points_ply is not None and Path(points_ply).exists():
        points, colours = read_ply(points_ply, STAGE)
        transform = (meta or {}).get("normalization", {}).get("transform")
        if transform is not None:  # the points live in COLMAP's world; the cameras were normalised
            T = np.asarray(transform, dtype=np.float64)
            points = points @ T[:3, :3].T + T[:3, 3]
        note = (
            f"Recovered camera poses (COLMAP, normalised as in the transforms JSON) and "
            f"{len(points)} sparse points, coloured as seen."
        )
    plot = camera_plot(cameras, w, h, points, colours)
    counts = ", ".join(f"{len(c2w)} {split}" for split, (c2w, _) in cameras.items())
    return _section(
        "cameras", "Cameras", f'<p>{_e(note)} {counts} views.</p><img class="plot" alt="camera poses" src="{plot}">'
    )


def _capture_section(frames_json: Path | None, sfm_json: Path | None) -> str:
    parts = []
    if frames_json is not None and Path(frames_json).exists():
        frames = FramesRecord.from_json(_read_json(frames_json, "frame report"), frames_json, STAGE)
        parts.append(_frames_part(frames))
    if sfm_json is not None and Path(sfm_json).exists():
        parts.append(_sfm_part(SfmRecord.from_json(_read_json(sfm_json, "SfM report"), sfm_json, STAGE)))
    if not parts:
        return ""
    return _section("capture", "Capture", "\n".join(parts))


def _frames_part(rep: FramesRecord) -> str:
    """Frame selection: the source and summary of frames.json, dropped frames by reason, the sharpness plot."""
    pairs = [(f"source {k}", v) for k, v in rep.source.items()] + [
        (k.replace("_", " "), v) for k, v in rep.summary.items()
    ]
    # Counted by reason code, each shown with the sentence of its first frame.
    reasons: dict[str, tuple[str, int]] = {}
    for f in rep.frames:
        if not f.kept:
            sentence, n = reasons.get(f.reason_code, (f.reason, 0))
            reasons[f.reason_code] = (sentence, n + 1)
    pairs += [(f"not kept: {r}", n) for r, n in reasons.values()]
    plot = sharpness_plot(rep.frames)
    return (
        "<h3>Frame selection</h3>"
        + _kv_table(pairs)
        + (f'<img class="plot" alt="frame sharpness" src="{plot}">' if plot else "")
    )


def _sfm_part(sfm: SfmRecord) -> str:
    """Structure from motion: the kept model's numbers from sfm.json, then every attempt."""
    cam, und, match = sfm.camera, sfm.undistorted_camera, sfm.matching
    params = ", ".join(f"{n}={p:.4g}" for n, p in zip(str(cam["params_info"]).split(", "), cam["params"]))
    dropped = sfm.dropped
    pairs = [
        ("registered frames", f"{sfm.registered} of {sfm.total} ({100 * sfm.registered_ratio:.1f} %)"),
        ("sparse points", sfm.points3D),
        ("mean reprojection error (px)", sfm.mean_reprojection_error_px),
        ("mean track length", sfm.mean_track_length),
        ("models (registered frames each)", sfm.models),
        ("matcher", match["method"]),
        ("loop detection", match.get("loop_detection")),
        ("verified pairs", match["verified_pairs"]),
        ("median inliers per pair", match["median_inliers"]),
        ("camera", f"{cam['model']} {cam['width']}×{cam['height']}: {params}"),
        ("undistorted to", f"{und['camera_model']}, border pixels {100 * und['border_fraction']:.2f} %"),
        ("phase timings (s)", sfm.timings_s),
        ("auto settings", {k: v["value"] for k, v in sfm.auto.items()} or None),
        ("repeatable (threads)", f"{_fmt(sfm.repeatable)} ({sfm.threads})"),
        (
            "not registered",
            ", ".join(dropped[:20]) + (f" … ({len(dropped)} in all)" if len(dropped) > 20 else "")
            if dropped
            else "none",
        ),
    ]
    return "<h3>Structure from motion (COLMAP)</h3>" + _kv_table(pairs) + _attempts_table(sfm)


def _attempts_table(sfm: SfmRecord) -> str:
    """One row per attempt of the sfm stage's ladder: what it changed, its settings, time and result."""
    if not sfm.attempts:
        return ""
    rows = [
        [
            a.attempt,
            a.change,
            a.described,
            "; ".join(f"{k} {v:.1f}" for k, v in a.seconds.items()),
            f"{a.registered} of {a.total}",
            a.models,
            a.mean_reprojection_error_px,
            a.camera_problem or "",
            "kept" if a.kept else "",
        ]
        for a in sfm.attempts
    ]
    return (
        "<h4>Attempts (the sfm stage changes one setting at a time until a model is good; see sfm.attempts)</h4>"
        + _table(
            ["#", "change", "settings", "seconds", "registered", "models", "error (px)", "problem", ""],
            rows,
            "attempts",
        )
    )


def _benchmark_section(files) -> str:
    """The stages table, from the benchmark files of the stages before the page (this stage's
    own is written only after it ends). Without benchmark files (a run without Snakemake)
    there is no table."""
    if not files:
        return ""
    rows = read_benchmarks(files)
    note = f"From Snakemake's benchmark files of the runs that made this result ({_e(Path(files[0]).parent)}/)."
    table = _table(
        ["stage", "wall time (s)", "peak memory (MB)", "CPU time (s)"],
        [[r["stage"], r["s"], r["max_rss_mb"], r["cpu_time_s"]] for r in rows],
        "benchmarks",
    )
    return _section("stages", "Stages", table + f'<p class="note">{note}</p>')


def _renders_section(out_dir: Path, metrics: dict) -> str:
    h, w = metrics["image_size"]
    scale = _display_height(h, THUMB_PX) / h
    cards = []
    for row in metrics["per_view"]:
        view = row["view"]
        caption = f"{view}: PSNR {row['psnr']:.2f} dB" + (f", SSIM {row['ssim']:.3f}" if "ssim" in row else "")
        imgs = []
        if (out_dir / "renders" / f"{view}.png").exists():
            imgs.append(
                f'<img src="renders/{_e(view)}.png" alt="{_e(view)} prediction and ground truth" '
                f'width="{round(2 * w * scale)}" height="{round(h * scale)}">'
            )
        if (out_dir / "depth" / f"{view}.png").exists():
            imgs.append(
                f'<img src="depth/{_e(view)}.png" alt="{_e(view)} depth" '
                f'width="{round(w * scale)}" height="{round(h * scale)}">'
            )
        cards.append(f"<figure>{' '.join(imgs)}<figcaption>{_e(caption)}</figcaption></figure>")
    legend = (
        '<p class="note">Each view: prediction | ground truth, then depth (near: warm, far: cool; empty: white).</p>'
    )
    return _section("renders", "Test renders", legend + f'<div class="grid">{"".join(cards)}</div>')


def _write_poster(video: Path, poster: Path) -> bool:
    """The video's first frame as a PNG (shown before playing, or where H.264 does not play)."""
    import imageio.v3 as iio

    try:
        frame = iio.imread(video, index=0, plugin="FFMPEG")
    except Exception:  # a poster is a convenience: without one the <video> tag still works
        return False
    iio.imwrite(poster, frame)
    return True


VIDEO_PATHS = {
    "orbit": ("Orbit video", "Novel views on a circle around the scene"),
    "capture": (
        "Video along the capture",
        "Novel views on a smooth path through the registered cameras, at the capture's own height and distance",
    ),
}


def _video_section(out_dir: Path, metrics: dict, info: dict | None) -> str:
    video = out_dir / "video.mp4"
    if not video.exists():
        return _section("video", "Video", '<p class="note">No video was rendered (evaluate.video_frames: 0).</p>')
    info = info or {"path": "orbit", "size": metrics["image_size"]}
    title, what = VIDEO_PATHS.get(
        info["path"],
        ("Video along a camera path", f"Novel views along the camera path {html.escape(str(info['path']))}"),
    )
    h, w = info.get("size") or metrics["image_size"]
    scale = _display_height(h, 2 * THUMB_PX) / h
    poster = f' poster="{POSTER_NAME}"' if _write_poster(video, out_dir / POSTER_NAME) else ""
    return _section(
        "video",
        title,
        f'<video controls loop muted playsinline width="{round(w * scale)}" '
        f'height="{round(h * scale)}"{poster} '
        f'src="video.mp4">Your browser cannot play <a href="video.mp4">video.mp4</a>.</video>'
        f'<p class="note">{what} (evaluate.path; <a href="video.mp4">video.mp4</a>).</p>',
    )


# ----------------------------------------------------------------------------- the page


def write_report(
    out_dir: str | Path,
    metrics: dict,
    train_log: str | Path | None = None,
    *,
    video: dict | None = None,
    data_dir: str | Path | None = None,
    frames_json: str | Path | None = None,
    sfm_json: str | Path | None = None,
    points_ply: str | Path | None = None,
    benchmarks=None,
    title: str | None = None,
) -> Path:
    """Write ``out_dir/report.html`` for a finished evaluation; returns its path.

    ``out_dir`` already holds what the page links to (renders/, depth/, video.mp4, metrics.json,
    run.json, train_log.csv). ``train_log``: the log to plot (normally ``out_dir/train_log.csv``);
    ``video``: video.json's content (what video.mp4 shows); ``data_dir``: the dataset, for the
    cameras; ``frames_json``/``sfm_json``/``points_ply``: the capture stages' reports and sparse
    points; ``benchmarks``: Snakemake's benchmark files of the earlier stages. Each is optional.
    """
    out_dir = Path(out_dir)
    title = title or out_dir.name.lstrip(".").split(".")[0]
    path_or_none = lambda p: Path(p) if p is not None else None  # noqa: E731
    log_path = path_or_none(train_log)
    if log_path is not None and (out_dir / log_path.name).exists():
        log_path = out_dir / log_path.name  # link the copy beside the page
    body = [
        _metrics_section(metrics),
        _training_section(log_path, log_path is not None and log_path.parent == out_dir),
        _camera_section(path_or_none(data_dir), metrics["image_size"], path_or_none(points_ply)),
        _capture_section(path_or_none(frames_json), path_or_none(sfm_json)),
        _benchmark_section(benchmarks),
        _renders_section(out_dir, metrics),
        _video_section(out_dir, metrics, video),
    ]
    path = out_dir / REPORT_NAME
    write_text(path, _page(title, metrics, body))
    return path


def _page(title: str, metrics: dict, sections: list[str]) -> str:
    """The whole HTML page around its sections (empty ones left out)."""
    stamp = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    versions = (
        f"video2nerf {_e(metrics.get('pipeline_version', ''))} · torch {_e(metrics.get('torch_version', ''))}"
        f" · written {_e(stamp)}"
    )
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}: video2nerf report</title>
<style>{CSS}</style>
</head>
<body>
<h1>{_e(title)}</h1>
<p class="sub">{versions}</p>
{"".join(part + chr(10) for part in sections if part)}
</body>
</html>
"""
