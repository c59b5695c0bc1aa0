"""Kill each stage with SIGKILL while it writes: nothing it leaves may pass for a finished output,
and a rerun completes. (Every stage writes a temporary name beside its output, then renames.)"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from capture_fixtures import write_orbit_video

from pipeline.dataset import load_split
from tests.conftest import TINY, make_lego_subset

pytestmark = pytest.mark.slow


def writing(p: Path) -> bool:
    return p.name.startswith(".") and p.name.endswith((".partial", ".tmp"))


def kill_while_writing(cmd: list[str], watch: Path, env: dict, timeout: float = 300) -> bool:
    """Run ``cmd``; SIGKILL it once a temporary (``.*.tmp``) appears in ``watch`` (for training:
    once it has saved a resumable checkpoint, i.e. mid-run). True if it was killed."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + timeout
    while proc.poll() is None and time.time() < deadline:
        if watch.exists() and any(writing(p) or p.name == "last.pt" for p in watch.iterdir()):
            time.sleep(0.05)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.01)
    proc.wait()
    return False


@pytest.fixture(scope="module")
def work(tmp_path_factory, lego_dir):
    root = tmp_path_factory.mktemp("kill")
    write_orbit_video(root / "video.mp4", 30, 480, 270)
    make_lego_subset(lego_dir, root / "lego_src", {"train": 12, "val": 2, "test": 3})
    return root


def stage(name: str, *args: str, settings: list[str] = (), progress_flag: bool = True) -> list[str]:
    return [sys.executable, "-m", "pipeline", name, *args] + (["--no-progress"] if progress_flag else []) + [
        a for s in settings for a in ("--set", s)]


# (stage, command, folder its temporaries appear in, check that the finished outputs are whole)
STAGES = [
    ("prepare_lego", lambda w: [sys.executable, "-m", "pipeline", "prepare_lego", "--source", str(w / "lego_src"),
                                "--out", str(w / "lego"), "--resolution", "50"],
     lambda w: w, lambda w: len(load_split(w / "lego", "train")) == 12),
    ("extract_frames", lambda w: stage("extract_frames", "--source", str(w / "video.mp4"), "--out", str(w / "images"),
                                       "--report", str(w / "frames.json"), settings=["frames.target=24"]),
     lambda w: w, lambda w: len(json.loads((w / "frames.json").read_text())["frames"]) > 0
     and len(list((w / "images").glob("*.png"))) >= 20),
    ("sfm", lambda w: stage("sfm", "--images", str(w / "images"), "--frames-json", str(w / "frames.json"),
                            "--out", str(w / "colmap"), "--undistorted", str(w / "und")),
     lambda w: w, lambda w: json.loads((w / "colmap" / "sfm.json").read_text())["registered"] >= 20),
    ("to_transforms", lambda w: stage("to_transforms", "--colmap", str(w / "colmap"), "--undistorted", str(w / "und"),
                                      "--out", str(w), progress_flag=False),
     lambda w: w, lambda w: len(load_split(w, "train")) > 0 and len(load_split(w, "test")) > 0),
    ("train", lambda w: stage("train", "--data", str(w / "lego"), "--out", str(w / "run"),
                              settings=TINY + ["train.iterations=1000", "train.checkpoint_every=100"]),
     lambda w: w / "run" / "checkpoints", lambda w: (w / "run" / "model.pt").exists()),
    ("evaluate", lambda w: stage("evaluate", "--model", str(w / "run" / "model.pt"), "--data", str(w / "lego"),
                                 "--out", str(w / "res"), settings=TINY),
     lambda w: w, lambda w: "psnr" in json.loads((w / "res" / "metrics.json").read_text())),
]
OUTPUTS = {"prepare_lego": ["lego"], "extract_frames": ["images", "frames.json"], "sfm": ["colmap", "und"],
           "to_transforms": ["transforms_train.json"], "train": ["run/model.pt", "run/train_log.csv"],
           "evaluate": ["res"]}


@pytest.mark.parametrize("name, command, watch, complete", STAGES, ids=[s[0] for s in STAGES])
def test_killed_stage_leaves_no_trusted_output_and_reruns(work, subprocess_env, name, command, watch, complete):
    killed = kill_while_writing(command(work), watch(work), subprocess_env)
    print(f"{name}: {'killed while writing' if killed else 'finished before a temporary was seen'}")
    if killed:
        # Whatever a killed stage leaves is either absent or whole (the kill may land just after
        # the final rename): never a partial output a later stage would trust.
        left = [out for out in OUTPUTS[name] if (work / out).exists()]
        assert not left or complete(work), f"{name} killed mid-write left partial {left}"
    rerun = subprocess.run(command(work), env=subprocess_env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert complete(work)
    leftovers = [p for p in watch(work).rglob(".*") if writing(p)]
    assert not leftovers, leftovers
