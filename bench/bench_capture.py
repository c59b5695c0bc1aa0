"""Benchmark of the capture stages: extract_frames + sfm + to_transforms on a synthetic video.

    python bench/bench_capture.py [--frames 100] [--width 960] [--height 540] [--keep DIR]

Renders a ``--frames``-frame orbit video at ``--width``×``--height`` (not timed), then times
the three stages with the default config (frames.target = the frame count, so every frame
is kept) and checks the recovered cameras against the ground truth. Prints a table (with what
the ``auto`` sfm settings became and the attempts sfm made) and writes
``bench/out/bench_capture.json``. Goal on the 2-core machine: the three stages in <= 90 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from capture_fixtures import pose_accuracy, write_orbit_video  # noqa: E402

from pipeline import config, sfm, transforms, video  # noqa: E402

GOAL_S = 90.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=540)
    parser.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temporary one)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "bench_capture.json"))
    args = parser.parse_args()

    settings = config.resolve()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_capture_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    truth = write_orbit_video(work / "video.mp4", args.frames, args.width, args.height)
    render_s = time.perf_counter() - t0

    timings, cpu = {}, {}
    t, c = time.perf_counter(), time.process_time()
    frames = video.extract_frames(
        work / "video.mp4",
        work / "images",
        work / "frames.json",
        {**settings["frames"], "target": args.frames},
        progress=False,
    )
    timings["extract_frames"], cpu["extract_frames"] = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    report = sfm.run_sfm(
        work / "images",
        work / "colmap",
        work / "images_undistorted",
        settings["sfm"],
        work / "frames.json",
        progress=False,
    )
    timings["sfm"], cpu["sfm"] = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    transforms.colmap_to_transforms(work / "colmap", work / "images_undistorted", work, settings["transforms"])
    timings["to_transforms"], cpu["to_transforms"] = time.perf_counter() - t, time.process_time() - c
    total = sum(timings.values())

    size = frames["summary"]["size"]
    accuracy = pose_accuracy(work, work / "frames.json", truth, size[0] / args.width, report["camera"])
    result = {
        "video": {"frames": args.frames, "width": args.width, "height": args.height, "render_s": round(render_s, 2)},
        "frames_written": frames["summary"]["kept"],
        "frame_size": size,
        "seconds": {k: round(v, 2) for k, v in timings.items()},
        "total_s": round(total, 2),
        # CPU time of all threads: on a machine shared with other jobs it says more than the wall time.
        "cpu_seconds": {k: round(v, 2) for k, v in cpu.items()},
        "goal_s": GOAL_S,
        "within_goal": total <= GOAL_S,
        "sfm_phases_s": report["timings_s"],
        "sfm_auto": {k: {"value": v["value"], "why": v["why"]} for k, v in report["auto"].items()},
        "sfm_attempts": [a["summary"] for a in report["attempts"]],
        "sfm_threads": report["threads"],
        "sfm_repeatable": report["repeatable"],
        "registered": report["registered"],
        "points3D": report["points3D"],
        "mean_reprojection_error_px": report["mean_reprojection_error_px"],
        "matching": {k: v for k, v in report["matching"].items() if k != "note"},
        "accuracy": {k: round(v, 5) if isinstance(v, float) else v for k, v in accuracy.items()},
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "machine": {
            "cpus": os.cpu_count(),
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "python": platform.python_version(),
        },
        "settings": {"sfm": settings["sfm"], "frames": {**settings["frames"], "target": args.frames}},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(
        f"\ncapture benchmark: {args.frames}-frame video {args.width}x{args.height} "
        f"(rendered in {render_s:.1f} s, not counted)"
    )
    for name, sec in timings.items():
        print(f"  {name:<15} {sec:7.2f} s   (CPU {cpu[name]:7.2f} s)")
    for name, sec in report["timings_s"].items():
        print(f"    sfm: {name:<24} {sec:7.2f} s")
    for key, value in report["auto"].items():
        print(f"    sfm: {key}: auto -> {value['value']} ({value['why']})")
    for summary in (a["summary"] for a in report["attempts"]):
        print(f"    sfm: attempt {summary}")
    print(
        f"  {'total':<15} {total:7.2f} s   (goal <= {GOAL_S:.0f} s: {'met' if total <= GOAL_S else 'MISSED'}; "
        f"1-min load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)"
    )
    print(
        f"  registered {report['registered']}/{report['total']}, median rotation error "
        f"{accuracy['median_rotation_deg']:.3f} deg, median centre error "
        f"{100 * accuracy['median_centre_err_rel']:.3f} % of the radius, focal error "
        f"{100 * accuracy['focal_err_rel']:.2f} %, median reprojection of test points "
        f"{accuracy['median_pixel_err']:.2f} px"
    )
    print(f"  -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
