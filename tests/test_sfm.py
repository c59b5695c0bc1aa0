"""sfm with real pycolmap on synthetic captures: accuracy against the known cameras, the full
video path through to the training loader, and the failures people meet."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from capture_fixtures import (
    default_settings,
    pose_accuracy,
    write_failure_mode_video,
    write_orbit_photos,
    write_orbit_video,
)

from pipeline import PipelineError, sfm, synthetic, transforms, video
from pipeline.dataset import load_split

VIDEO_W, VIDEO_H, MAX_SIDE = 640, 360, 576  # frames are written at 576×324: K scales by 0.9


# ----------------------------------------------------------------------------- fast unit tests


def test_choose_matcher_follows_the_input_kind_and_the_frame_count():
    few, many = sfm.EXHAUSTIVE_MAX_FRAMES, sfm.EXHAUSTIVE_MAX_FRAMES + 1
    assert sfm.choose_matcher("auto", "video", many)[0] == "sequential"
    assert sfm.choose_matcher("auto", "video", few) == (
        "exhaustive",
        f"{few} video frames <= {few}: every pair costs no more than sequential matching (bench/bench_matching.py)",
    )
    assert sfm.choose_matcher("auto", "photos", 500)[0] == "exhaustive"
    assert sfm.choose_matcher("auto", None, 500)[0] == "exhaustive"
    assert sfm.choose_matcher("exhaustive", "video", many) == ("exhaustive", "as configured")
    assert sfm.choose_matcher("sequential", "photos", 3) == ("sequential", "as configured")


def test_first_octave_auto_upsamples_only_frames_with_few_features():
    wanted = sfm.UPSAMPLE_BELOW
    assert sfm.choose_first_octave("auto", wanted - 1)[0] == -1
    assert sfm.choose_first_octave("auto", wanted)[0] == 0
    assert sfm.choose_first_octave("auto", 871.0) == (  # the kitchen photos at full size
        -1,
        f"871 median features at full size < {wanted}: small or plain frames, first octave upsampled",
    )
    assert sfm.choose_first_octave("auto", 1474.0)[0] == 0  # bench_capture's synthetic 960x540 frames
    assert sfm.choose_first_octave(0, 10.0) == (0, "as configured")
    assert sfm.choose_first_octave(-1, 1e5) == (-1, "as configured")


def test_good_ratio_auto_wants_every_frame_of_a_short_capture_and_most_of_a_long_one():
    few, many = sfm.EXHAUSTIVE_MAX_FRAMES, sfm.EXHAUSTIVE_MAX_FRAMES + 1
    assert sfm.choose_good_ratio("auto", 25)[0] == 1.0  # the kitchen photos
    assert sfm.choose_good_ratio("auto", few)[0] == 1.0
    assert sfm.choose_good_ratio("auto", many)[0] == sfm.LONG_VIDEO_GOOD_RATIO < 1.0
    assert sfm.choose_good_ratio(0.8, 25) == (0.8, "as configured")


def test_a_camera_with_disagreeing_focal_lengths_or_wild_distortion_is_implausible():
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 300.0, 320, 180)
    assert sfm.camera_problem(cam) is None
    cam.params = [566.2, 48.5, 160.0, 90.0, 0.0, 0.0, 0.0, 0.0]  # forward motion left fy free
    assert sfm.camera_problem(cam) == "its focal lengths disagree (fx 566 px, fy 48 px)"
    cam.params = [300.0, 310.0, 160.0, 90.0, -4.1, 103.5, 0.0, 0.0]
    assert sfm.camera_problem(cam).startswith("its parameters are implausible (OPENCV 300, 310, 160, 90, -4.1, 104")
    radial = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 300.0, 320, 180)
    radial.params = [300.0, 160.0, 90.0, -0.05]
    assert sfm.camera_problem(radial) is None


def _outcome(attempt, median_features=500):
    return sfm.Outcome(attempt, None, [], set(), {}, {"a": median_features}, {}, [], {}, Path("db"))


def _climb(first, n_frames, median_features=500, limit=6):
    """The attempts the ladder makes when every one falls short."""
    steps, attempts = list(sfm.LADDER), [first]
    while len(attempts) < limit:
        nxt = sfm.next_attempt(attempts[-1], steps, n_frames, _outcome(attempts[-1], median_features))
        if nxt is None:
            break
        attempts.append(nxt)
    return attempts


def test_the_ladder_adds_one_change_at_a_time_cheapest_first():
    first = sfm.Attempt("as configured", 0, 4096, "sequential", 10, False, "OPENCV", "incremental")
    attempts = _climb(first, 30)
    assert [a.change for a in attempts] == [
        "as configured",
        "SIMPLE_RADIAL camera (one focal length, one distortion term)",
        "relaxed initial-pair and registration thresholds",
        "exhaustive matching (every pair)",
        "upsampled SIFT (first_octave -1)",
        "global mapper (GLOMAP)",
    ]
    last = attempts[-1]
    assert (last.camera_model, last.matcher, last.first_octave, last.mapper) == (
        "SIMPLE_RADIAL",
        "exhaustive",
        -1,
        "global",
    )
    # Each attempt differs from the one before in exactly one setting (relaxed goes with incremental).
    for a, b in zip(attempts, attempts[1:]):
        changed = {k for k, v in a.as_dict().items() if b.as_dict()[k] != v} - {"relaxed"}
        assert len(changed) <= 1 and (changed or a.relaxed != b.relaxed)
    # Only the SIFT step needs new features: the others reuse the database.
    assert [a.features_key for a in attempts] == [(0, 4096)] * 4 + [(-1, 4096)] * 2


def test_mapper_auto_maps_long_captures_globally_and_the_ladder_falls_back_to_incremental():
    assert sfm.choose_mapper("auto", sfm.LONG_CAPTURE)[0] == "incremental"
    assert sfm.choose_mapper("auto", sfm.LONG_CAPTURE + 1)[0] == "global"
    assert sfm.choose_mapper("incremental", 500) == ("incremental", "as configured")
    # and gives long videos COLMAP's SIMPLE_RADIAL camera first, short ones OPENCV.
    assert sfm.choose_camera_model("auto", sfm.LONG_CAPTURE)[0] == "OPENCV"
    assert sfm.choose_camera_model("auto", sfm.LONG_CAPTURE + 1)[0] == "SIMPLE_RADIAL"
    assert sfm.choose_camera_model("OPENCV", 500) == ("OPENCV", "as configured")
    first = sfm.Attempt("as configured", -1, 2048, "sequential", 10, True, "OPENCV", "global")
    attempts = _climb(first, 150, median_features=1500)
    # Relaxed thresholds are the incremental mapper's: not tried while mapping globally.
    assert [a.change for a in attempts] == [
        "as configured",
        "SIMPLE_RADIAL camera (one focal length, one distortion term)",
        "wider sequential matching (overlap 20, quadratic)",
        "incremental mapper (COLMAP)",
    ]
    assert attempts[-1].mapper == "incremental"


def test_the_ladder_skips_what_is_done_or_cannot_help():
    # A long video: more pairs means a wider sequential window, not every pair.
    first = sfm.Attempt("as configured", -1, 4096, "sequential", 10, False, "SIMPLE_RADIAL", "incremental")
    attempts = _climb(first, 150, median_features=2000)
    assert [a.change for a in attempts] == [
        "as configured",
        "relaxed initial-pair and registration thresholds",
        "wider sequential matching (overlap 20, quadratic)",
        "global mapper (GLOMAP)",
    ]
    # More features are tried only when the extraction hit the cap.
    capped = _climb(first, 150, median_features=4096)
    assert "more SIFT features (8192)" in [a.change for a in capped]
    assert len(_climb(first, 150, limit=2)) == 2


def test_diagnosis_does_not_suggest_what_the_ladder_tried():
    few = ([40, 60, 50, 30], [0, 1, 0, 0])
    assert "first_octave" in sfm.diagnose(4, 0, *few)[1]
    assert "first_octave" not in sfm.diagnose(4, 0, *few, tried=frozenset({"upsampled"}))[1]
    apart = ([900, 800, 1000, 700], [0, 0, 0, 1])
    assert "exhaustive" in sfm.diagnose(4, 0, *apart)[1]
    assert "exhaustive" not in sfm.diagnose(4, 0, *apart, tried=frozenset({"exhaustive"}))[1]
    chained = ([900, 800, 1000, 700], [3, 2, 3, 2])
    assert sfm.diagnose(4, 0, *chained, tried=frozenset({"exhaustive", "global"}))[1] == (
        "walk around the subject instead of panning from one place, add frames from in between"
    )


@pytest.mark.parametrize(
    "features, pairs, contrast, sharp, expect, code",
    [
        ([3, 0, 5, 2], [0, 0, 0, 0], [1.0] * 4, [0.5] * 4, "nearly blank", "blank_frames"),
        ([40, 60, 50, 30], [0, 1, 0, 0], [40.0] * 4, [5.0] * 4, "blurred", "blurred_frames"),
        ([40, 60, 50, 30], [0, 1, 0, 0], None, None, "too few features", "few_features"),
        (
            [900, 800, 1000, 700],
            [0, 0, 0, 1],
            [40.0] * 4,
            [300.0] * 4,
            "too little overlap between frames:",
            "little_overlap",
        ),
        (
            [900, 800, 1000, 700],
            [0, 0, 1, 0],
            [40.0] * 4,
            [10.0] * 4,
            "overlap between frames or motion blur",
            "little_overlap",
        ),
        ([900, 800, 1000, 700], [3, 2, 3, 2], [40.0] * 4, [300.0] * 4, "too little parallax", "no_single_model"),
    ],
)
def test_diagnosis_is_chosen_from_the_numbers(features, pairs, contrast, sharp, expect, code):
    what, todo = sfm.diagnose(len(features), 0, features, pairs, contrast, sharp)
    assert expect in what and todo
    assert sfm.diagnosis(len(features), 0, features, pairs, contrast, sharp) == (code, what, todo)
    assert code in sfm.DIAGNOSES


def test_undistortion_maps_shift_only_without_distortion_and_invert_it_with():
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 100.0, 64, 48)
    pinhole = sfm.pinhole_camera(cam)
    assert pinhole.model.name == "PINHOLE" and pinhole.focal_length_x == pytest.approx(100.0)
    map_x, map_y, outside = sfm.undistortion_maps(cam, pinhole)
    u, v = np.meshgrid(np.arange(pinhole.width, dtype=np.float32), np.arange(pinhole.height, dtype=np.float32))
    np.testing.assert_allclose(map_x, u + (cam.principal_point_x - pinhole.principal_point_x), atol=1e-4)
    np.testing.assert_allclose(map_y, v + (cam.principal_point_y - pinhole.principal_point_y), atol=1e-4)
    assert outside == 0.0
    cam.params = [100.0, 100.0, 32.0, 24.0, -0.2, 0.05, 0.001, 0.0]
    pinhole = sfm.pinhole_camera(cam)
    map_x, map_y, outside = sfm.undistortion_maps(cam, pinhole)
    # The pinhole pixel (50, 40) reads from where the distorted camera sees the same ray.
    ray = np.array(
        [
            [
                (50.5 - pinhole.principal_point_x) / pinhole.focal_length_x,
                (40.5 - pinhole.principal_point_y) / pinhole.focal_length_y,
                1.0,
            ]
        ]
    )
    src = cam.img_from_cam(ray)[0] - 0.5
    assert (map_x[40, 50], map_y[40, 50]) == pytest.approx(tuple(src), abs=1e-3)
    assert outside == 0.0


def test_undistorted_frames_invent_no_pixels():
    """Pincushion distortion: a pinhole view with the frame's own K reaches beyond the frame at
    its corners (those pixels would repeat the border and be trained on); COLMAP's choice of
    pinhole camera stays inside it."""
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 100.0, 64, 48)
    cam.params = [100.0, 100.0, 32.0, 24.0, 0.2, 0.05, 0.001, 0.0]
    same_k = pycolmap.Camera.create_from_model_name(2, "PINHOLE", 100.0, 64, 48)
    same_k.params = [100.0, 100.0, 32.0, 24.0]
    assert sfm.undistortion_maps(cam, same_k)[2] > 0.02
    pinhole = sfm.pinhole_camera(cam)
    map_x, map_y, outside = sfm.undistortion_maps(cam, pinhole)
    assert outside == 0.0 and map_x.shape == (pinhole.height, pinhole.width)
    assert map_x.min() >= -0.5 and map_x.max() <= 63.5 and map_y.min() >= -0.5 and map_y.max() <= 47.5


# ----------------------------------------------------------------------------- the full video path


@pytest.fixture(scope="module")
def video_path_run(tmp_path_factory):
    """synthetic mp4 -> extract_frames -> sfm -> to_transforms, with default settings but a
    40-frame target and 576 px frames (so the test fits in seconds), and sequential matching
    (`auto` would match 40 frames exhaustively) so that loop detection is covered."""
    root = tmp_path_factory.mktemp("capture")
    truth = write_orbit_video(root / "video.mp4", 48, VIDEO_W, VIDEO_H)
    settings = default_settings()
    frames = video.extract_frames(
        root / "video.mp4",
        root / "images",
        root / "frames.json",
        {**settings["frames"], "target": 40, "max_side": MAX_SIDE},
        progress=False,
    )
    # One thread: COLMAP's multi-threaded bundle adjustment is not repeatable run to run (the
    # pixel error below ranged 0.40-1.03 px over four runs with two); one thread is.
    report = sfm.run_sfm(
        root / "images",
        root / "colmap",
        root / "images_undistorted",
        {**settings["sfm"], "matcher": "sequential"},
        root / "frames.json",
        progress=False,
        threads=1,
    )
    out = transforms.colmap_to_transforms(root / "colmap", root / "images_undistorted", root, settings["transforms"])
    accuracy = pose_accuracy(root, root / "frames.json", truth, MAX_SIDE / VIDEO_W, report["camera"])
    print(
        "\nvideo path accuracy:",
        json.dumps(
            {"registered": f"{report['registered']}/{report['total']}", **accuracy, "timings_s": report["timings_s"]}
        ),
    )
    return {"root": root, "truth": truth, "frames": frames, "sfm": report, "out": out, "accuracy": accuracy}


@pytest.mark.slow
def test_video_path_registers_nearly_every_frame(video_path_run):
    report = video_path_run["sfm"]
    assert report["total"] == video_path_run["frames"]["summary"]["kept"] == 40
    assert report["registered"] / report["total"] >= 0.95
    matching = report["matching"]
    assert matching["method"] == "sequential" and matching["loop_detection"] is True
    assert "built from this capture" in matching["vocab_tree"] and matching["words"] >= 16
    assert (video_path_run["root"] / "colmap" / "vocab_tree.bin").is_file()


@pytest.mark.slow
def test_video_path_recovers_the_true_cameras(video_path_run):
    acc = video_path_run["accuracy"]
    assert acc["median_rotation_deg"] <= 0.5
    assert acc["median_centre_err_rel"] <= 0.01
    assert acc["focal_err_rel"] <= 0.03


@pytest.mark.slow
def test_projection_with_the_recovered_camera_lands_on_the_true_pixel(video_path_run):
    """In the recovered camera's own (undistorted, cropped) image: the 1.36-1.69 px this test
    read from 2026-12-17 on (an XFAIL) were the crop, a true pixel taken in the frame and
    compared with a pixel of the 575×322 undistorted image (see pose_accuracy)."""
    acc = video_path_run["accuracy"]
    assert acc["median_pixel_err"] <= 1.0 and acc["p95_pixel_err"] <= 2.0


@pytest.mark.slow
def test_sfm_writes_model_points_and_report(video_path_run):
    root, report = video_path_run["root"], video_path_run["sfm"]
    colmap = root / "colmap"
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in (colmap / "sparse" / "0").iterdir()}
    assert (colmap / "database.db").stat().st_size > 0
    ply = (colmap / "points3D.ply").read_bytes()
    assert ply.startswith(b"ply") and f"element vertex {report['points3D']}".encode() in ply
    on_disk = json.loads((colmap / "sfm.json").read_text())
    assert on_disk["registered"] == report["registered"] and on_disk["points3D"] > 1000
    assert 0 < on_disk["mean_reprojection_error_px"] < 1.0
    assert set(on_disk["timings_s"]) >= {"features", "matching (sequential)", "mapping (incremental)", "undistortion"}
    assert on_disk["attempt_kept"] == 1 and len(on_disk["attempts"]) == 1  # the first attempt was good
    assert on_disk["attempts"][0]["registered"] == on_disk["registered"] and on_disk["attempts"][0]["kept"]
    assert on_disk["threads"] == 1 and on_disk["repeatable"] is True
    per_image = {e["name"]: e for e in on_disk["images"]}
    assert len(per_image) == 40 and all(e["features"] > 300 for e in per_image.values())
    assert all(e["reprojection_error_px"] < 1.5 for e in per_image.values() if e["registered"])
    assert on_disk["camera"]["model"] == "OPENCV" and on_disk["undistorted_camera"]["camera_model"] == "PINHOLE"
    undistorted = sorted(p.name for p in (root / "images_undistorted").iterdir())
    assert undistorted == sorted(n for n, e in per_image.items() if e["registered"])
    # No temporaries left beside the outputs.
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


@pytest.fixture(scope="module")
def demo_capture_run(tmp_path_factory):
    """The demo capture as the default target makes it (room, hand-held camera, lens distortion,
    drifting exposure), shortened to 40 frames, through extract_frames -> sfm -> to_transforms
    with the default settings."""
    from pipeline import config

    root = tmp_path_factory.mktemp("demo_capture")
    settings = default_settings()
    demo = {**config.resolve()["demo"], "frames": 40}
    synthetic.write_demo(root / "video.mp4", root / "ground_truth.json", demo, progress=False)
    truth = json.loads((root / "ground_truth.json").read_text())
    video.extract_frames(root / "video.mp4", root / "images", root / "frames.json", settings["frames"], progress=False)
    report = sfm.run_sfm(
        root / "images",
        root / "colmap",
        root / "images_undistorted",
        settings["sfm"],
        root / "frames.json",
        progress=False,
        threads=1,
    )
    transforms.colmap_to_transforms(root / "colmap", root / "images_undistorted", root, settings["transforms"])
    accuracy = pose_accuracy(root, root / "frames.json", truth, 1.0, report["camera"])
    print(
        "\ndemo capture accuracy:",
        json.dumps({"registered": f"{report['registered']}/{report['total']}", **accuracy, "camera": report["camera"]}),
    )
    return {"truth": truth, "sfm": report, "accuracy": accuracy, "root": root}


@pytest.mark.slow
def test_the_demo_capture_recovers_its_true_cameras_and_lens(demo_capture_run):
    # Through the room, the shake, the distortion and the exposure drift: every frame registers,
    # poses as accurate as on the plain orbit, and COLMAP's camera finds the focal length and
    # the barrel distortion the frames were rendered with.
    report, acc, truth = demo_capture_run["sfm"], demo_capture_run["accuracy"], demo_capture_run["truth"]
    assert report["registered"] == report["total"] == 40
    assert acc["median_rotation_deg"] <= 0.5 and acc["median_centre_err_rel"] <= 0.01
    cam = report["camera"]
    if cam["model"] == "OPENCV":  # the default; SIMPLE_RADIAL where the ladder went on
        fx, fy, cx, cy, k = cam["params"][:5]
        f = 0.5 * (fx + fy)
    else:
        assert cam["model"] == "SIMPLE_RADIAL"
        f, cx, cy, k = cam["params"]
    assert abs(f - truth["fl_x"]) / truth["fl_x"] <= 0.03
    assert abs(k - truth["k1"]) <= 0.02
    # The undistorted frames are pinhole: the SfM points' projections through the written K land
    # on them (sparse_depth rows), and the frames carry the exposure drift into training.
    meta = json.loads((demo_capture_run["root"] / "transforms_train.json").read_text())
    assert meta["camera_model"] == "PINHOLE" and all(len(f["sparse_depth"]) > 50 for f in meta["frames"])


@pytest.mark.slow
def test_video_path_dataset_loads_in_the_training_loader(video_path_run):
    root, out = video_path_run["root"], video_path_run["out"]
    train = load_split(root, "train")
    test = load_split(root, "test")
    n = video_path_run["sfm"]["registered"]
    assert len(train) + len(test) == n and len(test) == len(range(0, n, 8))
    # COLMAP's undistorted camera: about the frames' 576x324, a little smaller (no blank pixels)
    cam = video_path_run["sfm"]["undistorted_camera"]
    assert train.images.shape[1:] == (cam["h"], cam["w"], 3) and float(train.images.max()) <= 1.0
    assert 300 <= cam["h"] <= 324 and 540 <= cam["w"] <= 576
    assert train.near == pytest.approx(out["train"]["near"]) and train.far > train.near
    # Normalised like Lego: cameras at radius 4 around the scene, up +z; the still life
    # (its sparse points) inside the aabb around the origin.
    radii = np.linalg.norm(train.c2w[:, :3, 3].numpy(), axis=1)
    assert radii.mean() == pytest.approx(4.0, rel=0.02)
    lo, hi = np.array(out["train"]["aabb"])
    assert np.all(lo < 0) and np.all(hi > 0) and np.all(hi - lo < 6.0)
    # Ray range covers the still life seen from radius 4: roughly 4 ± disc radius.
    assert 1.0 < train.near < 3.5 and 5.0 < train.far < 9.0
    # The stored transform maps COLMAP's camera centres onto the normalised ones.
    rec = pycolmap.Reconstruction(str(root / "colmap" / "sparse" / "0"))
    centres = {im.name: im.projection_center() for im in rec.images.values() if im.has_pose}
    T = np.array(out["train"]["normalization"]["transform"])
    for fr in out["train"]["frames"]:
        c = centres[Path(fr["file_path"]).name]
        np.testing.assert_allclose(T[:3, :3] @ c + T[:3, 3], np.array(fr["transform_matrix"])[:3, 3], atol=1e-9)


# ----------------------------------------------------------------------------- failure modes of real captures

# The stage before it adapted: SIFT at full size, sequential matching, the one attempt.
FIXED_SETTINGS = {
    "first_octave": 0,
    "matcher": "sequential",
    "quadratic_overlap": False,
    "attempts": 1,
    "camera_model": "OPENCV",
    "mapper": "incremental",
}
# What a usable reconstruction of a failure-mode capture gives (median errors; pixels at the
# capture's size, 320-480 px wide: the adaptive stage's are 0.8-3.0 px, 2026-12-20).
GOOD = {"registered": 0.95, "relative_rotation_deg": 0.5, "centre_err": 0.02, "focal_err": 0.03, "pixel_err": 5.0}


@pytest.fixture(scope="module", params=sorted(synthetic.FAILURE_MODES))
def failure_mode(request, tmp_path_factory):
    """One of synthetic.FAILURE_MODES as a one-frame-a-second video, through extract_frames."""
    root = tmp_path_factory.mktemp(request.param)
    truth = write_failure_mode_video(root / "video.mp4", request.param)
    video.extract_frames(
        root / "video.mp4", root / "images", root / "frames.json", default_settings()["frames"], progress=False
    )
    return request.param, root, truth


def reconstruct(root: Path, truth: dict, sfm_settings: dict, out: str) -> tuple[dict | None, dict | None, str]:
    """sfm (one thread: repeatable) and to_transforms on the capture; (sfm report, pose accuracy,
    error message): the first two None when the stage fails."""
    try:
        report = sfm.run_sfm(
            root / "images",
            root / out,
            root / f"{out}_und",
            sfm_settings,
            root / "frames.json",
            progress=False,
            threads=1,
        )
    except PipelineError as err:
        return None, None, str(err)
    transforms.colmap_to_transforms(
        root / out, root / f"{out}_und", root / f"{out}_data", default_settings()["transforms"]
    )
    return report, pose_accuracy(root / f"{out}_data", root / "frames.json", truth, 1.0, report["camera"]), ""


def shortfalls(report: dict | None, acc: dict | None) -> list[str]:
    """What keeps a reconstruction from being usable (empty: it is good)."""
    if report is None:
        return ["the stage failed"]
    found = []
    if report["registered"] < GOOD["registered"] * report["total"]:
        found.append(f"registered {report['registered']}/{report['total']}")
    if acc["median_relative_rotation_deg"] > GOOD["relative_rotation_deg"]:
        found.append(f"relative rotation error {acc['median_relative_rotation_deg']:.2f} deg")
    if acc["median_centre_err_rel"] > GOOD["centre_err"]:
        found.append(f"camera centres off by {acc['median_centre_err_rel']:.1%}")
    if acc["focal_err_rel"] > GOOD["focal_err"]:
        found.append(f"focal length off by {acc['focal_err_rel']:.1%}")
    if acc["median_pixel_err"] > GOOD["pixel_err"]:
        found.append(f"the subject's points land {acc['median_pixel_err']:.1f} px off")
    return found


@pytest.mark.slow
def test_failure_mode_defeats_the_fixed_settings(failure_mode):
    """The synthetic capture really reproduces the failure: the stage as it was before it
    adapted fails on it, or gives cameras that are wrong (forward_ground since 2026-12-17: all
    24 frames register, but the subject's points land ~9 px off, against ~3 px with the
    adaptive stage: the focal length 2.4 % off, consecutive rotations 0.18° against 0.06°)."""
    name, root, truth = failure_mode
    report, acc, error = reconstruct(root, truth, {**default_settings()["sfm"], **FIXED_SETTINGS}, "fixed")
    found = shortfalls(report, acc)
    print(f"\n{name}, fixed settings: {found} {error[:300]}")
    assert found


@pytest.mark.slow
def test_failure_mode_registers_with_the_adaptive_stage(failure_mode):
    name, root, truth = failure_mode
    report, acc, error = reconstruct(root, truth, default_settings()["sfm"], "adaptive")
    assert report is not None, error
    print(f"\n{name}: " + "; ".join(a["summary"] for a in report["attempts"]), json.dumps(acc))
    assert shortfalls(report, acc) == []
    # What `auto` became, and every attempt with its settings, time and outcome, are in sfm.json.
    assert report["auto"]["first_octave"]["value"] == -1 and report["auto"]["matcher"]["value"] == "exhaustive"
    on_disk = json.loads((root / "adaptive" / "sfm.json").read_text())
    attempts = on_disk["attempts"]
    assert [a["attempt"] for a in attempts] == list(range(1, len(attempts) + 1))
    assert [a["kept"] for a in attempts].count(True) == 1 and attempts[on_disk["attempt_kept"] - 1]["kept"]
    assert all(
        set(a) >= {"change", "settings", "seconds", "registered", "models", "camera", "summary"} for a in attempts
    )
    assert on_disk["threads"] == 1 and on_disk["repeatable"] is True


# ----------------------------------------------------------------------------- failures and partial results


@pytest.mark.slow
def test_blank_video_fails_with_the_featureless_diagnosis(tmp_path):
    frames = [np.full((90, 160, 3), 128, np.uint8) for _ in range(24)]
    synthetic.write_video(frames, tmp_path / "video.mp4", 160, 90)
    settings = default_settings()
    video.extract_frames(
        tmp_path / "video.mp4", tmp_path / "images", tmp_path / "frames.json", settings["frames"], progress=False
    )
    with pytest.raises(PipelineError) as err:
        sfm.run_sfm(
            tmp_path / "images",
            tmp_path / "colmap",
            tmp_path / "und",
            settings["sfm"],
            tmp_path / "frames.json",
            progress=False,
        )
    message = str(err.value)
    assert message.startswith("[sfm] COLMAP registered 0 of the 24 frames in ")
    # The ladder ran before the diagnosis, which says what was tried and does not suggest it again.
    assert "Tried 4 attempts (sfm.attempts is 6): 1. as configured: 0/24" in message
    assert "4. global mapper (GLOMAP): 0/24" in message and "first_octave" not in message.split("Tried")[0]
    assert str(tmp_path / "images") in message
    assert "too few features: the frames are nearly blank" in message and "textured subject" in message
    assert err.value.reason_code == "blank_frames"  # the diagnosis as a code, for programs
    assert not (tmp_path / "colmap").exists() and not (tmp_path / "und").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.fixture(scope="module")
def two_scene_run(tmp_path_factory):
    """A photo folder mixing two unrelated captures: 20 photos of one still life, 12 of another
    (other textures), which COLMAP reconstructs as two separate models."""
    root = tmp_path_factory.mktemp("two_scenes")
    write_orbit_photos(root / "photos", 20, 320, 180, prefix="A_", arc_deg=120.0, seed=0)
    write_orbit_photos(root / "photos", 12, 320, 180, prefix="B_", arc_deg=80.0, seed=7)
    settings = default_settings()
    video.extract_frames(root / "photos", root / "images", root / "frames.json", settings["frames"], progress=False)
    # One attempt: no ladder step joins unrelated scenes. One thread: repeatable (which small
    # model comes back varies with threads).
    report = sfm.run_sfm(
        root / "images",
        root / "colmap",
        root / "und",
        {**settings["sfm"], "attempts": 1},
        root / "frames.json",
        progress=False,
        threads=1,
    )
    return root, report


@pytest.mark.slow
def test_several_models_keep_the_largest(two_scene_run):
    root, report = two_scene_run
    assert report["matching"]["method"] == "exhaustive"  # photos: order means nothing
    assert len(report["models"]) >= 2 and report["models"][0] == 20 and report["registered"] == 20
    rec = pycolmap.Reconstruction(str(root / "colmap" / "sparse" / "0"))
    assert sorted(im.name for im in rec.images.values() if im.has_pose) == [f"A_{i:03d}.png" for i in range(20)]


@pytest.mark.slow
def test_global_mapper_also_keeps_the_largest_model(two_scene_run, tmp_path):
    root, _ = two_scene_run
    report = sfm.run_sfm(
        root / "images",
        tmp_path / "colmap",
        tmp_path / "und",
        {**default_settings()["sfm"], "mapper": "global", "attempts": 1, "threads": 2},
        root / "frames.json",
        progress=False,
    )
    assert "mapping (global)" in report["timings_s"]
    assert report["threads"] == 2 and report["repeatable"] is False  # sfm.threads, as no threads were passed
    assert report["registered"] == 20 and report["models"][0] == 20 and len(report["models"]) >= 2
    assert report["dropped"] == [f"B_{i:03d}.png" for i in range(12)]
    assert report["mean_reprojection_error_px"] < 1.0


@pytest.mark.slow
def test_partial_registration_continues_and_lists_the_dropped_frames(two_scene_run, tmp_path):
    root, report = two_scene_run
    dropped = [f"B_{i:03d}.png" for i in range(12)]
    assert report["dropped"] == dropped and report["registered_ratio"] == pytest.approx(20 / 32, abs=1e-4)
    on_disk = json.loads((root / "colmap" / "sfm.json").read_text())
    assert [e["name"] for e in on_disk["images"] if not e["registered"]] == dropped
    assert all(
        e["status"] == "not registered: matched, but in a smaller separate model"
        and e["reason_code"] == "separate_model"
        for e in on_disk["images"]
        if not e["registered"]
    )
    assert sorted(p.name for p in (root / "und").iterdir()) == [f"A_{i:03d}.png" for i in range(20)]
    # Photo names survive into the dataset; the dropped ones are listed there too.
    out = transforms.colmap_to_transforms(root / "colmap", root / "und", tmp_path, default_settings()["transforms"])
    names = sorted(Path(f["file_path"]).name for s in ("train", "test") for f in out[s]["frames"])
    assert names == [f"A_{i:03d}.png" for i in range(20)] and out["train"]["source"]["dropped"] == dropped
    # Stricter than the registered fraction: the same input fails, naming the numbers.
    strict = {**default_settings()["sfm"], "min_registered_ratio": 0.9, "attempts": 1}
    # (Which smaller models the rerun finds varies with COLMAP's thread timing: the 12 B photos
    # come back as a second model in some runs and not in others, so only the largest is named.)
    with pytest.raises(PipelineError, match=r"\[sfm\] COLMAP registered 20 of the 32 frames .*models \[20"):
        sfm.run_sfm(
            root / "images", tmp_path / "colmap", tmp_path / "und", strict, root / "frames.json", progress=False
        )
    assert not (tmp_path / "colmap").exists()


@pytest.mark.slow
def test_the_fewest_photos_accepted_are_enough_for_every_later_stage(tmp_path):
    """frames.min_frames: auto accepts 8 photos; they register and split into the test view and
    the 7 training views the minimum promises."""
    write_orbit_photos(tmp_path / "photos", 8, 320, 180, arc_deg=90.0)
    settings = default_settings()
    video.extract_frames(
        tmp_path / "photos", tmp_path / "images", tmp_path / "frames.json", settings["frames"], progress=False
    )
    report = sfm.run_sfm(
        tmp_path / "images",
        tmp_path / "colmap",
        tmp_path / "und",
        settings["sfm"],
        tmp_path / "frames.json",
        progress=False,
        threads=1,
    )
    assert report["registered"] == 8
    transforms.colmap_to_transforms(tmp_path / "colmap", tmp_path / "und", tmp_path, settings["transforms"])
    assert len(load_split(tmp_path, "test")) == 1 and len(load_split(tmp_path, "train")) == 7


def tag_focal_35mm(folder: Path, focal_px: float | list[float], width: int) -> None:
    """Give each JPEG in ``folder`` the EXIF FocalLengthIn35mmFilm a phone would write for a
    focal length of ``focal_px`` (one value, or one per photo) at ``width`` px."""
    from PIL import Image

    photos = sorted(folder.glob("*.jpg"))
    focals = focal_px if isinstance(focal_px, list) else [focal_px] * len(photos)
    for path, f in zip(photos, focals):
        exif = Image.Exif()
        exif[0x8769] = {0xA405: round(f / width * 35.0)}  # mm, an integer as EXIF has it
        with Image.open(path) as image:
            image.load()
            image.save(path, exif=exif.tobytes(), quality=95)


def test_photos_exif_focal_length_becomes_the_focal_prior(tmp_path):
    truth = write_orbit_photos(tmp_path / "same", 8, 320, 180, arc_deg=90.0)
    tag_focal_35mm(tmp_path / "same", truth["fl_x"], 320)
    frames = default_settings()["frames"]
    report = video.extract_frames(tmp_path / "same", tmp_path / "i1", tmp_path / "f1.json", frames, progress=False)
    expected = round(truth["fl_x"] / 320 * 35) / 35 * 320  # what the rounded 35 mm value says
    assert [f["exif_focal_px"] for f in report["frames"]] == [pytest.approx(expected, abs=0.01)] * 8
    assert report["summary"]["focal_prior_px"] == pytest.approx(expected, abs=0.01)
    assert "EXIF" in report["summary"]["focal_prior"]
    write_orbit_photos(tmp_path / "zoomed", 8, 320, 180, arc_deg=90.0)
    tag_focal_35mm(tmp_path / "zoomed", [300.0] * 4 + [400.0] * 4, 320)
    zoomed = video.extract_frames(tmp_path / "zoomed", tmp_path / "i2", tmp_path / "f2.json", frames, progress=False)
    assert zoomed["summary"]["focal_prior_px"] is None and "differ" in zoomed["summary"]["focal_prior"]
    write_orbit_photos(tmp_path / "plain", 8, 320, 180, arc_deg=90.0)
    plain = video.extract_frames(tmp_path / "plain", tmp_path / "i3", tmp_path / "f3.json", frames, progress=False)
    assert plain["summary"]["focal_prior_px"] is None and "not every photo" in plain["summary"]["focal_prior"]


@pytest.mark.slow
def test_sfm_starts_from_the_exif_focal_length_as_a_prior(tmp_path):
    """The frames carry no EXIF (PNG), so sfm takes the photos' focal length from frames.json:
    COLMAP's camera starts there, marked as a prior, and sfm.json says so."""
    truth = write_orbit_photos(tmp_path / "photos", 8, 320, 180, arc_deg=90.0)
    tag_focal_35mm(tmp_path / "photos", truth["fl_x"], 320)
    settings = default_settings()
    frames = video.extract_frames(
        tmp_path / "photos", tmp_path / "images", tmp_path / "frames.json", settings["frames"], progress=False
    )
    prior = frames["summary"]["focal_prior_px"]
    report = sfm.run_sfm(
        tmp_path / "images",
        tmp_path / "colmap",
        tmp_path / "und",
        settings["sfm"],
        tmp_path / "frames.json",
        progress=False,
        threads=1,
    )
    assert report["registered"] == 8
    assert report["focal_prior"]["px"] == prior and "EXIF" in report["focal_prior"]["why"]
    db = pycolmap.Database.open(tmp_path / "colmap" / "database.db")
    try:
        (camera,) = db.read_all_cameras()
    finally:
        db.close()
    assert camera.has_prior_focal_length and camera.mean_focal_length() == pytest.approx(prior)


def test_missing_frames_folder_is_a_clear_error(tmp_path, subprocess_env):
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "sfm",
        "--images",
        str(tmp_path / "images"),
        "--out",
        str(tmp_path / "colmap"),
        "--undistorted",
        str(tmp_path / "und"),
    ]
    done = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.startswith("error: [sfm] frame folder") and "run extract_frames first" in done.stderr
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- the Snakemake rules

REPO = Path(__file__).resolve().parent.parent
CAPTURE_SNAKEFILE = f"""
import os
from snakemake.utils import validate
configfile: {str(REPO / "workflow" / "config.yaml")!r}
validate(config, {str(REPO / "workflow" / "schemas" / "config.schema.yaml")!r})
wildcard_constraints:
    scene=r"[A-Za-z0-9_-]+",
include: {str(REPO / "workflow" / "rules" / "common.smk")!r}
include: {str(REPO / "workflow" / "rules" / "lego.smk")!r}
include: {str(REPO / "workflow" / "rules" / "capture.smk")!r}
"""


def run_snakemake(work: Path, env: dict, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "snakemake", "-s", str(work / "Snakefile"), "-d", str(work), "--cores", "2", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_capture_rules_run_a_video_scene_end_to_end_and_leave_lego_to_its_rule(tmp_path, subprocess_env):
    """The capture rules alone (capture.smk with the lead's common.smk and lego.smk): a real
    run from data/<scene>/VIDEO.MOV to the transforms, logs and benchmarks included."""
    (tmp_path / "Snakefile").write_text(CAPTURE_SNAKEFILE)
    (tmp_path / "data" / "clip").mkdir(parents=True)
    write_orbit_video(tmp_path / "data" / "clip" / "VIDEO.MOV", 30, 400, 224, arc_deg=120.0)
    (tmp_path / "data" / "shots" / "photos").mkdir(parents=True)
    overrides = tmp_path / "overrides.yaml"
    overrides.write_text("frames: {min_frames: 10}\nsfm: {threads: 1}\nscenes: {clip: {transforms: {test_every: 4}}}\n")

    dry = run_snakemake(
        tmp_path, subprocess_env, "-n", "data/lego/transforms_train.json", "data/shots/transforms_train.json"
    )
    assert dry.returncode == 0, dry.stdout + dry.stderr
    planned = dry.stdout + dry.stderr
    assert "rule prepare_lego:" in planned and "data/shots/photos" in planned
    assert planned.count("rule to_transforms:") == 1  # shots only: Lego keeps its own rule

    done = run_snakemake(tmp_path, subprocess_env, "--configfile=" + str(overrides), "data/clip/transforms_train.json")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    scene = tmp_path / "data" / "clip"
    assert {
        "images",
        "frames.json",
        "colmap",
        "images_undistorted",
        "transforms_train.json",
        "transforms_val.json",
        "transforms_test.json",
    } <= {p.name for p in scene.iterdir()}
    test = json.loads((scene / "transforms_test.json").read_text())
    assert len(test["frames"]) == len(range(0, test["source"]["registered"], 4))  # the scene override applied
    assert len(load_split(scene, "train")) > 10
    for rule in ("extract_frames", "sfm", "to_transforms"):
        assert (tmp_path / "results" / "logs" / "clip" / f"{rule}.log").stat().st_size > 0
        assert (tmp_path / "results" / "benchmarks" / "clip" / f"{rule}.tsv").exists()
    assert "[sfm] registered" in (tmp_path / "results" / "logs" / "clip" / "sfm.log").read_text()
    # sfm.threads: 1 became the job's threads, COLMAP's, and a repeatable run.
    report = json.loads((scene / "colmap" / "sfm.json").read_text())
    assert report["threads"] == 1 and report["repeatable"] is True
    # Changing only the transforms settings reruns only to_transforms.
    overrides.write_text(overrides.read_text() + "transforms: {radius: 3.0}\n")
    again = run_snakemake(
        tmp_path, subprocess_env, "-n", "--configfile=" + str(overrides), "data/clip/transforms_train.json"
    )
    planned = again.stdout + again.stderr
    assert "rule to_transforms:" in planned and "rule sfm:" not in planned and "rule extract_frames:" not in planned


# ----------------------------------------------------------------------------- a real capture


@pytest.mark.slow
def test_every_kitchen_photo_registers_with_the_defaults(kitchen_photos, tmp_path):
    """The real kitchen capture (25 photos of a bulldozer on a table): stock COLMAP settings
    register every photo, so must the defaults. Before good_ratio's auto (0.95 for all), the
    ladder stopped at 24/25 after attempt 3; attempt 4 (more SIFT features) registers the 25th."""
    settings = default_settings()
    frames = video.extract_frames(
        kitchen_photos, tmp_path / "images", tmp_path / "frames.json", settings["frames"], progress=False
    )
    assert frames["summary"]["kept"] == 25
    report = sfm.run_sfm(
        tmp_path / "images",
        tmp_path / "colmap",
        tmp_path / "undistorted",
        settings["sfm"],
        tmp_path / "frames.json",
        progress=False,
    )
    assert report["registered"] == report["total"] == 25, [a["summary"] for a in report["attempts"]]
    assert report["auto"]["good_ratio"]["value"] == 1.0
    assert report["mean_reprojection_error_px"] < 1.0
