"""Interoperability with nerfstudio and instant-ngp, both ways.

1. The transforms JSON that to_transforms writes follows the conventions of nerfstudio's
   ``nerfstudio-data`` parser (nerfstudio/data/dataparsers/nerfstudio_dataparser.py) and of
   instant-ngp's loader (docs/nerf_dataset_tips.md, scripts/colmap2nerf.py), as documented
   there: key names and types, OpenGL camera-to-world matrices, file paths relative to the
   JSON's folder, intrinsics keys.
2. The loader reads what ``ns-process-data`` and ``colmap2nerf.py`` write (one transforms.json,
   no split files) and training runs on it directly.

The two fixtures below are written by hand from those tools' documentation and source (not
copied from a dataset): the shape of a nerfstudio and of an instant-ngp transforms.json.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
import torch

from pipeline import PipelineError, synthetic
from pipeline.dataset import TEST_EVERY, load_split, read_split
from pipeline.geometry import apply_to_poses
from pipeline.io import write_json
from pipeline.transforms import colmap_to_transforms
from tests.capture_fixtures import default_settings, known_reconstruction, sfm_record

# ns-process-data: OPENCV intrinsics at the top, distorted images in images/, OpenGL c2w in
# COLMAP's (axis-swapped) world, `applied_transform` (3×4) recording that swap, frame ids.
NERFSTUDIO_FIXTURE = {
    "w": 1920,
    "h": 1080,
    "fl_x": 1400.5,
    "fl_y": 1401.25,
    "cx": 960.2,
    "cy": 539.8,
    "k1": -0.05,
    "k2": 0.01,
    "p1": 0.0005,
    "p2": -0.0002,
    "camera_model": "OPENCV",
    "frames": [
        {
            "file_path": "images/frame_00001.png",
            "transform_matrix": [[1, 0, 0, 0.5], [0, 0, -1, -3.0], [0, 1, 0, 0.2], [0, 0, 0, 1]],
            "colmap_im_id": 1,
        }
    ],
    "applied_transform": [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]],
    "ply_file_path": "sparse_pc.ply",
}
# colmap2nerf.py: Lego-like keys plus fl_x/…, k1..p2 without a camera_model, aabb_scale, per-frame
# sharpness, "./images/..." paths relative to the JSON, cameras at a mean distance of 4.
INSTANT_NGP_FIXTURE = {
    "camera_angle_x": 1.2,
    "camera_angle_y": 0.75,
    "fl_x": 1000.0,
    "fl_y": 1000.0,
    "k1": 0.01,
    "k2": -0.002,
    "p1": 0.0,
    "p2": 0.0,
    "cx": 640.0,
    "cy": 360.0,
    "w": 1280.0,
    "h": 720.0,
    "aabb_scale": 16,
    "frames": [
        {
            "file_path": "./images/0001.jpg",
            "sharpness": 31.4,
            "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4.0], [0, 0, 0, 1]],
        }
    ],
}
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
DISTORTION_KEYS = ("k1", "k2", "p1", "p2")
# nerfstudio's CAMERA_MODEL_TO_TYPE (cameras/cameras.py): the values camera_model may take.
NERFSTUDIO_CAMERA_MODELS = {
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "EQUIRECTANGULAR",
    "OMNIDIRECTIONALSTEREO_L",
    "OMNIDIRECTIONALSTEREO_R",
    "VR180_L",
    "VR180_R",
    "ORTHOPHOTO",
    "FISHEYE624",
}


def project_gl(point: np.ndarray, c2w: np.ndarray, fx, fy, cx, cy) -> np.ndarray:
    """Pixel of a world point in an OpenGL camera (x right, y up, looking down -z), written out
    here independently of pipeline.cameras."""
    p = np.linalg.inv(c2w) @ np.append(point, 1.0)
    depth = -p[2]
    return np.array([cx + fx * p[0] / depth, cy - fy * p[1] / depth])


# ----------------------------------------------------------------------------- 1. what we write


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """to_transforms on a known COLMAP model (16 cameras, 200 points): JSONs + the model."""
    root = tmp_path_factory.mktemp("ours")
    c2ws = synthetic.orbit_cameras(16)
    w, h = 64, 40
    K = synthetic.intrinsics_for(w, h, 50.0) + np.array([[0, 0, 1.5], [0, 0, -0.75], [0, 0, 0]])
    points = np.random.default_rng(3).uniform([-1, -1, 0], [1, 1, 1], (200, 3))
    names = [f"frame_{i:05d}.png" for i in range(len(c2ws))]
    rec = known_reconstruction(c2ws, K, w, h, points, names)
    (root / "colmap" / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(root / "colmap" / "sparse" / "0")
    write_json(root / "colmap" / "sfm.json", sfm_record(K, w, h, names))
    (root / "images_undistorted").mkdir()
    for name, c2w in zip(names, c2ws):
        cv2.imwrite(str(root / "images_undistorted" / name), synthetic.render_view(c2w, K, w, h)[:, :, ::-1])
    out = colmap_to_transforms(root / "colmap", root / "images_undistorted", root, default_settings()["transforms"])
    return root, out, rec


def test_intrinsics_keys_and_types_are_those_nerfstudio_and_instant_ngp_read(written):
    _, out, rec = written
    cam = next(iter(rec.cameras.values()))
    for meta in out.values():
        # Every intrinsics key of both fixtures, at the top level, with their types.
        assert set(INTRINSIC_KEYS + DISTORTION_KEYS) <= set(NERFSTUDIO_FIXTURE) & set(meta)
        assert {"camera_angle_x", "camera_angle_y"} <= set(INSTANT_NGP_FIXTURE) & set(meta)
        assert isinstance(meta["w"], int) and isinstance(meta["h"], int)  # nerfstudio: int(meta["h"])
        assert all(isinstance(meta[k], float) for k in ("fl_x", "fl_y", "cx", "cy", "camera_angle_x"))
        assert meta["camera_model"] in NERFSTUDIO_CAMERA_MODELS and meta["camera_model"] == "PINHOLE"
        assert all(meta[k] == 0.0 for k in DISTORTION_KEYS)  # frames are undistorted
        assert (meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]) == tuple(float(p) for p in cam.params)
        assert (meta["w"], meta["h"]) == (cam.width, cam.height)
        # instant-ngp: fl = 0.5 * w / tan(0.5 * camera_angle_x) (colmap2nerf.py's comment).
        assert meta["fl_x"] == pytest.approx(0.5 * meta["w"] / math.tan(0.5 * meta["camera_angle_x"]))
        assert meta["fl_y"] == pytest.approx(0.5 * meta["h"] / math.tan(0.5 * meta["camera_angle_y"]))
        # nerfstudio fails on a split key that names unknown files; we write none.
        assert not any(k.endswith("_filenames") for k in meta)


def test_frames_have_relative_paths_to_existing_images_and_4x4_matrices(written):
    root, out, _ = written
    for meta in out.values():
        json_dir = root  # the JSONs sit in the dataset folder
        for frame in meta["frames"]:
            assert set(NERFSTUDIO_FIXTURE["frames"][0]) - {"colmap_im_id"} <= set(frame)
            path = frame["file_path"]
            assert isinstance(path, str) and not Path(path).is_absolute() and "\\" not in path
            # nerfstudio opens data_dir / file_path, instant-ngp the path relative to the JSON.
            assert (json_dir / path).is_file()
            m = frame["transform_matrix"]
            assert len(m) == 4 and all(len(r) == 4 and all(isinstance(x, float) for x in r) for r in m)
            assert m[3] == [0.0, 0.0, 0.0, 1.0]


def test_matrices_are_opengl_camera_to_world(written):
    """Each transform_matrix maps the model's keypoints as an OpenGL c2w camera must: a point
    seen by COLMAP at pixel (u, v) projects to (u, v) through x right, y up, looking down -z."""
    _, out, rec = written
    T = np.array(out["train"]["normalization"]["transform"])
    meta = out["train"]
    by_id = {f["colmap_image_id"]: np.array(f["transform_matrix"]) for s in ("train", "test") for f in out[s]["frames"]}
    checked = 0
    for image in rec.images.values():
        c2w = by_id[image.image_id]
        R = c2w[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
        for p2d in list(image.points2D)[:5]:
            xyz = rec.points3D[p2d.point3D_id].xyz
            world = T[:3, :3] @ xyz + T[:3, 3]
            uv = project_gl(world, c2w, meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"])
            assert np.allclose(uv, p2d.xy, atol=1e-6)
            checked += 1
    assert checked == 5 * len(rec.images)
    # Like instant-ngp's colmap2nerf: centred on the point the cameras look at, mean distance 4,
    # so its default scale 0.33 and offset 0.5 put the scene in the unit cube.
    centres = np.array([m[:3, 3] for m in by_id.values()])
    assert np.linalg.norm(centres, axis=1).mean() == pytest.approx(4.0)


def test_the_nerfstudio_layout_is_what_its_parser_reads(written):
    """data/<scene>/transforms.json as nerfstudio's ``nerfstudio-data`` parser reads it (keys of
    NERFSTUDIO_FIXTURE, every path relative to the folder, all three split lists naming frames of
    the file, applied_transform 3×4), with the same frames and poses as our split files, and
    sparse_pc.ply (read with plyfile) holding the model's points in the poses' world: each
    projects onto the pixels where COLMAP saw it."""
    from plyfile import PlyData

    root, out, rec = written
    meta = json.loads((root / "transforms.json").read_text())
    assert set(NERFSTUDIO_FIXTURE) <= set(meta) and meta["camera_model"] in NERFSTUDIO_CAMERA_MODELS
    assert all(meta[k] == 0.0 for k in DISTORTION_KEYS)  # the frames are undistorted
    assert np.array(meta["applied_transform"]).shape == (3, 4)
    paths = [f["file_path"] for f in meta["frames"]]
    assert paths == sorted(paths) and all((root / p).is_file() for p in paths)
    ours = {f["file_path"]: f for split in ("train", "test") for f in out[split]["frames"]}
    assert set(paths) == set(ours) and len(paths) == len(rec.images)
    for split in ("train", "val", "test"):
        assert meta[f"{split}_filenames"] == [f["file_path"] for f in out[split]["frames"]]
    for f in meta["frames"]:
        assert f["transform_matrix"] == ours[f["file_path"]]["transform_matrix"]
        assert f["colmap_im_id"] == ours[f["file_path"]]["colmap_image_id"]

    vertex = PlyData.read(str(root / meta["ply_file_path"]))["vertex"]
    assert vertex.count == len(rec.points3D)
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1).astype(float)
    rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1)
    assert rgb.dtype == np.uint8
    assert np.array_equal(rgb, np.array([p.color for p in rec.points3D.values()]))
    point_of = dict(zip(rec.points3D, xyz))
    by_id = {f["colmap_im_id"]: np.array(f["transform_matrix"]) for f in meta["frames"]}
    for image in rec.images.values():
        for p2d in list(image.points2D)[:5]:
            uv = project_gl(
                point_of[p2d.point3D_id], by_id[image.image_id], meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]
            )
            assert np.allclose(uv, p2d.xy, atol=1e-3)  # float32 in the file


def test_our_loader_reads_the_nerfstudio_layout_as_the_split_files(written, tmp_path):
    root, out, _ = written
    alone = tmp_path / "ns"
    alone.mkdir()
    shutil.copy(root / "transforms.json", alone)
    shutil.copytree(root / "images_undistorted", alone / "images_undistorted")
    for split in ("train", "test"):
        a, b = load_split(alone, split), load_split(root, split)
        # (Read as a foreign dataset, its poses are re-centred: already centred, they barely move.)
        assert a.names == b.names and torch.equal(a.images, b.images)
        torch.testing.assert_close(a.c2w, b.c2w, atol=1e-5, rtol=0)


def test_the_nerfstudio_fixture_itself_loads(tmp_path):
    """Our reading of nerfstudio's format, on the hand-written fixture (1920×1080 scaled down)."""
    (tmp_path / "images").mkdir()
    iio.imwrite(tmp_path / "images" / "frame_00001.png", np.full((1080 // 20, 1920 // 20, 3), 90, np.uint8))
    (tmp_path / "transforms.json").write_text(
        json.dumps(dict(NERFSTUDIO_FIXTURE, near=0.1, far=9.0, aabb=[[-3, -3, -3], [3, 3, 3]]))
    )
    split = load_split(tmp_path, "test")
    assert split.names == ["images/frame_00001.png"]
    assert np.allclose(split.c2w[0].numpy(), NERFSTUDIO_FIXTURE["frames"][0]["transform_matrix"])  # not re-applied
    # Distorted (OPENCV): undistorted to a pinhole K near the JSON's (its view kept inside the frame).
    assert split.K[0, 0, 0].item() == pytest.approx(1400.5 / 20, rel=0.05)
    # Without distortion the JSON's own K, scaled to the image.
    flat = dict(NERFSTUDIO_FIXTURE, near=0.1, far=9.0, aabb=[[-3, -3, -3], [3, 3, 3]], k1=0.0, k2=0.0, p1=0.0, p2=0.0)
    (tmp_path / "transforms.json").write_text(json.dumps(flat))
    split = load_split(tmp_path, "test")
    assert split.K[0, 0, 0].item() == pytest.approx(1400.5 / 20)
    assert split.K[0, 1, 2].item() == pytest.approx(539.8 / 20)


# ----------------------------------------------------------------------------- 2. what we read


def distort(image: np.ndarray, K: np.ndarray, coeffs: list[float]) -> np.ndarray:
    """What a lens with OpenCV distortion ``coeffs`` would have recorded of a pinhole image."""
    h, w = image.shape[:2]
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5  # OpenCV pixel centres at integers
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 1, 2).astype(np.float64)
    ideal = cv2.undistortPoints(grid, K_cv, np.array(coeffs)).reshape(h, w, 2)
    map_x = (ideal[..., 0] * K_cv[0, 0] + K_cv[0, 2]).astype(np.float32)
    map_y = (ideal[..., 1] * K_cv[1, 1] + K_cv[1, 2]).astype(np.float32)
    return cv2.remap(image, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


def write_capture(
    root: Path,
    *,
    count: int = 17,
    w: int = 48,
    h: int = 32,
    style: str = "nerfstudio",
    coeffs=(0.0, 0.0, 0.0, 0.0),
    per_frame: bool = False,
    **extra,
) -> dict:
    """A capture as ns-process-data (style nerfstudio) or colmap2nerf (instant-ngp) leaves it:
    images/ and one transforms.json, cameras in an arbitrary world (rotated, scaled by 7.3,
    shifted), frames listed out of name order. Returns the truth."""
    truth = synthetic.orbit_cameras(count)
    K = synthetic.intrinsics_for(w, h, 55.0)
    angle = 0.7
    S = np.eye(4)
    S[:3, :3] = 7.3 * np.array(
        [[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]]
    )
    S[:3, 3] = [10.0, -4.0, 2.5]
    poses = apply_to_poses(S, 7.3, truth)
    (root / "images").mkdir(parents=True)
    prefix = "images" if style == "nerfstudio" else "./images"
    intr = {
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "w": w,
        "h": h,
        "k1": coeffs[0],
        "k2": coeffs[1],
        "p1": coeffs[2],
        "p2": coeffs[3],
    }
    frames = []
    for i in reversed(range(count)):  # JSON order is not name order
        image = synthetic.render_view(truth[i], K, w, h)
        if any(coeffs):
            image = distort(image, K, list(coeffs))
        iio.imwrite(root / "images" / f"frame_{i + 1:05d}.png", image)
        frame = {"file_path": f"{prefix}/frame_{i + 1:05d}.png", "transform_matrix": poses[i].tolist()}
        frame.update(intr if per_frame else {})
        frames.append(frame)
    meta = {"frames": frames, **({} if per_frame else intr), **extra}
    if style == "nerfstudio":
        meta.update(camera_model="OPENCV", applied_transform=NERFSTUDIO_FIXTURE["applied_transform"])
    else:
        meta.update(camera_angle_x=2 * math.atan(w / (2 * K[0, 0])), aabb_scale=4)
    (root / "transforms.json").write_text(json.dumps(meta))
    return {"c2w": truth, "K": K, "S": S}


def test_a_single_transforms_json_splits_every_8th_frame_by_name(tmp_path):
    write_capture(tmp_path, count=17)
    train, test, val = (load_split(tmp_path, s) for s in ("train", "test", "val"))
    names = [f"images/frame_{i + 1:05d}.png" for i in range(17)]
    assert (
        test.names
        == names[::TEST_EVERY]
        == ["images/frame_00001.png", "images/frame_00009.png", "images/frame_00017.png"]
    )
    assert val.names == test.names
    assert train.names == [n for n in names if n not in test.names] and len(train) == 14


def test_nerfstudio_split_lists_are_honoured(tmp_path):
    write_capture(
        tmp_path,
        count=6,
        train_filenames=[f"images/frame_{i:05d}.png" for i in (1, 2, 3, 5)],
        val_filenames=["images/frame_00004.png"],
        test_filenames=["./images/frame_00006.png"],
    )
    assert load_split(tmp_path, "train").names == [f"images/frame_{i:05d}.png" for i in (1, 2, 3, 5)]
    assert load_split(tmp_path, "val").names == ["images/frame_00004.png"]
    assert load_split(tmp_path, "test").names == ["images/frame_00006.png"]
    meta = json.loads((tmp_path / "transforms.json").read_text())
    meta["test_filenames"] = ["images/nope.png"]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(PipelineError, match=r"test_filenames names 1 files .*nope\.png"):
        load_split(tmp_path, "test")


def test_an_unbounded_capture_is_normalised_and_bounded_from_its_cameras(tmp_path):
    truth = write_capture(tmp_path, count=16)
    cams = read_split(tmp_path, "train")
    centres = np.concatenate([cams.c2w[:, :3, 3], read_split(tmp_path, "test").c2w[:, :3, 3]])
    # Centred on the look-at point, cameras at mean distance 4, up +z: the true orbit (radius 4
    # around LOOK_AT) up to a turn about z.
    assert np.linalg.norm(centres, axis=1).mean() == pytest.approx(4.0, abs=1e-6)
    assert np.std(centres[:, 2]) < 0.5 and centres[:, 2].mean() > 1.0  # cameras above, levelled
    assert cams.normalization is not None and cams.normalization["center_method"] == "focus"
    # The true scene content (the objects around LOOK_AT) lies inside the derived box, and
    # near/far bound every camera's rays through it.
    content = synthetic.LOOK_AT + np.random.default_rng(0).uniform(-1.0, 1.0, (500, 3)) * [1.2, 1.2, 0.8]
    world = content @ truth["S"][:3, :3].T + truth["S"][:3, 3]
    T = cams.normalization["transform"]
    inside = world @ T[:3, :3].T + T[:3, 3]
    assert np.all((inside > cams.aabb[0]) & (inside < cams.aabb[1]))
    for c in centres:
        corners = np.array([[x, y, z] for x in cams.aabb[:, 0] for y in cams.aabb[:, 1] for z in cams.aabb[:, 2]])
        d = np.linalg.norm(corners - c, axis=1)
        assert cams.near <= max(0.0, np.linalg.norm(c) - np.linalg.norm(cams.aabb[1])) + 1e-9
        assert cams.far >= d.max() - 1e-9
    # Train and test are in one world: the same normalisation.
    assert np.allclose(read_split(tmp_path, "test").normalization["transform"], T)


def smooth_view(xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """A smooth RGB pattern over normalised image coordinates (so resampling it is nearly exact)."""
    return np.stack(
        [
            0.5 + 0.4 * np.sin(25 * xn) * np.cos(20 * yn),
            0.5 + 0.4 * np.cos(22 * xn + 1),
            0.5 + 0.4 * np.sin(24 * yn + 8 * xn),
        ],
        -1,
    )


def distorted_frame(tmp_path, K, coeffs, w, h):
    """A frame recorded through OpenCV distortion, rendered exactly at each distorted pixel
    from the smooth pattern of its pinhole view; written as a one-frame nerfstudio dataset."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # pixel centres, COLMAP/nerfstudio
    # Each recorded pixel sees the ray whose distorted image it is: invert OpenCV's model
    # (x_d = x r(x) + tangential(x)) by fixed-point iteration, written out here.
    k1, k2, p1, p2 = coeffs
    xd, yd = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(200):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        x = (xd - (2 * p1 * x * y + p2 * (r2 + 2 * x * x))) / radial
        y = (yd - (p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)) / radial
    recorded = smooth_view(x, y)
    (tmp_path / "images").mkdir()
    iio.imwrite(tmp_path / "images" / "a.png", (recorded * 255 + 0.5).astype(np.uint8))
    meta = {
        "camera_model": "OPENCV",
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "w": w,
        "h": h,
        "k1": coeffs[0],
        "k2": coeffs[1],
        "p1": coeffs[2],
        "p2": coeffs[3],
        "near": 1.0,
        "far": 5.0,
        "frames": [{"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    return recorded


def pinhole_truth(K, w, h):
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return smooth_view((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])


@pytest.mark.parametrize(
    "coeffs",
    [
        (-0.12, 0.03, 0.002, -0.001),  # barrel
        (0.15, 0.02, 0.001, 0.002),
    ],
)  # pincushion: corners reach outside
def test_distorted_opencv_frames_are_undistorted_on_loading_without_invented_pixels(tmp_path, coeffs):
    """A distorted frame loads as a pinhole view of the same size, every pixel of it (borders
    too) to within resampling error: its K is one whose view stays inside the frame."""
    w, h = 160, 120
    K = synthetic.intrinsics_for(w, h, 60.0)
    recorded = distorted_frame(tmp_path, K, np.array(coeffs), w, h)
    split = load_split(tmp_path, "test")
    got, K_new = split.images[0].numpy(), split.K[0].numpy().astype(np.float64)
    assert got.shape == (h, w, 3)
    truth = pinhole_truth(K_new, w, h)
    err = np.abs(got - truth)
    err_raw = np.abs(recorded - pinhole_truth(K, w, h)).mean()
    assert err.mean() < 0.003 and err.mean() < 0.1 * err_raw, (err.mean(), err_raw)
    edge = np.concatenate([err[:2].ravel(), err[-2:].ravel(), err[:, :2].ravel(), err[:, -2:].ravel()])
    assert edge.mean() < 0.01, edge.mean()  # no repeated border pixels
    assert K_new[0, 1] == 0.0 and K_new[2].tolist() == [0.0, 0.0, 1.0]


def test_instant_ngp_style_per_frame_intrinsics_and_aabb_scale(tmp_path):
    write_capture(tmp_path / "ngp", count=9, style="instant-ngp", per_frame=True, coeffs=(0.02, 0.0, 0.0, 0.0))
    split = load_split(tmp_path / "ngp", "train")
    assert split.names[0] == "./images/frame_00002.png" and len(split) == 7
    # k1 = 0.02: undistorted to a pinhole K within a few percent of the frame's own
    assert split.K[0, 0, 0].item() == pytest.approx(synthetic.intrinsics_for(48, 32, 55.0)[0, 0], rel=0.03)


@pytest.mark.parametrize("model", ["OPENCV_FISHEYE", "EQUIRECTANGULAR"])
def test_camera_models_it_cannot_undistort_are_refused_by_name(tmp_path, model):
    write_capture(tmp_path, count=3)
    meta = json.loads((tmp_path / "transforms.json").read_text())
    meta["camera_model"] = model
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(
        PipelineError,
        match=rf"transforms\.json: frame \d+: camera_model {model} is not supported.*"
        r"Undistort the images to a pinhole camera first",
    ):
        load_split(tmp_path, "train")


def test_training_and_evaluation_run_directly_on_a_nerfstudio_capture(tmp_path, tiny_settings):
    from pipeline.train import train
    from tests.conftest import scene_results

    write_capture(tmp_path / "scene", count=10, coeffs=(-0.05, 0.0, 0.0, 0.0))
    settings = tiny_settings("train.iterations=3", "evaluate.video_frames=2", "background=black")
    train(tmp_path / "scene", tmp_path / "train", settings, progress=False)
    metrics = scene_results(tmp_path / "train" / "model.pt", tmp_path / "scene", tmp_path, settings, "res")
    assert metrics["num_views"] == 2 and metrics["views"] == ["frame_00001", "frame_00009"]
    assert (tmp_path / "res" / "report.html").exists() and (tmp_path / "res" / "video.mp4").exists()
