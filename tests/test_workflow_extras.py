"""What Snakemake users expect of the workflow: every rule logged, benchmarked, sized for a
cluster and tied to a conda environment; profiles for local and SLURM runs; `--report`; and a
nerfstudio / instant-ngp transforms.json taken as a ready dataset. Real Snakemake throughout."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO
from tests.test_interop import write_capture

SLURM_PROFILE = REPO / "workflow" / "profiles" / "slurm"
DEFAULT_PROFILE = REPO / "workflow" / "profiles" / "default"
GPU_RULES = {"train", "evaluate", "render_video", "ablation_train", "ablation_evaluate", "fit_image"}
TINY_CONFIG = {
    "downscale": 1,
    "background": "black",
    "model": "nerf",
    "nerf": {"depth": 3, "width": 32, "skip": 2, "pe_freqs": 4},
    "train": {"iterations": 4, "batch_rays": 256, "samples": 16, "log_every": 2},
    "evaluate": {"every": 1, "samples": 16, "video_frames": 2, "video_fps": 2},
}


def snakemake(workdir: Path, env: dict, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(workdir), *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def planned_jobs(proc: subprocess.CompletedProcess) -> list[dict]:
    """The jobs of a dry run: rule, input, threads and resources as Snakemake prints them."""
    jobs = []
    for line in (proc.stdout + proc.stderr).splitlines():
        if m := re.match(r"^(?:local)?rule (\w+):", line):
            jobs.append({"rule": m.group(1), "threads": 1, "resources": {}, "input": ""})
        elif jobs and (m := re.match(r"^\s+(input|threads|resources): (.*)$", line)):
            key, value = m.groups()
            if key == "resources":
                jobs[-1]["resources"] = dict(kv.split("=", 1) for kv in value.split(", "))
            elif key == "threads":
                jobs[-1]["threads"] = int(value)
            else:
                jobs[-1]["input"] = value
    return jobs


def workflow_rules(workdir: Path) -> dict:
    """Snakemake's own Rule objects of the workflow (loaded through its API, nothing run)."""
    from snakemake.api import SnakemakeApi
    from snakemake.settings.types import (
        ConfigSettings,
        OutputSettings,
        ResourceSettings,
        StorageSettings,
    )

    with SnakemakeApi(OutputSettings()) as api:
        wf = api.workflow(
            resource_settings=ResourceSettings(),
            config_settings=ConfigSettings(),
            storage_settings=StorageSettings(),
            snakefile=REPO / "Snakefile",
            workdir=workdir,
        )
        return {r.name: r for r in wf._workflow.rules if r.name != "all"}


def rule_blocks() -> dict[str, str]:
    """The source text of each rule in workflow/rules/*.smk."""
    blocks = {}
    for smk in sorted((REPO / "workflow" / "rules").glob("*.smk")):
        parts = re.split(r"^rule (\w+):\n", smk.read_text(), flags=re.M)
        blocks.update(dict(zip(parts[1::2], parts[2::2])))
    return blocks


def test_every_rule_has_log_benchmark_threads_resources_and_the_conda_env(tmp_path):
    rules = workflow_rules(tmp_path)
    blocks = rule_blocks()
    assert set(rules) == set(blocks)
    env = (REPO / "workflow" / "envs" / "pipeline.yaml").resolve()
    for name, rule in rules.items():
        assert rule.log and rule.benchmark, f"rule {name} lacks log: or benchmark:"
        # a number, or a function of the scene's settings (sfm: sfm.threads)
        assert re.search(r"^    threads: (\d+|lambda w: .+)$", blocks[name], flags=re.M), (
            f"rule {name} declares no threads"
        )
        for key in ("mem_mb", "runtime"):
            assert rule.resources.get(key) is not None, f"rule {name} declares no {key}"
        assert (Path(rule.snakefile).parent / rule.conda_env).resolve() == env, name


def test_the_conda_env_installs_what_pip_install_does():
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    env = yaml.safe_load((REPO / "workflow" / "envs" / "pipeline.yaml").read_text())
    pip = next(d["pip"] for d in env["dependencies"] if isinstance(d, dict))
    assert [p.replace(" ", "") for p in pip] == [p.replace(" ", "") for p in project]
    assert "python=3.11" in env["dependencies"]


@pytest.mark.slow
def test_slurm_profile_dry_run_requests_threads_memory_time_and_gpus(tmp_path, subprocess_env):
    """The SLURM profile, with snakemake-executor-plugin-slurm installed: a dry run builds the
    DAG without sbatch/sinfo (none here) and shows what each job would be submitted with. A dry
    run caps threads at --cores (1 when not given); a real cluster run does not, hence --cores 64."""
    pytest.importorskip("snakemake_executor_plugin_slurm")
    profile = yaml.safe_load((SLURM_PROFILE / "config.yaml").read_text())
    assert profile["executor"] == "slurm"
    (tmp_path / "data" / "clip").mkdir(parents=True)
    (tmp_path / "data" / "clip" / "video.mp4").write_bytes(b"")
    proc = snakemake(
        tmp_path,
        subprocess_env,
        "--profile",
        str(SLURM_PROFILE),
        "-n",
        "--cores",
        "64",
        "results/clip",
        "results/demo",
        "results/lego",
        "results/image2d/astronaut",
        "results/ablation/lego",
        "results/export/lego",
    )
    assert f"Using profile {SLURM_PROFILE}" in proc.stdout + proc.stderr
    jobs = planned_jobs(proc)
    rules = workflow_rules(tmp_path)
    assert {j["rule"] for j in jobs} == set(rules)
    for job in jobs:
        rule, res = rules[job["rule"]], job["resources"]
        assert int(res["mem_mb"]) == rule.resources["mem_mb"] and int(res["runtime"]) == rule.resources["runtime"]
        cores = rule.resources["_cores"]
        assert job["threads"] == cores if isinstance(cores, int) else 1 <= job["threads"] <= 64, job
        assert res.get("gpu") == ("1" if job["rule"] in GPU_RULES else None), job
    train = next(j for j in jobs if j["rule"] == "train")
    assert train["threads"] == 2 and train["resources"]["mem_mb"] == "4000"


@pytest.mark.slow
def test_default_profile_is_valid_and_prints_shell_commands(tmp_path, subprocess_env):
    proc = snakemake(tmp_path, subprocess_env, "--workflow-profile", str(DEFAULT_PROFILE), "-n", "results/lego")
    out = proc.stdout + proc.stderr
    assert f"Using workflow specific profile {DEFAULT_PROFILE}" in out
    assert "Shell command: python -m pipeline prepare_lego" in out  # printshellcmds
    assert yaml.safe_load((DEFAULT_PROFILE / "config.yaml").read_text())["cores"] == 2


@pytest.mark.slow
def test_a_nerfstudio_transforms_json_is_a_ready_dataset_end_to_end_with_report(tmp_path, subprocess_env):
    """data/<scene>/transforms.json (no split files): train and the result stages only, no capture stages;
    then `snakemake --report` packs the scene's report page with everything it links."""
    write_capture(tmp_path / "data" / "ns", count=10, w=32, h=24)
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY_CONFIG))
    dry = snakemake(tmp_path, subprocess_env, "-n", "--configfile=" + str(config), "results/ns")
    jobs = planned_jobs(dry)
    assert sorted(j["rule"] for j in jobs) == ["evaluate", "render_video", "scene_report", "train"]
    assert next(j for j in jobs if j["rule"] == "train")["input"] == "data/ns/transforms.json"

    snakemake(tmp_path, subprocess_env, "--cores", "2", "--configfile=" + str(config), "results/ns")
    res = tmp_path / "results" / "ns"
    metrics = json.loads((res / "metrics.json").read_text())
    assert metrics["views"] == ["frame_00001", "frame_00009"] and metrics["iterations"] == 4
    page = (res / "report.html").read_text()
    assert '<section id="stages">' in page and ">train<" in page  # train's benchmark
    assert not (tmp_path / "data" / "ns" / "transforms_train.json").exists()

    snakemake(tmp_path, subprocess_env, "--configfile=" + str(config), "results/ns", "--report", "report.zip")
    with zipfile.ZipFile(tmp_path / "report.zip") as z:
        names = z.namelist()
    assert any(n.endswith("/report.html") and "/data/raw/" in n for n in names)  # the scene's page ...
    assert any(n.endswith("/video.mp4") for n in names) and any("/renders/" in n for n in names)  # ... and its files
    assert "report/report.html" in names  # Snakemake's index
