"""Property-based tests (hypothesis) of the camera conversions and the transforms loader."""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pipeline import PipelineError
from pipeline.cameras import (
    c2w_opengl_to_opencv,
    intrinsics_matrix,
    look_at,
    project,
    w2c_opencv_to_c2w_opengl,
)
from pipeline.dataset import load_split
from pipeline.rays import get_rays, rays_from_pixels

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@st.composite
def rigid(draw):
    """A random rigid 4×4 transform (rotation from a normalised quaternion)."""
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [draw(finite) for _ in range(3)]
    return T


def colmap_projection(points: np.ndarray, w2c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of world points (N, 3) by the pinhole model as COLMAP and OpenCV define it,
    written out here (no code of ours): x = R·X + t in the camera (+z forward, +y down), then
    u = fx·x/z + cx, v = fy·y/z + cy."""
    cam = np.asarray(points).reshape(-1, 3) @ w2c[:3, :3].T + w2c[:3, 3]
    return np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], -1)


@settings(max_examples=100, deadline=None)
@given(rigid(), st.floats(0.5, 20), st.floats(-1, 1), st.floats(-1, 1), st.floats(5, 200))
def test_colmap_poses_become_cameras_whose_rays_reach_what_colmap_projects(w2c, depth, x, y, focal):
    # A point at depth ``depth`` in front of a COLMAP (OpenCV) camera, projected as COLMAP does; the
    # ray of that pixel, from the converted OpenGL pose, reaches it at t = depth (unit depth).
    K = intrinsics_matrix(focal, focal * 1.1, 7.5, 5.0)
    point = (np.linalg.inv(w2c) @ [x * depth, y * depth, depth, 1.0])[:3]
    uv = torch.tensor(colmap_projection(point, w2c, K))
    c2w = w2c_opencv_to_c2w_opengl(w2c[:3])
    assert np.isclose(np.linalg.det(c2w[:3, :3]), 1.0)
    o, d = rays_from_pixels(uv[:, 0], uv[:, 1], torch.tensor(K), torch.tensor(c2w))
    assert np.allclose((o + depth * d)[0].numpy(), point, atol=1e-6 * max(1.0, depth))


points = st.tuples(finite, finite, finite).map(np.array)


@settings(max_examples=100, deadline=None)
@given(points, points)
def test_opengl_cameras_seen_as_colmap_sees_them_look_at_their_target_with_up_at_the_top(eye, target):
    # look_at builds an OpenGL camera (−z towards the target, +y up); converted to OpenCV and
    # projected as COLMAP does, the target is at the principal point in front, a point above it
    # (camera up) in the upper half of the image, one to its right in the right half.
    assume(np.linalg.norm(eye - target) > 0.5)
    gl = look_at(eye, target)
    w2c = np.linalg.inv(c2w_opengl_to_opencv(gl))
    assert (w2c[:3, :3] @ target + w2c[:3, 3])[2] > 0  # in front: OpenCV +z forward
    K = intrinsics_matrix(100.0, 100.0, 50.0, 40.0)
    step = 0.05 * np.linalg.norm(eye - target)
    uv = colmap_projection(np.stack([target, target + step * gl[:3, 1], target + step * gl[:3, 0]]), w2c, K)
    assert np.allclose(uv[0], [50.0, 40.0], atol=1e-6)
    assert uv[1, 1] < 40.0 - 1 and np.isclose(uv[1, 0], 50.0, atol=1e-6)
    assert uv[2, 0] > 50.0 + 1 and np.isclose(uv[2, 1], 40.0, atol=1e-6)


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

path_parts = st.sampled_from(
    [
        "..",
        ".",
        "img",
        "a",
        "a.png",
        "link.png",
        "outside.png",
        "ds",
        "",
        "/",
        "~",
        "%2e%2e",
        "img/..",
        "\\",
        "a.png\x00",
    ]
)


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


POSE = np.eye(4).tolist()
FRAME = {"file_path": "a.png", "transform_matrix": POSE}


def load_with(meta) -> None:
    """Load a one-image dataset whose transforms_train.json is ``meta``."""
    root = Path(tempfile.mkdtemp(prefix="v2n-bad-"))
    try:
        iio.imwrite(root / "a.png", np.zeros((4, 4, 3), np.uint8))
        (root / "transforms_train.json").write_text(json.dumps(meta))
        load_split(root, "train")
    finally:
        shutil.rmtree(root)


MALFORMED = {
    "near after far": ({"camera_angle_x": 0.7, "near": 6.0, "far": 2.0, "frames": [FRAME]}, "near/far must satisfy"),
    "negative near": ({"camera_angle_x": 0.7, "near": -1.0, "far": 2.0, "frames": [FRAME]}, "near/far must satisfy"),
    "near as text": ({"camera_angle_x": 0.7, "near": "2", "frames": [FRAME]}, "near must be a number"),
    "far null": ({"camera_angle_x": 0.7, "far": None, "frames": [FRAME]}, "far must be a number"),
    "aabb shape": ({"camera_angle_x": 0.7, "aabb": [1, 2, 3], "frames": [FRAME]}, "aabb must be"),
    "aabb inverted": ({"camera_angle_x": 0.7, "aabb": [[1, 1, 1], [-1, -1, -1]], "frames": [FRAME]}, "aabb must be"),
    "fov as text": ({"camera_angle_x": "0.7", "frames": [FRAME]}, "camera_angle_x must be a number"),
    "fov over pi": ({"camera_angle_x": 4.0, "frames": [FRAME]}, "camera_angle_x must be a number in"),
    "negative focal": ({"fl_x": -10.0, "frames": [FRAME]}, "fl_x must be a number"),
    "zero width": ({"fl_x": 10.0, "w": 0, "frames": [FRAME]}, "w must be a number"),
    "boolean cx": ({"fl_x": 10.0, "cx": True, "frames": [FRAME]}, "cx must be a number"),
    "no intrinsics": ({"frames": [FRAME]}, "neither fl_x nor camera_angle_x"),
    "no pose": ({"camera_angle_x": 0.7, "frames": [{"file_path": "a.png"}]}, "lacks transform_matrix"),
    "frame not an object": ({"camera_angle_x": 0.7, "frames": ["a.png"]}, "lacks transform_matrix"),
    "3x3 pose": (
        {"camera_angle_x": 0.7, "frames": [{"file_path": "a.png", "transform_matrix": np.eye(3).tolist()}]},
        "transform_matrix must be a finite 4×4",
    ),
    "no frames": ({"camera_angle_x": 0.7, "frames": []}, "has no 'frames' list"),
    "not an object": ([FRAME], "has no 'frames' list"),
    "no file_path": ({"camera_angle_x": 0.7, "frames": [{"transform_matrix": POSE}]}, "has no usable file_path"),
    "camera_model number": (
        {"camera_angle_x": 0.7, "camera_model": 7, "frames": [FRAME]},
        "camera_model must be a string",
    ),
    "fisheye": (
        {"camera_angle_x": 0.7, "camera_model": "OPENCV_FISHEYE", "k1": 0.1, "frames": [FRAME]},
        "OPENCV_FISHEYE is not supported",
    ),
    "k1 as text": ({"camera_angle_x": 0.7, "k1": "x", "frames": [FRAME]}, "k1 must be a number"),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_frames_fail_with_a_message(case):
    meta, message = MALFORMED[case]
    with pytest.raises(PipelineError, match=re.escape(message)) as err:
        load_with(meta)
    assert "transforms_train.json" in str(err.value)


# Values that are never valid for the keys below (no numbers: every number is a valid near).
junk = st.one_of(
    st.text(max_size=30),
    st.none(),
    st.booleans(),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


@settings(max_examples=50, deadline=None)
@given(junk)
def test_junk_values_fail_with_the_message_of_their_key(value):
    cases = [
        (
            {"camera_angle_x": 0.7, "frames": [{"file_path": "a.png", "transform_matrix": value}]},
            "transform_matrix must be a finite 4×4",
        ),
        ({"camera_angle_x": 0.7, "near": value, "frames": [FRAME]}, "near must be a number"),
        ({"camera_angle_x": 0.7, "aabb": value, "frames": [FRAME]}, "aabb must be"),
        (
            {"camera_angle_x": value, "frames": [FRAME]},
            "neither fl_x" if value is None else "camera_angle_x must be a number",
        ),
        (
            {"camera_angle_x": 0.7, "frames": value},
            "lacks transform_matrix" if isinstance(value, list) and value else "has no 'frames' list",
        ),
    ]
    for meta, message in cases:
        with pytest.raises(PipelineError, match=re.escape(message)):
            load_with(meta)
