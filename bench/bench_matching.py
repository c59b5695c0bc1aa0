"""Benchmark of COLMAP's matchers: exhaustive against sequential + loop detection, by frame count.

    python bench/bench_matching.py [--frames 10 20 30 40 60] [--width 640] [--height 360] [--threads -1]

For each frame count N, the first N frames of one synthetic orbit video's frames (rendered
once, not timed) get SIFT features with the settings ``sfm`` resolves for them (not timed);
then two copies of that database are matched and timed: every pair (exhaustive), and the
stage's sequential matching (``sfm.sequential_overlap`` following frames, quadratic overlap
as configured, loop detection with a vocabulary tree built from the frames, its build
included). Prints a table and the crossover, the N at which exhaustive starts to cost more
than sequential (interpolated): ``sfm.matcher: auto`` matches that many video frames or fewer
exhaustively (``pipeline.sfm.EXHAUSTIVE_MAX_FRAMES``). Writes ``bench/out/bench_matching.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline import config, sfm, synthetic  # noqa: E402


def time_matching(db: Path, work: Path, attempt: sfm.Attempt, settings: dict, threads: int) -> float:
    """Seconds to match ``db`` (a fresh copy) with ``attempt``'s matcher."""
    import pycolmap

    trial = work / f"{attempt.matcher}.db"
    shutil.copyfile(db, trial)
    space = sfm.Workspace(work, work, [], settings, threads, pycolmap.Device.auto)
    space.matched[attempt.features_key] = set()
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    space._match(attempt, trial, seconds)
    return time.perf_counter() - t0


def crossover_frames(rows: list[dict]) -> float | None:
    """The frame count at which exhaustive starts to cost more than sequential: the ratio of
    their times interpolated linearly to 1 between the two measured counts around it."""
    for a, b in zip(rows, rows[1:]):
        if a["ratio"] <= 1.0 < b["ratio"]:
            return round(a["frames"] + (b["frames"] - a["frames"]) * (1.0 - a["ratio"]) / (b["ratio"] - a["ratio"]), 1)
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[10, 20, 30, 40, 60])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--threads", type=int, default=-1)
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "bench_matching.json"))
    args = parser.parse_args()

    import pycolmap

    pycolmap.logging.minloglevel = 2
    settings = config.resolve()["sfm"]
    work = Path(tempfile.mkdtemp(prefix="bench_matching_"))
    images = work / "images"
    images.mkdir()
    n_max = max(args.frames)
    _, views = synthetic.render_orbit(n_max, args.width, args.height)  # frames 3.75 deg apart at 96
    for i, view in enumerate(views):
        cv2.imwrite(str(images / f"frame_{i:05d}.png"), view[:, :, ::-1])
    names = sfm.list_images(images)
    probe = sfm.probe_features(work, images, names, settings["max_num_features"], args.threads, pycolmap.Device.auto)
    first_octave, why = sfm.choose_first_octave(settings["first_octave"], probe)

    rows = []
    for n in sorted(args.frames):
        run = work / f"n{n}"
        run.mkdir()
        base = sfm.Attempt(
            "bench",
            first_octave,
            settings["max_num_features"],
            "exhaustive",
            settings["sequential_overlap"],
            settings["quadratic_overlap"],
            settings["camera_model"],
            "incremental",
        )
        sfm.extract_features(run / "features.db", images, names[:n], base, args.threads, pycolmap.Device.auto)
        exhaustive = time_matching(run / "features.db", run, base, settings, args.threads)
        sequential = time_matching(
            run / "features.db", run, dataclasses.replace(base, matcher="sequential"), settings, args.threads
        )
        rows.append(
            {
                "frames": n,
                "exhaustive_s": round(exhaustive, 2),
                "sequential_loop_s": round(sequential, 2),
                "ratio": round(exhaustive / sequential, 3),
            }
        )
        print(
            f"  {n:4d} frames: exhaustive {exhaustive:7.2f} s, sequential + loop {sequential:7.2f} s "
            f"(x{exhaustive / sequential:.2f})",
            flush=True,
        )
        shutil.rmtree(run)
    crossover = crossover_frames(rows)
    result = {
        "frames": rows,
        "crossover_frames": crossover,
        "size": [args.width, args.height],
        "first_octave": first_octave,
        "first_octave_why": why,
        "settings": {
            k: settings[k] for k in ("max_num_features", "sequential_overlap", "quadratic_overlap", "loop_detection")
        },
        "current_EXHAUSTIVE_MAX_FRAMES": sfm.EXHAUSTIVE_MAX_FRAMES,
        "machine": {"cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2)},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    shutil.rmtree(work)
    print(
        f"matching benchmark, {args.width}x{args.height} frames, first_octave {first_octave}: exhaustive is "
        f"no dearer than sequential + loop detection up to {crossover} frames (interpolated) "
        f"(sfm.EXHAUSTIVE_MAX_FRAMES is {sfm.EXHAUSTIVE_MAX_FRAMES}; 1-min load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs) -> {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
