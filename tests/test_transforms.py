"""to_transforms and its geometry: exact checks on a hand-built COLMAP model with known cameras."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from capture_fixtures import default_settings, known_reconstruction, sfm_record
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from pipeline import PipelineError, synthetic, transforms
from pipeline.cameras import project
from pipeline.dataset import load_split
from pipeline.geometry import (
    apply_to_poses,
    nearest_point_to_axes,
    normalization,
    rotation_angle_deg,
    rotation_between,
    umeyama,
    undo_on_poses,
)
from pipeline.io import write_json
from pipeline.transforms import colmap_to_transforms, split_of_frames


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@hsettings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.01, 100.0))
def test_umeyama_recovers_a_similarity(seed, scale):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(20, 3))
    R, t = random_rotation(rng), rng.normal(size=3) * 10
    s, R2, t2 = umeyama(src, scale * src @ R.T + t)
    assert s == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-7 * max(1.0, scale))


@hsettings(max_examples=50, deadline=None)
@given(a=st.lists(st.floats(-1, 1), min_size=3, max_size=3), b=st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_rotation_between_maps_a_onto_b(a, b):
    a, b = np.array(a), np.array(b)
    if np.linalg.norm(a) < 1e-3 or np.linalg.norm(b) < 1e-3:
        return
    R = rotation_between(a, b)
    np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_between([0, 0, 1.0], [0, 0, -1.0]) @ [0, 0, 1.0], [0, 0, -1.0], atol=1e-12)


def test_nearest_point_to_axes_and_its_conditioning():
    c2ws = synthetic.orbit_cameras(10)
    focus, cond = nearest_point_to_axes(c2ws[:, :3, 3], -c2ws[:, :3, 2])
    np.testing.assert_allclose(focus, synthetic.LOOK_AT, atol=1e-9)
    assert cond > 0.1
    parallel = np.tile([0.0, 0.0, -1.0], (5, 1))
    _, cond = nearest_point_to_axes(np.random.default_rng(0).normal(size=(5, 3)), parallel)
    assert cond < 1e-9  # forward-facing: ill-posed


def scrambled_orbit(seed=0):
    """Orbit poses seen in an arbitrary COLMAP world: a random similarity of the true world."""
    rng = np.random.default_rng(seed)
    c2ws = synthetic.orbit_cameras(16)
    R, s, t = random_rotation(rng), 0.37, rng.normal(size=3)
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = s * R, t
    colmap = apply_to_poses(S, s, c2ws)
    return c2ws, colmap, S


def test_normalization_centres_levels_and_scales_an_orbit():
    truth, colmap, _ = scrambled_orbit()
    norm = normalization(colmap, "focus", 4.0)
    out = apply_to_poses(norm["transform"], norm["scale"], colmap)
    centres = out[:, :3, 3]
    # The focus is the look-at point: centred there, cameras at radius 4, up is +z.
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 4.0, atol=1e-9)
    up = out[:, :3, 1].mean(0)
    np.testing.assert_allclose(up / np.linalg.norm(up), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(centres[:, 2], truth[:, 2, 3] - synthetic.LOOK_AT[2], atol=1e-9)  # same heights
    np.testing.assert_allclose(undo_on_poses(norm["transform"], norm["scale"], out), colmap, atol=1e-9)
    poses = normalization(colmap, "poses", 2.0)
    np.testing.assert_allclose(
        apply_to_poses(poses["transform"], poses["scale"], colmap)[:, :3, 3].mean(0), 0, atol=1e-9
    )


def test_a_path_that_looks_ahead_is_centred_on_its_sparse_points():
    # A drone's arc (axes nearly parallel, the focus ill-posed) over a scene ten times as far
    # away as the cameras are spread: centred on the points' median, cameras at the radius from it.
    c2w = synthetic.forward_cameras(12, length=4.0, height=1.2, pitch_deg=20.0, yaw_deg=0.0, nod_deg=0.0)
    points = np.random.default_rng(0).normal([40.0, 0.0, 0.0], 3.0, (500, 3))
    norm = normalization(c2w, "focus", 4.0, points)
    assert norm["center_method"] == "points (focus ill-posed)"
    np.testing.assert_allclose(norm["center"], np.median(points, axis=0))
    out = apply_to_poses(norm["transform"], norm["scale"], c2w)
    assert np.linalg.norm(out[:, :3, 3], axis=1).mean() == pytest.approx(4.0)
    assert normalization(c2w, "focus", 4.0)["center_method"] == "poses (focus ill-posed)"  # no points


def fake_sfm_output(root, c2ws, K, width, height, points, names):
    """What the sfm stage leaves: colmap/{sparse/0, sfm.json} and undistorted frames."""
    rec = known_reconstruction(c2ws, K, width, height, points, names)
    (root / "colmap" / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(root / "colmap" / "sparse" / "0")
    write_json(root / "colmap" / "sfm.json", sfm_record(K, width, height, names, dropped=["frame_99999.png"]))
    (root / "images_undistorted").mkdir()
    for name, c2w in zip(names, c2ws):
        cv2.imwrite(str(root / "images_undistorted" / name), synthetic.render_view(c2w, K, width, height)[:, :, ::-1])
    return rec


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """A known model in a scrambled world, converted by to_transforms."""
    root = tmp_path_factory.mktemp("scene")
    truth, colmap, S = scrambled_orbit()
    w, h = 64, 36
    K = synthetic.intrinsics_for(w, h, 50.0)
    pts_true = np.random.default_rng(1).uniform([-1.2, -1.2, 0.0], [1.2, 1.2, 1.0], (300, 3))
    pts = pts_true @ S[:3, :3].T + S[:3, 3]
    names = [f"frame_{i:05d}.png" for i in range(len(truth))]
    rec = fake_sfm_output(root, colmap, K, w, h, pts, names)
    settings = default_settings()["transforms"]
    out = colmap_to_transforms(root / "colmap", root / "images_undistorted", root, settings)
    # Normalisation fixes centre, scale and up, not the heading: the normalised world is the
    # true one (shifted to the look-at point) turned about z. Recover that turn.
    T = np.array(out["train"]["normalization"]["transform"])
    _, yaw, shift = umeyama(pts @ T[:3, :3].T + T[:3, 3], pts_true - synthetic.LOOK_AT, with_scale=False)
    return {
        "yaw": yaw,
        "shift": shift,
        "root": root,
        "truth": truth,
        "colmap": colmap,
        "S": S,
        "K": K,
        "points": pts,
        "rec": rec,
        "out": out,
        "settings": settings,
        "pts_true": pts_true,
    }


def test_a_frame_that_did_not_register_does_not_move_the_test_views():
    """The test views are every 8th frame of the capture, counted over all frames: the kitchen's
    25 photos give 00, 08, 16, 24 with photo 01 registered or not (counted over the registered
    frames, its loss made them 00, 09, 17)."""
    photos = [f"{i:02d}.png" for i in range(25)]
    test = lambda splits: sorted(n for n, s in splits.items() if s == "test")  # noqa: E731
    assert test(split_of_frames(photos, photos, 8)) == ["00.png", "08.png", "16.png", "24.png"]
    without_01 = [p for p in photos if p != "01.png"]
    splits = split_of_frames(photos, without_01, 8)
    assert test(splits) == ["00.png", "08.png", "16.png", "24.png"] and set(splits) == set(without_01)
    # A test frame that did not register is simply not there; with none left, the first
    # registered frame is the test view (a model always has one).
    assert test(split_of_frames(photos, [p for p in photos if p != "08.png"], 8)) == ["00.png", "16.png", "24.png"]
    assert test(split_of_frames(photos, photos[1:8], 8)) == ["01.png"]


def test_json_has_every_key_and_the_splits(converted):
    out, root = converted["out"], converted["root"]
    train, val, test = (json.loads((root / f"transforms_{s}.json").read_text()) for s in ("train", "val", "test"))
    assert train == out["train"]
    assert [f["file_path"] for f in test["frames"]] == [f"images_undistorted/frame_{i:05d}.png" for i in (0, 8)]
    assert val["frames"] == test["frames"]
    assert len(train["frames"]) == 14 and not {f["file_path"] for f in train["frames"]} & {
        f["file_path"] for f in test["frames"]
    }
    K = converted["K"]
    assert train["camera_angle_x"] == pytest.approx(2 * np.arctan(32 / K[0, 0]))
    assert train["camera_angle_y"] == pytest.approx(2 * np.arctan(18 / K[1, 1]))
    assert (train["fl_x"], train["cx"], train["w"], train["h"]) == (K[0, 0], K[0, 2], 64, 36)
    assert train["camera_model"] == "PINHOLE" and train["k1"] == train["p2"] == 0.0
    assert train["source"]["dropped"] == ["frame_99999.png"]
    assert 0 < train["near"] < train["far"]


def test_normalised_cameras_match_the_truth_up_to_a_turn_about_z(converted):
    yaw, shift = converted["yaw"], converted["shift"]
    np.testing.assert_allclose(yaw[2], [0, 0, 1], atol=1e-9)  # a rotation about z only ...
    np.testing.assert_allclose(shift, 0, atol=1e-9)  # ... centred on the look-at point
    train = converted["out"]["train"]
    truth = {f"frame_{i:05d}.png": c for i, c in enumerate(converted["truth"])}
    for fr in train["frames"]:
        c2w = np.array(fr["transform_matrix"])
        gt = truth[fr["file_path"].split("/")[-1]]
        # Scale 1 (the orbit radius is already 4): the truth, shifted and turned.
        np.testing.assert_allclose(yaw @ c2w[:3, 3], gt[:3, 3] - synthetic.LOOK_AT, atol=1e-6)
        assert rotation_angle_deg(yaw @ c2w[:3, :3], gt[:3, :3]) < 1e-4


def test_the_stored_transform_undoes_the_normalisation(converted):
    train, rec = converted["out"]["train"], converted["rec"]
    T = np.array(train["normalization"]["transform"])
    s = train["normalization"]["scale"]
    by_name = {im.name: im for im in rec.images.values()}
    c2w_n = np.stack([np.array(f["transform_matrix"]) for f in train["frames"]])
    back = undo_on_poses(T, s, c2w_n)
    for fr, c2w in zip(train["frames"], back):
        im = by_name[fr["file_path"].split("/")[-1]]
        np.testing.assert_allclose(c2w[:3, 3], im.projection_center(), atol=1e-9)
        w2c = im.cam_from_world().matrix()
        np.testing.assert_allclose(c2w[:3, :3] @ np.diag([1, -1, -1]), w2c[:, :3].T, atol=1e-9)
    pts_back = (converted["pts_true"] - synthetic.LOOK_AT) @ converted["yaw"]  # truth -> normalised
    pts_back = pts_back @ np.linalg.inv(T)[:3, :3].T + np.linalg.inv(T)[:3, 3]  # -> COLMAP world
    np.testing.assert_allclose(pts_back, converted["points"], atol=1e-9)


def test_near_far_and_aabb_bound_the_sparse_points(converted):
    train = converted["out"]["train"]
    pts_n = (converted["pts_true"] - synthetic.LOOK_AT) @ converted["yaw"]
    lo, hi = np.array(train["aabb"])
    inside = np.all((pts_n >= lo) & (pts_n <= hi), axis=1)
    assert inside.mean() > 0.97  # robust percentiles: nearly all points inside ...
    assert np.all(hi - lo < 1.5 * (pts_n.max(0) - pts_n.min(0)))  # ... and not much larger
    depths = np.concatenate(
        [-(pts_n - c[:3, 3]) @ c[:3, 2] for c in (np.array(f["transform_matrix"]) for f in train["frames"])]
    )
    assert train["near"] <= np.percentile(depths, 1) and train["far"] >= np.percentile(depths, 99)
    assert train["near"] > 0.5 * depths.min() and train["far"] < 1.5 * depths.max()


def test_the_json_loads_in_the_training_loader_and_projects_like_the_truth(converted):
    root = converted["root"]
    split = load_split(root, "train")
    assert split.images.shape == (14, 36, 64, 3) and split.c2w.shape == (14, 4, 4)
    np.testing.assert_allclose(split.K[0].numpy(), converted["K"], rtol=1e-6)
    assert split.near == pytest.approx(converted["out"]["train"]["near"])
    np.testing.assert_allclose(split.aabb.numpy(), converted["out"]["train"]["aabb"], rtol=1e-6)
    # A scene point lands on the same pixel through the loaded camera and the true one.
    p = converted["pts_true"][:50]
    truth = {f"frame_{i:05d}.png": c for i, c in enumerate(converted["truth"])}
    for name, c2w, K in zip(split.names, split.c2w.numpy(), split.K.numpy()):
        p_n = (p - synthetic.LOOK_AT) @ converted["yaw"]  # true world -> normalised world
        uv = project(p_n, c2w.astype(np.float64), K.astype(np.float64))
        uv_true = project(p, truth[name.split("/")[-1]], converted["K"])
        np.testing.assert_allclose(uv, uv_true, atol=1e-3)
    half = load_split(root, "test", downscale=2)
    assert half.images.shape == (2, 18, 32, 3)


def test_each_frame_lists_the_sparse_points_it_sees_where_the_true_camera_sees_them(converted):
    # sparse_depth rows [u, v, depth, error]: each is a true point's pixel and depth in that frame.
    train = converted["out"]["train"]
    truth = {f"frame_{i:05d}.png": c for i, c in enumerate(converted["truth"])}
    p = converted["pts_true"]
    for fr in train["frames"]:
        rows = np.array(fr["sparse_depth"])
        assert rows.shape[1] == 4 and 0 < len(rows) <= transforms.MAX_DEPTH_POINTS
        gt = truth[fr["file_path"].split("/")[-1]]
        uv_true = project(p, gt, converted["K"])
        depth_true = -(p - gt[:3, 3]) @ gt[:3, 2]  # scale 1: normalised depth = true depth
        nearest = np.argmin(np.linalg.norm(rows[:, None, :2] - uv_true[None], axis=2), axis=1)
        np.testing.assert_allclose(rows[:, :2], uv_true[nearest], atol=0.01)
        np.testing.assert_allclose(rows[:, 2], depth_true[nearest], rtol=1e-3)
    split = load_split(converted["root"], "train", downscale=2)
    first = np.array(train["frames"][0]["sparse_depth"])
    loaded = split.depth_points.numpy()
    assert loaded.shape == (sum(len(f["sparse_depth"]) for f in train["frames"]), 4)
    np.testing.assert_allclose(loaded[: len(first), 1:3], first[:, :2] / 2, atol=1e-3)  # at the loaded size
    np.testing.assert_allclose(loaded[: len(first), 3], first[:, 2], rtol=1e-6)
    assert loaded[: len(first), 0].max() == 0 and loaded[-1, 0] == len(train["frames"]) - 1


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(PipelineError, match=r"\[to_transforms\] .*colmap holds no finished COLMAP model.*run the sfm"):
        colmap_to_transforms(
            tmp_path / "colmap", tmp_path / "images_undistorted", tmp_path, default_settings()["transforms"]
        )
    assert list(tmp_path.iterdir()) == []


def test_a_stale_sfm_json_is_refused_naming_it_and_the_stage_to_rerun(converted, tmp_path):
    import shutil

    root = converted["root"]
    shutil.copytree(root / "colmap", tmp_path / "colmap")
    report = json.loads((tmp_path / "colmap" / "sfm.json").read_text())
    del report["undistorted_camera"]  # what an sfm.json of an older version may lack
    write_json(tmp_path / "colmap" / "sfm.json", report)
    with pytest.raises(
        PipelineError,
        match=r"^\[to_transforms\] .*colmap/sfm\.json is not a sfm\.json as sfm writes "
        r"it: the file has no 'undistorted_camera'\. .*rerun the sfm stage",
    ):
        colmap_to_transforms(
            tmp_path / "colmap", root / "images_undistorted", tmp_path / "out", default_settings()["transforms"]
        )
    assert not (tmp_path / "out").exists()


def test_cli_writes_the_three_files(converted, tmp_path, subprocess_env):
    root = converted["root"]
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "to_transforms",
        "--colmap",
        str(root / "colmap"),
        "--undistorted",
        str(root / "images_undistorted"),
        "--out",
        str(tmp_path),
        "--set",
        "transforms.test_every=4",
        "--set",
        "transforms.radius=2.0",
    ]
    done = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    test = json.loads((tmp_path / "transforms_test.json").read_text())
    assert len(test["frames"]) == 4
    assert test["frames"][0]["file_path"].endswith("images_undistorted/frame_00000.png")
    centres = np.array([f["transform_matrix"] for f in test["frames"]])[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 2.0, atol=1e-6)
