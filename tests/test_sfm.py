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

from pipeline import PipelineError, sfm, synthetic, transforms, video
from pipeline.dataset import load_split
from capture_fixtures import default_settings, pose_accuracy, write_orbit_photos, write_orbit_video

VIDEO_W, VIDEO_H, MAX_SIDE = 640, 360, 576      # frames are written at 576×324: K scales by 0.9


# ----------------------------------------------------------------------------- fast unit tests

def test_choose_matcher_follows_the_input_kind():
    assert sfm.choose_matcher("auto", "video") == "sequential"
    assert sfm.choose_matcher("auto", "photos") == "exhaustive"
    assert sfm.choose_matcher("auto", None) == "exhaustive"
    assert sfm.choose_matcher("exhaustive", "video") == "exhaustive"


@pytest.mark.parametrize("features, pairs, contrast, sharp, expect", [
    ([3, 0, 5, 2], [0, 0, 0, 0], [1.0] * 4, [0.5] * 4, "nearly blank"),
    ([40, 60, 50, 30], [0, 1, 0, 0], [40.0] * 4, [5.0] * 4, "blurred"),
    ([40, 60, 50, 30], [0, 1, 0, 0], None, None, "too few features"),
    ([900, 800, 1000, 700], [0, 0, 0, 1], [40.0] * 4, [300.0] * 4, "too little overlap between frames:"),
    ([900, 800, 1000, 700], [0, 0, 1, 0], [40.0] * 4, [10.0] * 4, "overlap between frames or motion blur"),
    ([900, 800, 1000, 700], [3, 2, 3, 2], [40.0] * 4, [300.0] * 4, "too little parallax"),
])
def test_diagnosis_is_chosen_from_the_numbers(features, pairs, contrast, sharp, expect):
    what, todo = sfm.diagnose(len(features), 0, features, pairs, contrast, sharp)
    assert expect in what and todo


def test_undistortion_maps_are_the_identity_without_distortion_and_invert_it_with():
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 100.0, 64, 48)
    map_x, map_y, outside = sfm.undistortion_maps(cam)
    u, v = np.meshgrid(np.arange(64, dtype=np.float32), np.arange(48, dtype=np.float32))
    np.testing.assert_allclose(map_x, u, atol=1e-4)
    np.testing.assert_allclose(map_y, v, atol=1e-4)
    assert outside == 0.0
    cam.params = [100.0, 100.0, 32.0, 24.0, -0.2, 0.05, 0.001, 0.0]
    map_x, map_y, outside = sfm.undistortion_maps(cam)
    # The pinhole pixel (50, 40) reads from where the distorted camera sees the same ray.
    ray = np.array([[(50.5 - 32.0) / 100.0, (40.5 - 24.0) / 100.0, 1.0]])
    src = cam.img_from_cam(ray)[0] - 0.5
    assert (map_x[40, 50], map_y[40, 50]) == pytest.approx(tuple(src), abs=1e-3)
    assert outside == 0.0                          # barrel distortion: the pinhole view stays inside


# ----------------------------------------------------------------------------- the full video path

@pytest.fixture(scope="module")
def video_path_run(tmp_path_factory):
    """synthetic mp4 -> extract_frames -> sfm -> to_transforms, with default settings but a
    40-frame target and 576 px frames (so the test fits in seconds)."""
    root = tmp_path_factory.mktemp("capture")
    truth = write_orbit_video(root / "video.mp4", 48, VIDEO_W, VIDEO_H)
    settings = default_settings()
    frames = video.extract_frames(root / "video.mp4", root / "images", root / "frames.json",
                                  {**settings["frames"], "target": 40, "max_side": MAX_SIDE}, progress=False)
    # One thread: COLMAP's multi-threaded bundle adjustment is not repeatable run to run (the
    # pixel error below ranged 0.40-1.03 px over four runs with two); one thread is.
    report = sfm.run_sfm(root / "images", root / "colmap", root / "images_undistorted", settings["sfm"],
                         root / "frames.json", progress=False, threads=1)
    out = transforms.colmap_to_transforms(root / "colmap", root / "images_undistorted", root,
                                          settings["transforms"])
    accuracy = pose_accuracy(root, root / "frames.json", truth, MAX_SIDE / VIDEO_W)
    print("\nvideo path accuracy:", json.dumps({"registered": f"{report['registered']}/{report['total']}",
                                                **accuracy, "timings_s": report["timings_s"]}))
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
    per_image = {e["name"]: e for e in on_disk["images"]}
    assert len(per_image) == 40 and all(e["features"] > 300 for e in per_image.values())
    assert all(e["reprojection_error_px"] < 1.5 for e in per_image.values() if e["registered"])
    assert on_disk["camera"]["model"] == "OPENCV" and on_disk["undistorted_camera"]["camera_model"] == "PINHOLE"
    undistorted = sorted(p.name for p in (root / "images_undistorted").iterdir())
    assert undistorted == sorted(n for n, e in per_image.items() if e["registered"])
    # No temporaries left beside the outputs.
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_video_path_dataset_loads_in_the_training_loader(video_path_run):
    root, out = video_path_run["root"], video_path_run["out"]
    train = load_split(root, "train")
    test = load_split(root, "test")
    n = video_path_run["sfm"]["registered"]
    assert len(train) + len(test) == n and len(test) == len(range(0, n, 8))
    assert train.images.shape[1:] == (324, 576, 3) and float(train.images.max()) <= 1.0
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


# ----------------------------------------------------------------------------- failures and partial results

@pytest.mark.slow
def test_blank_video_fails_with_the_featureless_diagnosis(tmp_path):
    frames = [np.full((90, 160, 3), 128, np.uint8) for _ in range(24)]
    synthetic.write_video(frames, tmp_path / "video.mp4", 160, 90)
    settings = default_settings()
    video.extract_frames(tmp_path / "video.mp4", tmp_path / "images", tmp_path / "frames.json",
                         settings["frames"], progress=False)
    with pytest.raises(PipelineError) as err:
        sfm.run_sfm(tmp_path / "images", tmp_path / "colmap", tmp_path / "und", settings["sfm"],
                    tmp_path / "frames.json", progress=False)
    message = str(err.value)
    assert message.startswith("[sfm] COLMAP registered 0 of the 24 frames in ")
    assert str(tmp_path / "images") in message
    assert "too few features: the frames are nearly blank" in message and "textured subject" in message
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
    video.extract_frames(root / "photos", root / "images", root / "frames.json",
                         {**settings["frames"], "min_frames": 5}, progress=False)
    report = sfm.run_sfm(root / "images", root / "colmap", root / "und", settings["sfm"], root / "frames.json",
                         progress=False, threads=1)  # repeatable: which small model comes back varies with threads
    return root, report


@pytest.mark.slow
def test_several_models_keep_the_largest(two_scene_run):
    root, report = two_scene_run
    assert report["matching"]["method"] == "exhaustive"            # photos: order means nothing
    assert len(report["models"]) >= 2 and report["models"][0] == 20 and report["registered"] == 20
    rec = pycolmap.Reconstruction(str(root / "colmap" / "sparse" / "0"))
    assert sorted(im.name for im in rec.images.values() if im.has_pose) == [f"A_{i:03d}.png" for i in range(20)]


@pytest.mark.slow
def test_global_mapper_also_keeps_the_largest_model(two_scene_run, tmp_path):
    root, _ = two_scene_run
    report = sfm.run_sfm(root / "images", tmp_path / "colmap", tmp_path / "und",
                         {**default_settings()["sfm"], "mapper": "global"}, root / "frames.json", progress=False)
    assert "mapping (global)" in report["timings_s"]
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
    assert all(e["status"] == "not registered: matched, but in a smaller separate model"
               for e in on_disk["images"] if not e["registered"])
    assert sorted(p.name for p in (root / "und").iterdir()) == [f"A_{i:03d}.png" for i in range(20)]
    # Photo names survive into the dataset; the dropped ones are listed there too.
    out = transforms.colmap_to_transforms(root / "colmap", root / "und", tmp_path, default_settings()["transforms"])
    names = sorted(Path(f["file_path"]).name for s in ("train", "test") for f in out[s]["frames"])
    assert names == [f"A_{i:03d}.png" for i in range(20)] and out["train"]["source"]["dropped"] == dropped
    # Stricter than the registered fraction: the same input fails, naming the numbers.
    strict = {**default_settings()["sfm"], "min_registered_ratio": 0.9}
    # (Which smaller models the rerun finds varies with COLMAP's thread timing: the 12 B photos
    # come back as a second model in some runs and not in others, so only the largest is named.)
    with pytest.raises(PipelineError, match=r"\[sfm\] COLMAP registered 20 of the 32 frames .*models \[20"):
        sfm.run_sfm(root / "images", tmp_path / "colmap", tmp_path / "und", strict, root / "frames.json",
                    progress=False)
    assert not (tmp_path / "colmap").exists()


def test_missing_frames_folder_is_a_clear_error(tmp_path, subprocess_env):
    cmd = [sys.executable, "-m", "pipeline", "sfm", "--images", str(tmp_path / "images"),
           "--out", str(tmp_path / "colmap"), "--undistorted", str(tmp_path / "und")]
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
    overrides.write_text("frames: {min_frames: 10}\nscenes: {clip: {transforms: {test_every: 4}}}\n")

    dry = run_snakemake(tmp_path, subprocess_env, "-n", "data/lego/transforms_train.json",
                        "data/shots/transforms_train.json")
    assert dry.returncode == 0, dry.stdout + dry.stderr
    planned = dry.stdout + dry.stderr
    assert "rule prepare_lego:" in planned and "data/shots/photos" in planned
    assert planned.count("rule to_transforms:") == 1             # shots only: Lego keeps its own rule

    done = run_snakemake(tmp_path, subprocess_env, "--configfile=" + str(overrides), "data/clip/transforms_train.json")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    scene = tmp_path / "data" / "clip"
    assert {"images", "frames.json", "colmap", "images_undistorted", "transforms_train.json",
            "transforms_val.json", "transforms_test.json"} <= {p.name for p in scene.iterdir()}
    test = json.loads((scene / "transforms_test.json").read_text())
    assert len(test["frames"]) == len(range(0, test["source"]["registered"], 4))   # the scene override applied
    assert len(load_split(scene, "train")) > 10
    for rule in ("extract_frames", "sfm", "to_transforms"):
        assert (tmp_path / "results" / "logs" / "clip" / f"{rule}.log").stat().st_size > 0
        assert (tmp_path / "results" / "benchmarks" / "clip" / f"{rule}.tsv").exists()
    assert "[sfm] registered" in (tmp_path / "results" / "logs" / "clip" / "sfm.log").read_text()
    # Changing only the transforms settings reruns only to_transforms.
    overrides.write_text(overrides.read_text() + "transforms: {radius: 3.0}\n")
    again = run_snakemake(tmp_path, subprocess_env, "-n", "--configfile=" + str(overrides),
                          "data/clip/transforms_train.json")
    planned = again.stdout + again.stderr
    assert "rule to_transforms:" in planned and "rule sfm:" not in planned and "rule extract_frames:" not in planned
