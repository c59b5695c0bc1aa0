"""The synthetic capture generator: cameras, rendering, video and the demo_video stage."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from pipeline import synthetic
from pipeline.cameras import project


def test_orbit_cameras_look_at_the_target_from_the_requested_radius():
    c2ws = synthetic.orbit_cameras(12, radius=4.0, elevation_deg=25.0, wobble_deg=5.0)
    K = synthetic.intrinsics_for(64, 48, 50.0)
    centres = c2ws[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centres - synthetic.LOOK_AT, axis=1), 4.0)
    for c2w in c2ws:
        np.testing.assert_allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0)
        # The look-at point lands on the principal point; world up looks up in the image.
        np.testing.assert_allclose(project(synthetic.LOOK_AT[None], c2w, K)[0], [32.0, 24.0], atol=1e-9)
        above = project((synthetic.LOOK_AT + [0, 0, 0.5])[None], c2w, K)[0]
        assert above[1] < 24.0
    elevations = np.degrees(np.arcsin((centres[:, 2] - synthetic.LOOK_AT[2]) / 4.0))
    assert elevations.min() >= 20.0 - 1e-9 and elevations.max() <= 30.0 + 1e-9  # 25 ± 5 (wobble)
    assert elevations.max() - elevations.min() > 8.0


def test_render_is_deterministic_textured_and_white_beyond_the_disc():
    c2w = synthetic.orbit_cameras(1)[0]
    K = synthetic.intrinsics_for(160, 90, 50.0)
    a = synthetic.render_view(c2w, K, 160, 90)
    b = synthetic.render_view(c2w, K, 160, 90)
    assert a.shape == (90, 160, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert (a[0] == 255).all()  # the top row sees past the disc: white
    centre = a[30:60, 50:110]
    assert centre.std() > 30  # the still life is textured ...
    keypoints = cv2.SIFT_create().detect(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), None)
    assert len(keypoints) > 100  # ... enough for SIFT even at 160 px
    other = synthetic.render_view(c2w, K, 160, 90, seed=1)
    assert np.abs(other.astype(int) - a).mean() > 20  # another seed, another texture


def test_rendered_pixel_shows_the_surface_point_it_projects_from():
    # The renderer and pipeline.cameras.project must agree on the conventions: unproject a
    # pixel centre independently, hit the disc, project the hit back and compare colours.
    c2w = synthetic.orbit_cameras(8)[3]
    K = synthetic.intrinsics_for(320, 180, 50.0)
    img = synthetic.render_view(c2w, K, 320, 180)
    shade = synthetic.AMBIENT + (1 - synthetic.AMBIENT) * synthetic.LIGHT_DIR[2]  # disc normal +z
    for i, j in [(20, 175), (300, 170)]:  # bottom corners: the disc near the camera, unoccluded
        ray_gl = np.array([(i + 0.5 - K[0, 2]) / K[0, 0], -(j + 0.5 - K[1, 2]) / K[1, 1], -1.0])
        d = c2w[:3, :3] @ ray_gl
        p = c2w[:3, 3] + (-c2w[2, 3] / d[2]) * d  # on the plane z = 0
        np.testing.assert_allclose(project(p[None], c2w, K)[0], [i + 0.5, j + 0.5], atol=1e-6)
        expected = synthetic.albedo(p[None], np.array([0]), 0)[0] * shade * 255
        assert np.abs(img[j, i].astype(float) - expected).max() <= 1.0


def test_write_video_round_trips_through_opencv(tmp_path):
    truth, views = synthetic.render_orbit(6, 96, 64)
    n = synthetic.write_video(views, tmp_path / "v.mp4", 96, 64, fps=12)
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    assert n == 6 and len(frames) == 6 and frames[0].shape == (64, 96, 3)
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(12)
    assert len(truth["frames"]) == 6 and truth["w"] == 96 and truth["fl_x"] == pytest.approx(truth["K"][0][0])
    with pytest.raises(Exception, match="even"):
        synthetic.write_video(iter([]), tmp_path / "odd.mp4", 95, 64)


def test_demo_video_stage_writes_video_and_ground_truth(tmp_path, subprocess_env):
    out = tmp_path / "demo" / "video.mp4"
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "demo_video",
        "--out",
        str(out),
        "--set",
        "demo.frames=5",
        "--set",
        "demo.width=64",
        "--set",
        "demo.height=48",
        "--set",
        "demo.fps=10",
    ]
    done = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    truth = json.loads((tmp_path / "demo" / "ground_truth.json").read_text())
    assert len(truth["frames"]) == 5 and truth["fps"] == 10 and truth["w"] == 64
    assert truth["frames"][2]["time_s"] == pytest.approx(0.2)
    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    assert sorted(p.name for p in out.parent.iterdir()) == ["ground_truth.json", "video.mp4"]  # no temporaries


def test_forward_cameras_move_ahead_looking_down_and_turning_a_little():
    c2ws = synthetic.forward_cameras(9, length=4.0, height=1.2, pitch_deg=20.0, sway=0.1, yaw_deg=8.0, nod_deg=4.0)
    centres = c2ws[:, :3, 3]
    np.testing.assert_allclose(centres[:, 0], np.linspace(0.0, 4.0, 9))  # along +x ...
    np.testing.assert_allclose(centres[:, 2], 1.2)  # ... at the height
    assert np.abs(centres[:, 1]).max() == pytest.approx(0.1)  # swaying sideways
    ahead = -c2ws[:, :3, 2]  # OpenGL: -z looks forward
    pitch = np.degrees(np.arcsin(-ahead[:, 2]))
    yaw = np.degrees(np.arctan2(ahead[:, 1], ahead[:, 0]))
    np.testing.assert_allclose(pitch, 20.0 + 4.0 * np.cos(np.linspace(0, 2 * np.pi, 9)), atol=1e-9)
    np.testing.assert_allclose(yaw, 8.0 * np.sin(np.linspace(0, 2 * np.pi, 9)), atol=1e-9)
    assert (c2ws[:, 2, 1] > 0).all()  # image up is world up
    for c2w in c2ws:
        np.testing.assert_allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-12)


def test_a_supersampled_view_is_the_same_view_with_finer_detail_averaged_in():
    # Rendered 2x larger and area-averaged: the same K, so no shift against the plain render.
    c2w = synthetic.orbit_cameras(8)[1]
    K = synthetic.intrinsics_for(160, 90, 50.0)
    plain = synthetic.render_view(c2w, K, 160, 90).astype(np.float32).mean(axis=2)
    fine = synthetic._downsampled(c2w, 160, 90, 50.0, 0, synthetic.STILL_LIFE, 2).astype(np.float32).mean(axis=2)
    (dx, dy), _ = cv2.phaseCorrelate(plain, fine)
    assert abs(dx) < 0.1 and abs(dy) < 0.1
    assert 0 < np.abs(plain - fine).mean() < 20


@pytest.mark.parametrize("name", sorted(synthetic.FAILURE_MODES))
def test_failure_mode_captures_render_deterministically_with_their_truth(name):
    truth, views = synthetic.render_failure_mode(name)
    first = next(views)
    render, kwargs = synthetic.FAILURE_MODES[name]
    assert first.shape == (kwargs["height"], kwargs["width"], 3) and first.dtype == np.uint8
    assert len(truth["frames"]) == kwargs["count"] and truth["failure_mode"] == name
    assert np.array_equal(first, next(synthetic.render_failure_mode(name)[1]))
    assert first.std() > 20  # textured, not blank


# ----------------------------------------------------------------------------- the demo: like a phone video


def test_the_demo_room_fills_every_pixel_with_texture():
    c2w = synthetic.orbit_cameras(1)[0]
    K = synthetic.intrinsics_for(160, 90, 50.0)
    plain = synthetic.render_view(c2w, K, 160, 90)
    room = synthetic.render_view(c2w, K, 160, 90, scene=synthetic.ROOM_STILL_LIFE)
    assert (plain[0] == 255).all()  # without the room: white above the table
    white = (room == 255).all(axis=2)
    assert not white.any()  # with it: a wall in every pixel ...
    assert room[:20].std() > 15  # ... textured, for SfM and for the field
    assert np.array_equal(room[80:], plain[80:])  # the table near the camera: the same either way


def test_handheld_cameras_shake_and_roll_about_the_orbit_smoothly():
    orbit = synthetic.orbit_cameras(96)
    hand = synthetic.handheld_cameras(96, shake=0.05, roll_deg=2.0)
    shift = hand[:, :3, 3] - orbit[:, :3, 3]
    offset = np.linalg.norm(shift, axis=1)
    assert 0.02 < offset.max() <= 0.05 * 4.0 * np.sqrt(3) + 1e-9  # displaced, within the shake
    roll = np.degrees(np.arcsin(np.clip(hand[:, 2, 0], -1, 1)))  # camera x tilted out of the horizontal
    assert 0.5 < np.abs(roll).max() <= 2.0 + 1e-9
    step = np.linalg.norm(np.diff(orbit[:, :3, 3], axis=0), axis=1).min()
    assert np.linalg.norm(np.diff(shift, axis=0), axis=1).max() < 0.4 * step  # smooth: less than the walk
    for c2w in hand:
        np.testing.assert_allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-12)
    assert np.array_equal(hand, synthetic.handheld_cameras(96, shake=0.05, roll_deg=2.0))
    np.testing.assert_allclose(synthetic.handheld_cameras(96, shake=0.0, roll_deg=0.0), orbit, atol=1e-12)


def test_exposure_drifts_in_brightness_and_white_balance():
    gains = synthetic.exposure(96, gain_stops=0.3, white_balance=0.05)
    brightness = np.log2(gains[:, 1])
    assert gains.shape == (96, 3)
    assert brightness.max() == pytest.approx(0.3, abs=0.01) and brightness.min() == pytest.approx(-0.3, abs=0.01)
    tint = gains[:, 0] / gains[:, 1] - 1.0
    assert tint.max() == pytest.approx(0.05, abs=0.002) and (
        gains[:, 0] / gains[:, 1] + gains[:, 2] / gains[:, 1] == pytest.approx(2.0)
    )
    np.testing.assert_allclose(synthetic.exposure(8, 0.0, 0.0), 1.0)


def test_the_lens_distortion_moves_a_pixel_where_the_opencv_model_says():
    # A point seen through the distorted lens: its pixel is where OpenCV's model (COLMAP's OPENCV,
    # k1, k2) projects it, independently computed with cv2.projectPoints.
    K = synthetic.intrinsics_for(320, 180, 50.0)
    dirs = synthetic.pixel_directions(K, 320, 180, (-0.05, 0.01)).reshape(180, 320, 3)
    for j, i in [(5, 7), (90, 160), (170, 300)]:
        K_cv = K.copy()
        K_cv[:2, 2] -= 0.5  # OpenCV's pixel centres are integers
        pixel, _ = cv2.projectPoints(dirs[j, i][None], np.zeros(3), np.zeros(3), K_cv, np.array([-0.05, 0.01, 0, 0]))
        np.testing.assert_allclose(pixel.ravel(), [i, j], atol=1e-6)
    straight = synthetic.pixel_directions(K, 320, 180).reshape(180, 320, 3)
    np.testing.assert_allclose(dirs[90, 160], straight[90, 160], atol=1e-8)  # hardly any at the centre ...
    assert np.abs(dirs[0, 0] - straight[0, 0]).max() > 0.005  # ... most in the corners (~2 px)


def test_the_demo_capture_carries_its_distortion_and_gains_in_the_truth():
    from pipeline import config

    settings = {**config.resolve()["demo"], "frames": 4, "width": 96, "height": 54}
    truth, views = synthetic.render_demo(settings)
    frames = list(views)
    assert truth["k1"] == settings["k1"] and truth["orbit"]["room"] is True
    gains = np.array([f["colour_gain"] for f in truth["frames"]])
    np.testing.assert_allclose(gains, synthetic.exposure(4, settings["exposure_stops"], settings["white_balance"]))
    brighter, darker = int(np.argmax(gains[:, 1])), int(np.argmin(gains[:, 1]))
    assert frames[brighter].mean() > frames[darker].mean()
    assert not any((f == 255).all(axis=2).any() for f in frames)


def test_the_demo_renders_the_same_frames_in_order_with_two_processes():
    from pipeline import config

    settings = {**config.resolve()["demo"], "frames": 4, "width": 48, "height": 27}
    _, alone = synthetic.render_demo(settings)
    _, shared = synthetic.render_demo(settings, workers=2)
    alone, shared = list(alone), list(shared)
    assert len(shared) == 4 and not np.array_equal(alone[0], alone[1])  # the frames differ ...
    for a, b in zip(alone, shared):
        np.testing.assert_array_equal(a, b)  # ... and come back in order
