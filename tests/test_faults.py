"""Faults and hostile input: what a killed, poisoned or misdirected run does (issue: nothing lost,
nothing let in)."""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipeline import PipelineError
from pipeline.checkpoint import load_state
from pipeline.train import train
from tests.conftest import REPO, TINY, TINY_TENSORF

# Both models: the classic MLP, and the fast grids whose shapes and mask change while training.
MODELS = {"nerf": [], "tensorf": TINY_TENSORF}


def read_log(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def poison_at(step_to_poison: int):
    """An ``on_log`` hook that sets every weight to NaN after step ``step_to_poison``."""

    def hook(step, seconds, model):
        if step == step_to_poison:
            with torch.no_grad():
                for p in model.parameters():
                    p.fill_(float("nan"))

    return hook


@pytest.mark.parametrize(
    "poisoned, guard",
    [
        (12, r"the loss became nan at iteration 13"),  # caught by the next step's loss
        (15, r"weights .* became NaN or infinite by iteration 15"),  # caught before checkpoint 15 is saved
    ],
    ids=["by-the-loss", "before-a-checkpoint"],
)
def test_nan_weights_stop_training_naming_the_iteration_and_are_never_saved(
    synthetic_dataset, tmp_path, tiny_settings, poisoned, guard
):
    settings = tiny_settings("train.iterations=40", "train.checkpoint_every=5", "train.log_every=1")
    with pytest.raises(PipelineError, match=guard) as err:
        train(synthetic_dataset, tmp_path / "run", settings, progress=False, on_log=poison_at(poisoned))
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    assert re.search(rf"last good checkpoint: {re.escape(str(ckpt))} \(iteration 10\)", str(err.value), re.I)
    state = load_state(ckpt)  # the checkpoints of steps 5 and 10 were saved; nothing after the poison
    assert state["step"] == 10
    assert all(torch.isfinite(t).all() for t in state["model"].values())
    assert not (tmp_path / "run" / "model.pt").exists()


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


@pytest.mark.parametrize("model", MODELS)
def test_a_resumed_run_ends_bit_identical_to_an_uninterrupted_one(
    synthetic_dataset, tmp_path, tiny_settings, capsys, model
):
    # A run that wrongly restarted from step 0 would also end at step 60 with the same weights (CPU
    # training is deterministic), so the test checks that it resumed, and where from.
    settings = tiny_settings(*MODELS[model], "train.iterations=60", "train.checkpoint_every=20", "train.log_every=20")
    assert train(synthetic_dataset, tmp_path / "straight", settings, progress=False)["resumed_from"] is None

    def crash(step, seconds, model):
        if step == 40:  # after checkpoint 20 was saved, before checkpoint 40 is
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(synthetic_dataset, tmp_path / "resumed", settings, progress=False, on_log=crash)
    ckpt_path = tmp_path / "resumed" / "checkpoints" / "last.pt"
    ckpt = load_state(ckpt_path)
    assert ckpt["step"] == 20 and ckpt["runtime"]["threads"] == torch.get_num_threads()
    capsys.readouterr()

    summary = train(synthetic_dataset, tmp_path / "resumed", settings, progress=False)
    assert summary["resumed_from"] == 20 and summary["iterations"] == 60
    assert f"resuming from {ckpt_path} at iteration 20" in capsys.readouterr().out
    rows = read_log(tmp_path / "resumed" / "train_log.csv")
    assert [int(r["iteration"]) for r in rows] == [20, 40, 60]  # one log, continued
    assert float(rows[0]["seconds"]) == ckpt["log"][0][1]  # row 20 is the first part's, not retrained

    a, b = load_state(tmp_path / "straight" / "model.pt"), load_state(tmp_path / "resumed" / "model.pt")
    assert b["step"] == 60 and b["resumed_from"] == 20 and a["resumed_from"] is None
    assert a["model_spec"] == b["model_spec"] and a["model"].keys() == b["model"].keys()
    differ = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not differ, f"resumed weights differ from the uninterrupted run's: {differ}"


def test_an_unwritable_results_folder_is_one_clear_error(synthetic_dataset, tmp_path, subprocess_env):
    blocker = tmp_path / "results"
    blocker.write_text("a file where the results folder should be")
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "train",
        "--data",
        str(synthetic_dataset),
        "--out",
        str(blocker / "train"),
        "--no-progress",
    ] + [a for s in TINY + ["train.iterations=2"] for a in ("--set", s)]
    proc = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "error: [train] cannot access" in proc.stderr and "Traceback" not in proc.stderr


def snakemake(workdir: Path, env: dict, *args: str) -> subprocess.CompletedProcess:
    """A real (not dry) Snakemake run of the project's workflow in ``workdir``."""
    return subprocess.run(
        ["snakemake", "-s", str(REPO / "Snakefile"), "-d", str(workdir), "-c1", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def pwned(workdir: Path) -> list[Path]:
    """Files an injected `touch PWNED` made (it runs in the working directory)."""
    return list(workdir.rglob("PWNED"))


# The first three would run `touch PWNED` if a shell saw them unquoted (after a `;` it would not:
# Snakemake's shell runs under `set -e` and the command before it fails). Rule train passes the
# scene unquoted, `--data data/{wildcards.scene}`, so only the wildcard pattern stands in the way
# (checked: with the pattern removed from a copy of the Snakefile, these three make PWNED).
@pytest.mark.slow
@pytest.mark.parametrize(
    "scene", ["$(touch PWNED)", "`touch PWNED`", "a|touch PWNED #", "a;touch PWNED;b", "a b", "../etc"]
)
def test_scene_names_outside_the_pattern_match_no_rule_and_run_nothing(tmp_path, subprocess_env, scene):
    if "PWNED" in scene:  # the input rule train needs, so that only the pattern keeps it from running
        (tmp_path / "data" / scene).mkdir(parents=True)
        (tmp_path / "data" / scene / "transforms_train.json").write_text("{}")
    proc = snakemake(tmp_path, subprocess_env, f"results/train/{scene}/model.pt")
    out = proc.stdout + proc.stderr
    assert not pwned(tmp_path)
    assert proc.returncode != 0
    assert "MissingRuleException" in out or "No rule to produce" in out, out[-2000:]


@pytest.mark.slow
def test_shell_arguments_from_the_config_are_quoted(tmp_path, subprocess_env):
    # lego_source reaches prepare_lego's shell command; unquoted, `touch PWNED` would run.
    source = "nowhere$(touch PWNED)"
    proc = snakemake(tmp_path, subprocess_env, "data/lego/transforms_train.json", "--config", f"lego_source={source}")
    log = (tmp_path / "results" / "logs" / "lego" / "prepare_lego.log").read_text()
    assert proc.returncode != 0
    assert not pwned(tmp_path)
    assert f"source {source} does not exist" in log  # the whole string arrived as one argument
