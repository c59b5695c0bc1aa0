"""Same inputs and settings, same outputs: frames bit for bit, COLMAP poses to 1e-6, trained
weights bit for bit (CPU, same seed and thread count)."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
import torch
from capture_fixtures import default_settings, write_orbit_photos

from pipeline import sfm, video
from pipeline.checkpoint import load_state
from pipeline.evaluate import evaluate
from pipeline.train import train
from tests.conftest import TINY_TENSORF

MODELS = {"nerf": [], "tensorf": TINY_TENSORF}


def poses(model_dir) -> dict[str, np.ndarray]:
    rec = pycolmap.Reconstruction(str(model_dir))
    return {img.name: np.asarray(img.cam_from_world().matrix()) for img in rec.images.values() if img.has_pose}


@pytest.mark.slow
def test_sfm_with_one_thread_gives_identical_poses(tmp_path):
    write_orbit_photos(tmp_path / "photos", 16, 320, 180, arc_deg=150.0, seed=3)
    settings = default_settings()
    video.extract_frames(
        tmp_path / "photos",
        tmp_path / "images",
        tmp_path / "frames.json",
        {**settings["frames"], "min_frames": 5},
        progress=False,
    )
    runs = []
    for name in ("a", "b"):
        sfm.run_sfm(
            tmp_path / "images",
            tmp_path / name,
            tmp_path / f"und_{name}",
            settings["sfm"],
            tmp_path / "frames.json",
            progress=False,
            threads=1,
        )
        runs.append(poses(tmp_path / name / "sparse" / "0"))
    assert runs[0].keys() == runs[1].keys() and len(runs[0]) >= 15
    worst = max(np.abs(runs[0][k] - runs[1][k]).max() for k in runs[0])
    assert worst <= 1e-6, worst


@pytest.mark.parametrize("model", MODELS)
def test_the_same_seed_and_thread_count_give_bit_identical_weights_and_psnr(
    synthetic_dataset, tmp_path, tiny_settings, model
):
    # 40 steps: past the fast model's first growth and mask rebuilds (TINY_TENSORF's schedule).
    settings = tiny_settings(*MODELS[model], "train.iterations=40")
    states, psnrs = [], []
    for run in ("a", "b"):
        train(synthetic_dataset, tmp_path / run, settings, progress=False)
        states.append(load_state(tmp_path / run / "model.pt"))
        psnrs.append(
            evaluate(tmp_path / run / "model.pt", synthetic_dataset, tmp_path / f"e{run}", settings, progress=False)[
                "psnr"
            ]
        )
    a, b = (s["model"] for s in states)
    assert a.keys() == b.keys()
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    assert abs(psnrs[0] - psnrs[1]) <= 0.01, psnrs

    # What else decides the last bits is recorded with the weights and in run.json.
    assert states[0]["runtime"]["threads"] == torch.get_num_threads()
    run = json.loads((tmp_path / "ea" / "run.json").read_text())
    for key in ("threads", "device", "torch", "cuda", "cudnn", "cpu_capability"):
        assert key in run["train_runtime"] and key in run["evaluate_runtime"]
    assert run["train_runtime"]["threads"] == torch.get_num_threads() and run["train_runtime"]["device"] == "cpu"

    # ... and the seed matters: another one trains other weights.
    train(
        synthetic_dataset,
        tmp_path / "c",
        tiny_settings(*MODELS[model], "train.iterations=40", "seed=1"),
        progress=False,
    )
    c = load_state(tmp_path / "c" / "model.pt")["model"]
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].shape == c[k].shape)
