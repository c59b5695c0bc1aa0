"""Property-based tests (hypothesis) of the camera conversions and the transforms loader."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline import PipelineError
from pipeline.cameras import (c2w_opencv_to_opengl, c2w_opengl_to_opencv, intrinsics_matrix, project,
                              w2c_opencv_to_c2w_opengl)
from pipeline.dataset import load_split
from pipeline.rays import get_rays

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@st.composite
def rigid(draw):
    """A random rigid 4×4 transform (rotation from a normalised quaternion)."""
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [draw(finite) for _ in range(3)]
    return T


@given(rigid())
def test_opencv_opengl_conversions_are_inverse_and_keep_the_centre(c2w):
    assert np.allclose(c2w_opengl_to_opencv(c2w_opencv_to_opengl(c2w)), c2w)
    gl = w2c_opencv_to_c2w_opengl(np.linalg.inv(c2w)[:3])
    assert np.allclose(gl[:3, 3], c2w[:3, 3], atol=1e-6)
    assert np.allclose(gl[:3, 2], -c2w[:3, 2], atol=1e-6)  # forward flips
    assert np.isclose(np.linalg.det(gl[:3, :3]), 1.0)


@settings(max_examples=50, deadline=None)
@given(rigid(), st.floats(0.5, 20), st.floats(5, 200))
def test_rays_project_back_onto_their_pixels(c2w, depth, focal):
    K = intrinsics_matrix(focal, focal * 1.1, 7.5, 5.0)
    o, d = get_rays(10, 15, torch.tensor(K), torch.tensor(c2w))
    pts = (o + depth * d).reshape(-1, 3).double().numpy()
    uv = project(pts, c2w, K)
    v, u = np.meshgrid(np.arange(10) + 0.5, np.arange(15) + 0.5, indexing="ij")
    assert np.allclose(uv, np.stack([u.ravel(), v.ravel()], -1), atol=1e-3)


_ROOT = Path(tempfile.mkdtemp(prefix="v2n-prop-"))
(_ROOT / "ds" / "img").mkdir(parents=True)
iio.imwrite(_ROOT / "ds" / "img" / "a.png", np.full((4, 4, 3), 100, np.uint8))
iio.imwrite(_ROOT / "outside.png", np.zeros((4, 4, 3), np.uint8))
(_ROOT / "ds" / "img" / "link.png").symlink_to(_ROOT / "outside.png")

path_parts = st.sampled_from(["..", ".", "img", "a", "a.png", "link.png", "outside.png", "ds", "", "/", "~",
                              "%2e%2e", "img/..", "\\", "a.png\x00"])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(path_parts, min_size=1, max_size=5), st.booleans())
def test_the_loader_only_ever_reads_inside_its_dataset(parts, absolute):
    file_path = "/".join(parts)
    if absolute:
        file_path = str(_ROOT) + "/" + file_path
    meta = {"camera_angle_x": 0.7, "frames": [{"file_path": file_path, "transform_matrix": np.eye(4).tolist()}]}
    (_ROOT / "ds" / "transforms_train.json").write_text(json.dumps(meta))
    try:
        split = load_split(_ROOT / "ds", "train")
    except PipelineError:
        return  # refused with a message: fine
    # loaded: then it must be the one image inside the dataset
    assert torch.allclose(split.images, torch.full((1, 4, 4, 3), 100 / 255))


@settings(max_examples=100, deadline=None)
@given(st.lists(rigid(), min_size=1, max_size=4), st.floats(0.1, 3.0))
def test_poses_and_fov_round_trip_through_the_loader(poses, fov):
    root = Path(tempfile.mkdtemp(prefix="v2n-rt-"))
    try:
        frames = []
        for i, pose in enumerate(poses):
            iio.imwrite(root / f"{i}.png", np.zeros((6, 8, 3), np.uint8))
            frames.append({"file_path": f"{i}.png", "transform_matrix": pose.tolist()})
        (root / "transforms_test.json").write_text(json.dumps({"camera_angle_x": fov, "frames": frames}))
        split = load_split(root, "test")
        assert torch.allclose(split.c2w, torch.tensor(np.stack(poses), dtype=torch.float32), atol=1e-5)
        fx = split.K[0, 0, 0].item()
        assert np.isclose(2 * np.arctan(4 / fx), fov, rtol=1e-5)
    finally:
        shutil.rmtree(root)


@settings(max_examples=50, deadline=None)
@given(st.one_of(st.text(max_size=30), st.integers(), st.none(), st.lists(st.integers(), max_size=3),
                 st.dictionaries(st.text(max_size=5), st.integers(), max_size=3)))
def test_malformed_frames_fail_with_a_message(value):
    root = Path(tempfile.mkdtemp(prefix="v2n-bad-"))
    try:
        iio.imwrite(root / "a.png", np.zeros((4, 4, 3), np.uint8))
        for meta in ({"camera_angle_x": 0.7, "frames": [{"file_path": "a.png", "transform_matrix": value}]},
                     {"camera_angle_x": value, "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]},
                     {"camera_angle_x": 0.7, "frames": value},
                     {"camera_angle_x": 0.7, "near": value, "aabb": value,
                      "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]},
                     {"fl_x": value, "cx": value, "w": value,
                      "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]},
                     value):
            (root / "transforms_train.json").write_text(json.dumps(meta))
            try:
                load_split(root, "train")
            except PipelineError:
                pass
    finally:
        shutil.rmtree(root)
