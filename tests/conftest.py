"""Shared fixtures. Lego is read by path (env LEGO_DIR, default ../shared/data/nerf_synthetic/lego),
the real captures too (env CAPTURES_DIR, default ../shared/data/captures)."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
LEGO_DIR = Path(os.environ.get("LEGO_DIR", REPO.parent / "shared" / "data" / "nerf_synthetic" / "lego"))
CAPTURES_DIR = Path(os.environ.get("CAPTURES_DIR", REPO.parent / "shared" / "data" / "captures"))


def shared_data(path: Path, what: str, hint: str) -> Path:
    """``path`` if it exists; else skip saying why, except under CI (CI=true), where missing
    shared data is a broken set-up that must fail the run, not shrink it."""
    if not path.exists():
        message = f"{what} not found at {path} ({hint})"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{message}. Under CI=true these tests must run, not skip.", pytrace=False)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def lego_dir() -> Path:
    """The Lego dataset (see :func:`shared_data`)."""
    shared_data(LEGO_DIR / "transforms_train.json", "Lego data", "set LEGO_DIR")
    return LEGO_DIR


@pytest.fixture(scope="session")
def kitchen_photos() -> Path:
    """The real kitchen capture's 25 photos (see ../shared/data/README.md and :func:`shared_data`)."""
    return shared_data(CAPTURES_DIR / "kitchen" / "photos", "the kitchen capture's photos", "set CAPTURES_DIR")


def make_lego_subset(src: Path, dst: Path, counts: dict[str, int]) -> Path:
    """A Lego-style folder with the first ``counts[split]`` frames of each split of ``src``."""
    for split, count in counts.items():
        meta = json.loads((src / f"transforms_{split}.json").read_text())
        meta["frames"] = meta["frames"][:count]
        (dst / split).mkdir(parents=True, exist_ok=True)
        for frame in meta["frames"]:
            name = Path(frame["file_path"]).name + ".png"
            shutil.copyfile(src / split / name, dst / split / name)
        (dst / f"transforms_{split}.json").write_text(json.dumps(meta))
    return dst


@pytest.fixture(scope="session")
def lego_subset(lego_dir, tmp_path_factory) -> Path:
    """20 train, 2 val, 3 test views of the real Lego scene (400×400)."""
    return make_lego_subset(lego_dir, tmp_path_factory.mktemp("lego_subset"), {"train": 20, "val": 2, "test": 3})


def write_synthetic_dataset(
    root: Path, size: int = 16, views: dict[str, int] | None = None, fov: float = 0.8, rgba: bool = True
) -> Path:
    """A small Lego-style dataset of random RGBA images on cameras around the origin."""
    import imageio.v3 as iio

    from pipeline.cameras import orbit_poses

    views = views or {"train": 4, "val": 1, "test": 2}
    rng = np.random.default_rng(0)
    for split, count in views.items():
        (root / split).mkdir(parents=True, exist_ok=True)
        poses = orbit_poses(count, 4.0, 30.0)
        frames = []
        for i, pose in enumerate(poses):
            channels = 4 if rgba else 3
            img = rng.integers(0, 256, (size, size, channels), dtype=np.uint8)
            iio.imwrite(root / split / f"r_{i}.png", img)
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": pose.tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": fov, "frames": frames}))
    return root


@pytest.fixture
def synthetic_dataset(tmp_path) -> Path:
    return write_synthetic_dataset(tmp_path / "scene")


@pytest.fixture
def subprocess_env() -> dict:
    """Environment for running `python -m pipeline` / snakemake from this interpreter's venv."""
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


TINY = [
    "model=nerf",
    "nerf.depth=3",
    "nerf.width=32",
    "nerf.skip=2",
    "nerf.pe_freqs=4",
    "train.batch_rays=256",
    "train.samples=16",
    "evaluate.samples=16",
    "evaluate.video_frames=2",
    "evaluate.every=1",
    "downscale=1",
    "train.lr=0.005",
    "train.lr_final=0.001",
]


# A tiny fast model whose schedule grows the grids (after steps 6 and 30) and rebuilds the
# occupancy mask (after 8, 16 and 40) within the first 60 steps: resume and reproducibility
# tests then cross every kind of model-internal state change.
TINY_TENSORF = [
    "model=tensorf",
    "tensorf.init_voxels=4096",
    "tensorf.final_voxels=13824",
    "tensorf.upsample_steps=[6, 30]",
    "tensorf.mask_steps=[8, 16, 40]",
    "tensorf.density_rank=4",
    "tensorf.app_rank=4",
    "tensorf.app_dim=8",
    "tensorf.mlp_width=16",
]


@pytest.fixture
def tiny_settings():
    """Settings of a tiny classic NeRF, for tests that train; extra KEY=VALUE strings override."""
    from pipeline.config import resolve

    def make(*overrides: str) -> dict:
        return resolve(overrides=TINY + list(overrides))

    return make


def scene_results(model: Path, data: Path, root: Path, settings: dict, name: str = "scene", **page) -> dict:
    """The three result stages as the workflow chains them: evaluate into root/eval,
    render_video into root/video, scene_report into root/<name>; returns the metrics. ``page``:
    scene_report's optional inputs (train_log, frames_json, benchmarks, ...)."""
    from pipeline.evaluate import evaluate
    from pipeline.render_video import render_video
    from pipeline.scene_report import scene_report

    metrics = evaluate(model, data, root / "eval", settings, progress=False)
    render_video(model, data, root / "video", settings, progress=False)
    scene_report(root / "eval", root / "video", root / name, data_dir=data, **page)
    return metrics
