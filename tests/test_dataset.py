import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from pipeline import PipelineError
from pipeline.dataset import load_split


def test_loads_lego_with_its_focal_and_white_background(lego_subset):
    split = load_split(lego_subset, "train")
    assert split.images.shape == (20, 400, 400, 3)
    assert abs(split.K[0, 0, 0].item() - 555.555) < 0.05 and split.K[0, 0, 2].item() == 200
    assert (split.near, split.far) == (2.0, 6.0)
    # the corners are background: RGBA composited onto white
    assert torch.allclose(split.images[:, 0, 0], torch.ones(20, 3))
    black = load_split(lego_subset, "train", background="black")
    assert torch.allclose(black.images[:, 0, 0], torch.zeros(20, 3))


def test_downscale_uses_area_means_and_scales_intrinsics(synthetic_dataset):
    full = load_split(synthetic_dataset, "train")
    half = load_split(synthetic_dataset, "train", downscale=2)
    assert half.images.shape[1:3] == (8, 8)
    assert torch.allclose(half.images[0, 0, 0], full.images[0, :2, :2].reshape(-1, 3).mean(0), atol=1e-5)
    assert torch.allclose(half.K[:, :2], full.K[:, :2] / 2)


def test_reads_the_nerfstudio_intrinsics_form(tmp_path):
    (tmp_path / "images").mkdir()
    iio.imwrite(tmp_path / "images" / "a.jpg", np.full((20, 30, 3), 128, np.uint8))
    meta = {
        "fl_x": 40.0,
        "fl_y": 42.0,
        "cx": 14.0,
        "cy": 9.0,
        "w": 30,
        "h": 20,
        "near": 0.5,
        "far": 3.0,
        "aabb": [[-1, -1, -1], [1, 1, 1]],
        "frames": [{"file_path": "images/a.jpg", "transform_matrix": np.eye(4).tolist()}],
    }
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    split = load_split(tmp_path, "train")
    assert torch.allclose(split.K[0], torch.tensor([[40.0, 0, 14], [0, 42, 9], [0, 0, 1]]))
    assert (split.near, split.far) == (0.5, 3.0)
    assert split.images.shape == (1, 20, 30, 3)


def _write(root, frames, **extra):
    (root / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": frames, **extra}))


@pytest.mark.parametrize(
    "case, message",
    [
        ("outside", "outside the dataset folder"),
        ("missing", "not found"),
        ("nonrigid", "not a rigid"),
        ("nonfinite", "finite 4×4"),
        ("mixed", "must share one size"),
    ],
)
def test_bad_datasets_fail_naming_file_and_frame(tmp_path, case, message):
    root = tmp_path / "ds"
    (root / "train").mkdir(parents=True)
    iio.imwrite(root / "train" / "a.png", np.zeros((8, 8, 3), np.uint8))
    iio.imwrite(root / "train" / "b.png", np.zeros((8, 6 if case == "mixed" else 8, 3), np.uint8))
    iio.imwrite(tmp_path / "secret.png", np.zeros((8, 8, 3), np.uint8))
    pose = np.eye(4).tolist()
    second = {"file_path": "train/b", "transform_matrix": pose}
    if case == "outside":
        second["file_path"] = "../secret.png"
    elif case == "missing":
        second["file_path"] = "train/nope"
    elif case == "nonrigid":
        second["transform_matrix"] = (np.eye(4) * 2).tolist()
    elif case == "nonfinite":
        second["transform_matrix"] = [[float("nan")] * 4] * 4
    _write(root, [{"file_path": "train/a", "transform_matrix": pose}, second])
    with pytest.raises(PipelineError, match=message) as err:
        load_split(root, "train")
    assert "transforms_train.json" in str(err.value) and "frame 1" in str(err.value)


def test_missing_or_malformed_json_is_a_clear_error(tmp_path):
    with pytest.raises(PipelineError, match="does not exist"):
        load_split(tmp_path, "train")
    (tmp_path / "transforms_train.json").write_text("{not json")
    with pytest.raises(PipelineError, match="not valid JSON"):
        load_split(tmp_path, "train")


def test_float_images_load_as_is_and_nan_pixels_are_refused(tmp_path):
    img = np.full((4, 4, 3), 0.25, np.float32)
    iio.imwrite(tmp_path / "a.tiff", img)
    img[1, 2, 0] = np.nan
    iio.imwrite(tmp_path / "b.tiff", img)
    _write(tmp_path, [{"file_path": "a.tiff", "transform_matrix": np.eye(4).tolist()}])
    assert torch.allclose(load_split(tmp_path, "train").images, torch.full((1, 4, 4, 3), 0.25))
    _write(tmp_path, [{"file_path": "b.tiff", "transform_matrix": np.eye(4).tolist()}])
    with pytest.raises(PipelineError, match="NaN"):
        load_split(tmp_path, "train")
