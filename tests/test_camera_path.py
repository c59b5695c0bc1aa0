"""The video's camera paths: an orbit, a smooth path along the capture, a nerfstudio camera_path.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pipeline import PipelineError
from pipeline.camera_path import along_capture, choose_path, orbit, read_camera_path
from pipeline.cameras import look_at
from pipeline.dataset import load_split
from pipeline.render_video import capture_cameras, video_cameras
from tests.conftest import write_synthetic_dataset

K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])


def walk_around(n: int, radius: float = 3.0, height: float = 0.4, jitter: float = 0.0, seed: int = 0):
    """Cameras on most of a circle at eye level, looking at the centre, hand-held jitter optional."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.0, 1.5 * np.pi, n)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(n, height)], 1)
    eyes = eyes + jitter * rng.standard_normal(eyes.shape)
    return np.stack([look_at(e, [0.0, 0.0, 0.0]) for e in eyes])


def test_the_capture_path_runs_through_the_capture_at_its_height_and_distance():
    cams = walk_around(25, jitter=0.03)
    poses, Ks = along_capture(cams, K, 60)
    assert poses.shape == (60, 4, 4) and Ks.shape == (60, 3, 3) and np.allclose(Ks, K)
    # It starts at the first camera and ends at the last (an interpolating spline) ...
    assert np.allclose(poses[0], cams[0], atol=1e-9) and np.allclose(poses[-1], cams[-1], atol=1e-9)
    centres = poses[:, :3, 3]
    # ... stays at the capture's distance and height (no orbit from above) ...
    assert np.abs(np.linalg.norm(centres[:, :2], axis=1) - 3.0).max() < 0.15
    assert np.abs(centres[:, 2] - 0.4).max() < 0.1
    # ... keeps looking at the object, with proper rotations ...
    forward = -poses[:, :3, 2]
    to_centre = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
    assert (np.sum(forward * to_centre, axis=1) > 0.98).all()
    for R in poses[:, :3, :3]:
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    # ... and moves at an even speed, smoother than the jittery capture.
    speed = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert speed.max() < 1.5 * speed.mean()


def test_the_video_moves_at_an_even_speed_where_the_capture_did_not():
    """A walker who slows down: cameras bunched at the end of the arc. Parametrised by index,
    the video would crawl there; by distance travelled it keeps one pace."""
    angles = 1.5 * np.pi * np.sqrt(np.linspace(0.0, 1.0, 12))
    cams = np.stack([look_at([3.0 * np.cos(a), 3.0 * np.sin(a), 0.4], [0.0, 0.0, 0.0]) for a in angles])
    poses, _ = along_capture(cams, K, 40, keyframes=12)
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert speed.max() < 1.3 * speed.min()


def test_with_every_camera_a_keyframe_the_path_passes_through_each():
    cams = walk_around(7)
    poses, _ = along_capture(cams, K, 13, keyframes=7)  # frames 0, 2, 4, ... are the keyframes
    assert np.allclose(poses[::2, :3, 3], cams[:, :3, 3], atol=1e-2)


def test_a_camera_turning_on_the_spot_gives_a_path_that_turns():
    cams = np.stack([look_at([0.0, 0.0, 1.0], [math.cos(a), math.sin(a), 1.0]) for a in np.linspace(0, 1.0, 5)])
    poses, _ = along_capture(cams, K, 9)
    assert np.allclose(poses[:, :3, 3], [0.0, 0.0, 1.0])
    assert np.allclose(poses[-1, :3, :3], cams[-1, :3, :3], atol=1e-9)


def test_orbit_circles_at_the_median_distance():
    poses, _ = orbit(walk_around(9)[:, :3, 3], K, 8, 30.0)
    assert np.allclose(np.linalg.norm(poses[:, :3, 3], axis=1), math.hypot(3.0, 0.4))
    assert np.allclose(poses[:, 2, 3], math.hypot(3.0, 0.4) * math.sin(math.radians(30.0)))


def test_auto_picks_the_capture_path_for_captures_and_the_orbit_for_lego():
    assert choose_path("auto", unbounded=True) == "capture"
    assert choose_path("auto", unbounded=False) == "orbit"
    assert choose_path("orbit", unbounded=True) == "orbit"


def nerfstudio_path(tmp_path, cams, fov=40.0, **extra):
    entries = [{"camera_to_world": c.reshape(-1).tolist(), "fov": fov, "aspect": 1.5} for c in cams]
    path = tmp_path / "camera_path.json"
    path.write_text(
        json.dumps(
            {
                "camera_type": "perspective",
                "render_height": 480,
                "render_width": 720,
                "camera_path": entries,
                "fps": 12,
                **extra,
            }
        )
    )
    return path


def test_a_nerfstudio_camera_path_is_read_as_written(tmp_path):
    cams = walk_around(4)
    poses, Ks, width, fps = read_camera_path(nerfstudio_path(tmp_path, cams), 60)
    assert np.allclose(poses, cams) and width == 90 and fps == 12.0
    # Vertical field of view 40 degrees across 60 px; the principal point in the middle.
    assert Ks[0, 1, 1] == pytest.approx(30.0 / math.tan(math.radians(20.0)))
    assert Ks[0, 0, 0] == Ks[0, 1, 1] and Ks[0, 0, 2] == 45.0 and Ks[0, 1, 2] == 30.0


@pytest.mark.parametrize(
    "content, message",
    [
        ("{", "is not valid JSON"),
        ('{"keyframes": []}', "has no 'camera_path' list"),
        ('{"camera_path": [{"fov": 50}]}', r"camera_path\[0\] needs camera_to_world"),
        ('{"camera_path": [{"camera_to_world": [1, 0, 0], "fov": 50}]}', r"camera_path\[0\] needs camera_to_world"),
        (
            '{"camera_path": [{"camera_to_world": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], "fov": 190, "aspect": 1}]}',
            "fov outside",
        ),
        (
            '{"camera_path": [{"camera_to_world": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], "fov": 50}]}',
            "no render_width/render_height and no aspect",
        ),
    ],
)
def test_a_malformed_camera_path_is_refused_by_name(tmp_path, content, message):
    path = tmp_path / "bad_path.json"
    path.write_text(content)
    with pytest.raises(PipelineError, match=message) as info:
        read_camera_path(path, 60)
    assert "bad_path.json" in str(info.value)
    with pytest.raises(PipelineError, match="does not exist"):
        read_camera_path(tmp_path / "missing.json", 60)


def test_the_video_cameras_follow_the_setting(tmp_path):
    data = write_synthetic_dataset(tmp_path / "scene", rgba=False)
    split = load_split(data, "test")
    cfg = {"video_frames": 10, "video_fps": 20, "video_elevation_deg": 30.0, "path": "capture", "video_scale": 1}
    every = capture_cameras(data)
    assert len(every) == len(load_split(data, "train")) + len(split)
    cams = video_cameras(cfg, split, data)
    assert cams["path"] == "capture" and cams["poses"].shape == (10, 4, 4) and cams["fps"] == 20.0
    assert np.allclose(cams["poses"][0], every[0], atol=1e-6) and np.allclose(cams["poses"][-1], every[-1], atol=1e-6)
    assert np.allclose(cams["K"][0], split.K[0].numpy()) and cams["width"] == split.width
    ns = video_cameras({**cfg, "path": str(nerfstudio_path(tmp_path, every[:3].astype(np.float64)))}, split, data)
    assert ns["fps"] == 12.0 and np.allclose(ns["poses"], every[:3], atol=1e-6)
    assert ns["width"] == round(split.height * 1.5)
    assert video_cameras({**cfg, "path": "orbit"}, split, data)["path"] == "orbit"
    # video_scale: auto renders at the stored frames' size (a split loaded at half size -> twice
    # its size, K scaled like the loader's); a number scales the scored size.
    half = load_split(data, "test", downscale=2)
    full = video_cameras({**cfg, "video_scale": "auto"}, half, data, downscale=2)
    assert (full["height"], full["width"]) == (2 * half.height, 2 * half.width)
    assert np.allclose(full["K"][0], split.K[0].numpy(), atol=1e-4)
    small = video_cameras({**cfg, "video_scale": 0.5}, split, data)
    assert (small["height"], small["width"]) == (round(split.height / 2), round(split.width / 2))
    assert np.allclose(small["K"][0][:2], split.K[0].numpy()[:2] / 2, atol=1e-4)
    assert torch.is_tensor(split.K)
