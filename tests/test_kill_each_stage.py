"""Kill each stage with SIGKILL at its final rename: nothing it leaves may pass for a finished
output, and a rerun completes and clears what the kill left.

The kill lands at the same place every run: the test-only hook of pipeline/io.py
(VIDEO2NERF_PAUSE_BEFORE_RENAME) stops the stage just before it renames its finished output into
place, with everything else done, and says so in a marker file; the test kills it there."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from capture_fixtures import write_orbit_video

from pipeline.checkpoint import load_state
from pipeline.dataset import load_split
from pipeline.io import PAUSE_ENV
from tests.conftest import TINY, make_lego_subset

pytestmark = pytest.mark.slow


def kill_at_rename(cmd: list[str], target: Path, env: dict, timeout: float = 300) -> Path:
    """Run ``cmd`` with the pause hook set for ``target``; SIGKILL it while it waits to rename its
    temporary onto ``target``. Returns that temporary (never renamed)."""
    marker = target.parent / f".{target.name}.paused"
    marker.unlink(missing_ok=True)
    with tempfile.TemporaryFile("w+") as errors:
        proc = subprocess.Popen(cmd, env={**env, PAUSE_ENV: target.name}, stdout=subprocess.DEVNULL, stderr=errors)
        deadline = time.time() + timeout
        while not marker.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if not marker.exists():
            errors.seek(0)
            pytest.fail(
                f"{cmd[3]} never reached the rename of {target} (exit code {proc.returncode}): {errors.read()[-2000:]}"
            )
    assert proc.returncode == -signal.SIGKILL  # killed there, not finished
    tmp = Path(marker.read_text().strip())
    marker.unlink()
    return tmp


@pytest.fixture(scope="module")
def capture_work(tmp_path_factory) -> Path:
    """A synthetic capture for the capture stages (no Lego needed)."""
    root = tmp_path_factory.mktemp("kill_capture")
    write_orbit_video(root / "video.mp4", 30, 480, 270)
    return root


@pytest.fixture(scope="module")
def lego_work(tmp_path_factory, lego_dir) -> Path:
    root = tmp_path_factory.mktemp("kill_lego")
    make_lego_subset(lego_dir, root / "lego_src", {"train": 12, "val": 2, "test": 3})
    return root


def stage(name: str, *args: str, settings: list[str] = (), progress_flag: bool = True) -> list[str]:
    return (
        [sys.executable, "-m", "pipeline", name, *args]
        + (["--no-progress"] if progress_flag else [])
        + [a for s in settings for a in ("--set", s)]
    )


TRAIN = TINY + ["train.iterations=60", "train.checkpoint_every=25", "train.log_every=10"]


def checkpoint_step(w: Path) -> int:
    return int(load_state(w / "run" / "checkpoints" / "last.pt")["step"])


# stage: (work folder fixture, command, the output whose rename is killed, is a finished copy of
# that output whole, are all the stage's outputs complete)
STAGES = {
    "prepare_lego": (
        "lego_work",
        lambda w: [
            sys.executable,
            "-m",
            "pipeline",
            "prepare_lego",
            "--source",
            str(w / "lego_src"),
            "--out",
            str(w / "lego"),
            "--resolution",
            "50",
        ],
        "lego",
        lambda t: (t / "prepare.json").exists(),
        lambda w: len(load_split(w / "lego", "train")) == 12,
    ),
    "extract_frames": (
        "capture_work",
        lambda w: stage(
            "extract_frames",
            "--source",
            str(w / "video.mp4"),
            "--out",
            str(w / "images"),
            "--report",
            str(w / "frames.json"),
            settings=["frames.target=24"],
        ),
        "frames.json",
        lambda t: len(json.loads(t.read_text())["frames"]) > 0,
        lambda w: (
            len(json.loads((w / "frames.json").read_text())["frames"]) > 0
            and len(list((w / "images").glob("*.png"))) >= 20
        ),
    ),
    "sfm": (
        "capture_work",
        lambda w: stage(
            "sfm",
            "--images",
            str(w / "images"),
            "--frames-json",
            str(w / "frames.json"),
            "--out",
            str(w / "colmap"),
            "--undistorted",
            str(w / "und"),
        ),
        "colmap",
        lambda t: json.loads((t / "sfm.json").read_text())["registered"] >= 20,
        lambda w: (
            json.loads((w / "colmap" / "sfm.json").read_text())["registered"] >= 20
            and len(list((w / "und").rglob("*.png"))) >= 20
        ),
    ),
    "to_transforms": (
        "capture_work",
        lambda w: stage(
            "to_transforms",
            "--colmap",
            str(w / "colmap"),
            "--undistorted",
            str(w / "und"),
            "--out",
            str(w),
            progress_flag=False,
        ),
        # written val, test, train: train, the one later stages look for, last
        "transforms_train.json",
        lambda t: len(json.loads(t.read_text())["frames"]) > 0,
        lambda w: len(load_split(w, "train")) > 0 and len(load_split(w, "test")) > 0,
    ),
    "train": (
        "lego_work",
        lambda w: stage("train", "--data", str(w / "lego"), "--out", str(w / "run"), settings=TRAIN),
        "run/model.pt",
        lambda t: load_state(t)["step"] == 60,
        lambda w: load_state(w / "run" / "model.pt")["step"] == 60,
    ),
    "evaluate": (
        "lego_work",
        lambda w: stage(
            "evaluate",
            "--model",
            str(w / "run" / "model.pt"),
            "--data",
            str(w / "lego"),
            "--out",
            str(w / "res"),
            settings=TINY,
        ),
        "res",
        lambda t: "psnr" in json.loads((t / "metrics.json").read_text()),
        lambda w: "psnr" in json.loads((w / "res" / "metrics.json").read_text()),
    ),
    "render_video": (
        "lego_work",
        lambda w: stage(
            "render_video",
            "--model",
            str(w / "run" / "model.pt"),
            "--data",
            str(w / "lego"),
            "--out",
            str(w / "video"),
            settings=TINY,
        ),
        "video",
        lambda t: json.loads((t / "video.json").read_text())["frames"] == 2 and (t / "video.mp4").is_file(),
        lambda w: (w / "video" / "video.mp4").is_file(),
    ),
    "scene_report": (
        "lego_work",
        lambda w: stage(
            "scene_report",
            "--eval",
            str(w / "res"),
            "--video",
            str(w / "video"),
            "--out",
            str(w / "scene"),
            "--train-log",
            str(w / "run" / "train_log.csv"),
            "--data",
            str(w / "lego"),
            progress_flag=False,
        ),
        "scene",
        lambda t: (t / "report.html").is_file() and (t / "video.mp4").is_file() and (t / "metrics.json").is_file(),
        lambda w: (w / "scene" / "report.html").is_file(),
    ),
    "export": (
        "lego_work",
        lambda w: stage(
            "export",
            "--model",
            str(w / "run" / "model.pt"),
            "--data",
            str(w / "lego"),
            "--out",
            str(w / "export"),
            settings=TINY + ["export.resolution=24", "export.density_threshold=0.3", "export.point_stride=8"],
        ),
        "export",
        lambda t: json.loads((t / "export.json").read_text())["mesh"]["faces"] > 0,
        lambda w: (w / "export" / "mesh.glb").is_file() and (w / "export" / "points.ply").is_file(),
    ),
}


def leftovers(target: Path) -> list[Path]:
    """What a write of ``target`` leaves beside it: temporaries, parked folders, pause markers."""
    return [p for p in target.parent.iterdir() if p.name.startswith(f".{target.name}.")]


@pytest.mark.parametrize("name", list(STAGES))
def test_killed_stage_leaves_no_trusted_output_and_reruns(request, subprocess_env, name):
    fixture, command, output, whole, complete = STAGES[name]
    work = request.getfixturevalue(fixture)
    target = work / output
    tmp = kill_at_rename(command(work), target, subprocess_env)
    # Killed with its output finished but not yet renamed: the output is absent (Snakemake and
    # the next stage see nothing), the temporary holds the whole thing.
    assert not target.exists(), f"{name}: {target} exists although the kill came before its rename"
    assert tmp.exists() and tmp.name.endswith(".partial") and whole(tmp)
    if name == "train":
        assert checkpoint_step(work) == 50  # killed after its last checkpoint: the rerun resumes

    rerun = subprocess.run(command(work), env=subprocess_env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert complete(work)
    assert not leftovers(target), leftovers(target)
    if name == "train":
        assert "resuming from" in rerun.stdout and "at iteration 50" in rerun.stdout, rerun.stdout[-2000:]


def test_a_stage_killed_while_replacing_its_output_leaves_the_old_one_whole(lego_work, subprocess_env):
    # evaluate run a second time (snakemake --forcerun evaluate) and killed as it replaces res/.
    fixture, command, output, whole, complete = STAGES["evaluate"]
    target = lego_work / output
    assert complete(lego_work), "needs the evaluate stage's output from the test above"
    before = (target / "metrics.json").read_text()
    kill_at_rename(command(lego_work), target, subprocess_env)
    assert (target / "metrics.json").read_text() == before and complete(lego_work)
    assert leftovers(target)  # the new temporary, cleared by the next write
    rerun = subprocess.run(command(lego_work), env=subprocess_env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert complete(lego_work) and not leftovers(target), leftovers(target)
