"""view: a field of known shape and colour served by viser and opened in a real browser
(headless Chromium, tests/browser.py); the camera conversions and ray bounds it relies on."""

from __future__ import annotations

import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import viser.transforms as vtf
from model_fixtures import COLOUR, HALF, box_scene

from pipeline import PipelineError, viewer
from pipeline.cameras import focal_from_fov, intrinsics_matrix, look_at
from pipeline.export import export_scene
from pipeline.render import RenderCancelled, render_image
from tests.browser import Browser, find_chromium, wait_for
from tests.capture_fixtures import default_settings

PINK = np.array(COLOUR) * 255  # the box's colour as the page shows it


@pytest.fixture
def scene(tmp_path) -> viewer.ViewerScene:
    model, data = box_scene(tmp_path)
    return viewer.load_scene(model, data, default_settings())


def test_viser_cameras_and_ours_are_the_same_camera():
    c2w = look_at([3.0, 1.0, 2.0], [0.0, 0.0, 0.0])
    wxyz, position = viewer.viser_pose(c2w)
    R = vtf.SO3(wxyz).as_matrix()  # viser: OpenCV axes, +z where the camera looks, +y down the image
    assert np.allclose(R[:, 2], -c2w[:3, 2]) and np.allclose(R[:, 1], -c2w[:3, 1])
    assert np.allclose(R[:, 0], c2w[:3, 0]) and np.allclose(position, c2w[:3, 3])
    assert np.allclose(viewer.c2w_from_viser(wxyz, position), c2w)


def test_a_camera_beyond_the_datasets_far_sees_the_scene_at_its_depth(scene):
    # The dataset's rays end at far = 5; this camera is 8 units out, looking at the box's
    # x = +0.4 face.
    camera = viewer.ViewCamera(look_at([8.0, 0.0, 0.0], [0.0, 0.0, 0.0]), scene.fov_y, 4 / 3)
    frame = viewer.render_view(scene, camera, 64, 1)
    H, W = frame["rgb"].shape[:2]
    assert (H, W) == (48, 64)
    centre = frame["rgb"][H // 2 - 2 : H // 2 + 2, W // 2 - 2 : W // 2 + 2].reshape(-1, 3)
    assert np.abs(centre - PINK).max() <= 3
    assert abs(float(np.median(frame["depth"][H // 2 - 2 : H // 2 + 2, W // 2 - 2 : W // 2 + 2])) - (8 - HALF[0])) < 0.1
    assert frame["depth"][0, 0] > 8 + HALF.max()  # a corner misses the box: far behind it


def test_a_render_stops_between_chunks_once_cancelled(scene):
    asked = []

    def cancel() -> bool:
        asked.append(1)
        return len(asked) == 3

    f = focal_from_fov(20, scene.fov_y)
    K = torch.tensor(intrinsics_matrix(f, f, 10.0, 10.0), dtype=torch.float32)
    c2w = torch.tensor(look_at([3.0, 0.0, 0.0], [0.0, 0.0, 0.0]), dtype=torch.float32)
    kw = dict(num_samples=16, background=1.0, chunk=100, device="cpu")  # 400 rays: 4 chunks
    with pytest.raises(RenderCancelled):
        render_image(scene.model, 20, 20, K, c2w, 1.0, 5.0, cancel=cancel, **kw)
    assert len(asked) == 3  # asked before each chunk, stopped before the third
    whole = render_image(scene.model, 20, 20, K, c2w, 1.0, 5.0, cancel=lambda: False, **kw)
    assert torch.equal(whole["rgb"], render_image(scene.model, 20, 20, K, c2w, 1.0, 5.0, **kw)["rgb"])


def test_the_view_stage_finds_the_workflows_files_or_says_what_to_run(tmp_path):
    results = tmp_path / "results" / "box"
    with pytest.raises(PipelineError, match=r"train/box/model.pt does not exist: train the scene first"):
        viewer.resolve_inputs(results, None, None)
    (tmp_path / "src").mkdir()
    model, data = box_scene(tmp_path / "src")
    (tmp_path / "results" / "train" / "box").mkdir(parents=True)
    model.rename(tmp_path / "results" / "train" / "box" / "model.pt")
    with pytest.raises(PipelineError, match="data/box is not a folder: pass --data"):
        viewer.resolve_inputs(results, None, None)
    (tmp_path / "data").mkdir()
    data.rename(tmp_path / "data" / "box")
    assert viewer.resolve_inputs(results, None, None) == (
        tmp_path / "results" / "train" / "box" / "model.pt",
        tmp_path / "data" / "box",
    )


@pytest.fixture(scope="module")
def chromium() -> str:
    path = find_chromium()
    if path is None:
        message = "Chromium is not installed (apt-get install -y chromium): the viewer's browser test cannot run"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{message}. Under CI=true it must run, not skip.", pytrace=False)
        pytest.skip(message)
    return path


@pytest.mark.slow
def test_a_browser_shows_the_field_coarse_first_then_sharp_and_again_after_a_move(scene, chromium, tmp_path):
    v = viewer.serve(scene, port=0, long_side=256)
    try:
        with Browser(v.url, 1100, 700, chromium) as browser:
            levels = len(viewer.LEVELS)
            sharp = lambda: [i for i, f in enumerate(v.frames) if f.level == levels - 1]  # noqa: E731
            wait_for(lambda: sharp(), 120, "a full-size frame")
            # (The page may send its camera more than once while it settles: each restarts the view.)
            run = v.frames[sharp()[0] - levels + 1 : sharp()[0] + 1]
            assert v.frames[0].level == 0 and [f.level for f in run] == list(range(levels))
            assert [max(f.width, f.height) for f in run] == [256 // d for d in viewer.LEVELS]

            # The page shows the render: pink pixels, a colour viser draws nothing in (the browser
            # draws a frame a moment after it arrives: screenshots until it shows, or 30 s).
            def pink() -> int:
                shot = iio.imread(browser.screenshot(tmp_path / "view.png"))[..., :3].astype(float)
                return int((np.abs(shot - PINK).max(-1) < 16).sum())

            wait_for(lambda: pink() > 500, 30, "the box's colour in a screenshot of the page")
            # A camera moved (here by the server, as the GUI's "go to camera" does) comes back from
            # the browser, and its view starts over, coarse.
            seen = len(v.frames)
            client = next(iter(v.server.get_clients().values()))
            wxyz, position = viewer.viser_pose(look_at([0.0, -4.0, 1.0], [0.0, 0.0, 0.0]))
            with client.atomic():
                client.camera.wxyz, client.camera.position = wxyz, position
            wait_for(lambda: sharp()[-1] >= seen, 120, "a full-size frame of the moved camera")
            assert v.frames[seen].level == 0
    finally:
        v.stop()


@pytest.mark.slow
def test_the_exported_mesh_opens_in_a_browser_in_the_fields_colour(tmp_path, chromium):
    # The export's own GLB, read by three.js's glTF loader in the page, the field switched off:
    # what shows is the file. Shaded, so compared by hue: the box's red/green and blue/green
    # ratios (4 and 2) against the frustums' orange and the white page.
    model, data = box_scene(tmp_path)
    settings = default_settings()
    settings["export"].update({"resolution": 48, "density_threshold": 1.0, "point_stride": 2})
    export_scene(model, data, tmp_path / "export", settings, progress=False)
    scene = viewer.load_scene(model, data, default_settings(), viewer.export_folder(None, tmp_path / "export"))
    v = viewer.serve(scene, port=0, field=False, mesh=True)
    try:
        with Browser(v.url, 1100, 700, chromium) as browser:

            def box_hued() -> int:
                rgb = iio.imread(browser.screenshot(tmp_path / "mesh.png"))[..., :3].astype(float) + 1.0
                r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
                return int(((r > 2.5 * g) & (b > 1.4 * g) & (r > 1.4 * b)).sum())

            wait_for(lambda: box_hued() > 500, 60, "the exported box in a screenshot of the page")
        assert v.frames == []  # nothing rendered: the field was off
    finally:
        v.stop()


def test_the_view_command_serves_on_localhost_and_stops(tmp_path, subprocess_env):
    model, data = box_scene(tmp_path)
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "view", "--model", str(model), "--data", str(data)]
        + ["--port", "0", "--seconds", "1"],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "data: open http://127.0.0.1:" in done.stdout
