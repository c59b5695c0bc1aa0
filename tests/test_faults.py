"""Faults and hostile input: what a killed, poisoned or misdirected run does (issue: nothing lost,
nothing let in)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipeline import PipelineError
from pipeline.evaluate import evaluate
from pipeline.train import load_state, train
from tests.conftest import REPO, TINY


def test_a_diverging_loss_stops_training_naming_the_iteration_and_keeps_no_nan(
        synthetic_dataset, tmp_path, tiny_settings):
    # An absurd learning rate makes the weights overflow within a few steps.
    settings = tiny_settings("train.iterations=200", "train.checkpoint_every=1", "train.lr=1e30",
                             "train.lr_final=1e30")
    with pytest.raises(PipelineError, match=r"(became (nan|inf|-inf) at iteration \d+|NaN or infinite)") as err:
        train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    assert "last good checkpoint" in str(err.value).lower()
    assert not (tmp_path / "run" / "model.pt").exists()
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    if ckpt.exists():
        state = load_state(ckpt)
        assert all(torch.isfinite(t).all() for t in state["model"].values())
        assert str(state["step"]) in str(err.value)


class _Exploit:
    def __reduce__(self):
        return (os.system, (f"touch {_Exploit.marker}",))


def test_a_checkpoint_with_code_in_it_is_refused(tmp_path):
    _Exploit.marker = tmp_path / "pwned"
    evil = tmp_path / "model.pt"
    torch.save({"model_name": "nerf", "payload": _Exploit()}, evil)
    with pytest.raises(PipelineError, match="cannot load checkpoint"):
        load_state(evil)
    assert not _Exploit.marker.exists()


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(synthetic_dataset, tmp_path, tiny_settings):
    settings = tiny_settings("train.iterations=60", "train.checkpoint_every=20", "train.log_every=20")
    train(synthetic_dataset, tmp_path / "straight", settings, progress=False)

    def crash(step, seconds, model):
        if step == 40:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        train(synthetic_dataset, tmp_path / "resumed", settings, progress=False, on_log=crash)
    assert load_state(tmp_path / "resumed" / "checkpoints" / "last.pt")["step"] == 20
    train(synthetic_dataset, tmp_path / "resumed", settings, progress=False)
    a = evaluate(tmp_path / "straight" / "model.pt", synthetic_dataset, tmp_path / "ea", settings, progress=False)
    b = evaluate(tmp_path / "resumed" / "model.pt", synthetic_dataset, tmp_path / "eb", settings, progress=False)
    assert abs(a["psnr"] - b["psnr"]) <= 0.2
    assert load_state(tmp_path / "resumed" / "model.pt")["step"] == 60


def test_the_same_seed_reproduces_test_psnr(synthetic_dataset, tmp_path, tiny_settings):
    settings = tiny_settings("train.iterations=40")
    psnrs = []
    for run in ("a", "b"):
        train(synthetic_dataset, tmp_path / run, settings, progress=False)
        psnrs.append(evaluate(tmp_path / run / "model.pt", synthetic_dataset, tmp_path / f"e{run}", settings,
                              progress=False)["psnr"])
    assert abs(psnrs[0] - psnrs[1]) <= 0.05, psnrs
    other = tiny_settings("train.iterations=40", "seed=1")
    train(synthetic_dataset, tmp_path / "c", other, progress=False)
    assert not torch.equal(load_state(tmp_path / "a" / "model.pt")["model"]["field.layers.0.weight"],
                           load_state(tmp_path / "c" / "model.pt")["model"]["field.layers.0.weight"])


def test_an_unwritable_results_folder_is_one_clear_error(synthetic_dataset, tmp_path, subprocess_env):
    blocker = tmp_path / "results"
    blocker.write_text("a file where the results folder should be")
    cmd = [sys.executable, "-m", "pipeline", "train", "--data", str(synthetic_dataset),
           "--out", str(blocker / "train"), "--no-progress"] + [a for s in TINY + ["train.iterations=2"]
                                                               for a in ("--set", s)]
    proc = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "error: [train] cannot access" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("scene", ["a;touch x", "../etc", "a b", "$(id)"])
def test_scene_names_outside_the_pattern_match_no_rule(tmp_path, subprocess_env, scene):
    proc = subprocess.run(["snakemake", "-s", str(REPO / "Snakefile"), "-d", str(tmp_path), "-n",
                           f"results/{scene}"], env=subprocess_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "MissingRuleException" in proc.stdout + proc.stderr or "No rule to produce" in proc.stdout + proc.stderr
    assert not (tmp_path / "x").exists()
