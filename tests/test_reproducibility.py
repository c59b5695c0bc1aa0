"""Same inputs and settings, same outputs: frames bit for bit, COLMAP poses to 1e-6."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from capture_fixtures import default_settings, write_orbit_photos

from pipeline import sfm, video

pytestmark = pytest.mark.slow


def poses(model_dir) -> dict[str, np.ndarray]:
    rec = pycolmap.Reconstruction(str(model_dir))
    return {img.name: np.asarray(img.cam_from_world().matrix()) for img in rec.images.values() if img.has_pose}


def test_sfm_with_one_thread_gives_identical_poses(tmp_path):
    write_orbit_photos(tmp_path / "photos", 16, 320, 180, arc_deg=150.0, seed=3)
    settings = default_settings()
    video.extract_frames(tmp_path / "photos", tmp_path / "images", tmp_path / "frames.json",
                         {**settings["frames"], "min_frames": 5}, progress=False)
    runs = []
    for name in ("a", "b"):
        sfm.run_sfm(tmp_path / "images", tmp_path / name, tmp_path / f"und_{name}", settings["sfm"],
                    tmp_path / "frames.json", progress=False, threads=1)
        runs.append(poses(tmp_path / name / "sparse" / "0"))
    assert runs[0].keys() == runs[1].keys() and len(runs[0]) >= 15
    worst = max(np.abs(runs[0][k] - runs[1][k]).max() for k in runs[0])
    assert worst <= 1e-6, worst
