"""The real Snakemake workflow on a tiny Lego subset: outputs, learning, and per-stage reruns."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.config import deep_merge, load_defaults, scene_config
from pipeline.evaluate import evaluate
from pipeline.train import train
from tests.conftest import REPO

pytestmark = pytest.mark.slow


def snakemake(workdir: Path, env: dict, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = ["snakemake", "-s", str(REPO / "Snakefile"), "-d", str(workdir), "--cores", "2",
           "--configfile=" + str(REPO / ".test" / "config.yaml"), *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def jobs_planned(proc: subprocess.CompletedProcess) -> set[str]:
    """Rule names of the jobs a dry run lists (each job is printed as `rule NAME:`)."""
    return set(re.findall(r"^(?:local)?rule (\w+):", proc.stdout + proc.stderr, flags=re.M))


@pytest.fixture(scope="module")
def lego_run(lego_dir, tmp_path_factory):
    from tests.conftest import make_lego_subset
    env = dict(os.environ, PATH=str(Path(sys.executable).parent) + os.pathsep + os.environ["PATH"])
    src = make_lego_subset(lego_dir, tmp_path_factory.mktemp("src"), {"train": 30, "val": 2, "test": 4})
    work = tmp_path_factory.mktemp("work")
    snakemake(work, env, "results/lego", "--config", f"lego_source={src}")
    return work, src, env


def test_lego_end_to_end_outputs(lego_run):
    work, _, _ = lego_run
    res = work / "results" / "lego"
    metrics = json.loads((res / "metrics.json").read_text())
    for key in ("psnr", "ssim", "num_views", "views", "per_view", "train_seconds", "iterations"):
        assert key in metrics
    assert metrics["num_views"] == 4 and metrics["iterations"] == 300
    assert metrics["image_size"] == [50, 50]
    assert all(v["psnr"] == v["psnr"] and abs(v["psnr"]) < 100 for v in metrics["per_view"])  # finite
    assert sorted(p.name for p in (res / "renders").iterdir()) == sorted(f"{v}.png" for v in metrics["views"])
    assert (res / "video.mp4").stat().st_size > 0 and (res / "train_log.csv").exists()
    for rule in ("prepare_lego", "train", "evaluate"):
        assert (work / "results" / "benchmarks" / "lego" / f"{rule}.tsv").exists()
        assert (work / "results" / "logs" / "lego" / f"{rule}.log").exists()


def test_training_beats_the_untrained_model_by_3_db(lego_run, tmp_path):
    work, _, _ = lego_run
    trained = json.loads((work / "results" / "lego" / "metrics.json").read_text())["psnr"]
    config = deep_merge(load_defaults(), yaml.safe_load((REPO / ".test" / "config.yaml").read_text()))
    settings = scene_config(deep_merge(config, {"train": {"iterations": 0}}), "lego")
    train(work / "data" / "lego", tmp_path / "untrained", settings, progress=False)
    untrained = evaluate(tmp_path / "untrained" / "model.pt", work / "data" / "lego", tmp_path / "res",
                         deep_merge(settings, {"evaluate": {"video_frames": 0}}), progress=False)["psnr"]
    assert trained >= untrained + 3.0, (trained, untrained)


def test_forcerun_evaluate_rerenders_without_retraining(lego_run):
    work, src, env = lego_run
    assert jobs_planned(snakemake(work, env, "results/lego", "-n", "--config", f"lego_source={src}")) == set()
    plan = snakemake(work, env, "results/lego", "-n", "--forcerun", "evaluate", "--config", f"lego_source={src}")
    assert jobs_planned(plan) == {"evaluate"}


def test_a_training_parameter_retrains_without_preparing_data_again(lego_run):
    work, src, env = lego_run
    plan = snakemake(work, env, "results/lego", "-n", "--config", f"lego_source={src}",
                     "train={'iterations': 301}")
    assert jobs_planned(plan) == {"train", "evaluate"}
    plan = snakemake(work, env, "results/lego", "-n", "--config", f"lego_source={src}",
                     "evaluate={'every': 2}")
    assert jobs_planned(plan) == {"evaluate"}


def test_unknown_config_key_fails_before_any_job(lego_run):
    work, src, env = lego_run
    proc = snakemake(work, env, "results/lego", "-n", "--config", "no_such_key=1", check=False)
    assert proc.returncode != 0 and "no_such_key" in proc.stdout + proc.stderr
    proc = snakemake(work, env, "results/lego", "-n", "--config", "train={'batch_rays': 0}", check=False)
    assert proc.returncode != 0 and "batch_rays" in proc.stdout + proc.stderr
    # A key given twice in a config file would silently lose its first block: refused, by line.
    twice = work / "twice.yaml"
    twice.write_text("train:\n  iterations: 5\nevaluate:\n  every: 2\ntrain:\n  batch_rays: 64\n")
    proc = snakemake(work, env, "results/lego", "-n", "--configfile", str(twice), check=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "'train' appears twice" in out and "line 1" in out and "twice.yaml" in out
