"""The real Snakemake workflow on a tiny Lego subset: outputs, learning, and per-stage reruns."""

from __future__ import annotations

import csv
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
    cmd = [
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "-d",
        str(workdir),
        "--cores",
        "2",
        "--configfile=" + str(REPO / ".test" / "config.yaml"),
        *args,
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def jobs_planned(proc: subprocess.CompletedProcess) -> set[str]:
    """Rule names of the jobs a dry run lists (each job is printed as `rule NAME:`)."""
    return set(re.findall(r"^(?:local)?rule (\w+):", proc.stdout + proc.stderr, flags=re.M))


def job_field(proc: subprocess.CompletedProcess, rule: str, field: str) -> str:
    """A field of the one job of `rule` a dry run lists: `input`, or `shell` with -p."""
    out = proc.stdout + proc.stderr
    block = re.search(rf"^(?:local)?rule {rule}:\n(.*?)(?=^(?:local)?rule |\Z)", out, flags=re.M | re.S)
    assert block, f"no job of rule {rule} in:\n{out[-3000:]}"
    pattern = r"^Shell command: (.*)$" if field == "shell" else rf"^\s+{field}: (.*)$"
    return re.search(pattern, block[1], flags=re.M)[1]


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
    assert json.loads((res / "video.json").read_text())["frames"] == 4  # .test/config.yaml's video_frames
    assert (res / "renders" / f"{metrics['views'][0]}.png").samefile(
        work / "results" / "eval" / "lego" / "renders" / f"{metrics['views'][0]}.png"
    )
    for rule in ("prepare_lego", "train", "evaluate", "render_video", "scene_report"):
        assert (work / "results" / "benchmarks" / "lego" / f"{rule}.tsv").exists()
        assert (work / "results" / "logs" / "lego" / f"{rule}.log").exists()


def test_training_beats_the_untrained_model_by_3_db(lego_run, tmp_path):
    work, _, _ = lego_run
    trained = json.loads((work / "results" / "lego" / "metrics.json").read_text())["psnr"]
    config = deep_merge(load_defaults(), yaml.safe_load((REPO / ".test" / "config.yaml").read_text()))
    settings = scene_config(deep_merge(config, {"train": {"iterations": 0}}), "lego")
    train(work / "data" / "lego", tmp_path / "untrained", settings, progress=False)
    untrained = evaluate(
        tmp_path / "untrained" / "model.pt",
        work / "data" / "lego",
        tmp_path / "res",
        deep_merge(settings, {"evaluate": {"video_frames": 0}}),
        progress=False,
    )["psnr"]
    assert trained >= untrained + 3.0, (trained, untrained)


def test_forcerun_evaluate_rescores_without_retraining_or_rendering_the_video_again(lego_run):
    work, src, env = lego_run
    assert jobs_planned(snakemake(work, env, "results/lego", "-n", "--config", f"lego_source={src}")) == set()
    plan = snakemake(work, env, "results/lego", "-n", "--forcerun", "evaluate", "--config", f"lego_source={src}")
    assert jobs_planned(plan) == {"evaluate", "scene_report"}


def test_a_setting_reruns_the_stages_that_read_it_and_no_others(lego_run):
    """A training parameter retrains (not preparing the data again); of the evaluate section, the
    scoring keys rerun the scores, the video keys the video (UNREAD in common.smk), the keys both
    read both; the scene's folder is put together again after any of them."""
    work, src, env = lego_run
    results = {"evaluate", "render_video", "scene_report"}
    for change, expected in (
        ("train={'iterations': 301}", {"train"} | results),
        ("evaluate={'every': 2}", {"evaluate", "scene_report"}),
        ("evaluate={'ssim': False}", {"evaluate", "scene_report"}),
        ("evaluate={'video_frames': 3}", {"render_video", "scene_report"}),
        ("evaluate={'path': 'capture'}", {"render_video", "scene_report"}),
        ("evaluate={'samples': 17}", results),
    ):
        plan = snakemake(work, env, "results/lego", "-n", "--config", f"lego_source={src}", change)
        assert jobs_planned(plan) == expected, change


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


def test_operational_settings_retrain_and_re_evaluate_nothing_but_reach_the_stages(lego_run):
    """device, log and checkpoint intervals, a time cap and the render chunk decide how a stage
    runs, not its result: changing them reruns nothing (workflow/rules/common.smk, OPERATIONAL)."""
    work, src, env = lego_run
    changed = [
        "--config",
        f"lego_source={src}",
        "device=cpu",
        "evaluate={'chunk': 100}",
        "train={'log_every': 5, 'checkpoint_every': 7, 'time_budget_s': 100}",
    ]
    plan = snakemake(work, env, "results/lego", "-n", *changed)
    assert jobs_planned(plan) == set(), plan.stdout[-3000:]
    forced = snakemake(work, env, "results/lego", "-n", "-p", "--forcerun", "train", *changed)
    train_cmd, evaluate_cmd = job_field(forced, "train", "shell"), job_field(forced, "evaluate", "shell")
    for flag in (
        "--set device=cpu",
        "--set train.log_every=5",
        "--set train.checkpoint_every=7",
        "--set train.time_budget_s=100",
    ):
        assert flag in train_cmd, train_cmd
    assert "--set device=cpu" in evaluate_cmd and "--set evaluate.chunk=100" in evaluate_cmd
    assert "--set evaluate.chunk=100" in job_field(forced, "render_video", "shell")
    assert "log_every" not in train_cmd.split("--config-json")[1].split("--set")[0]  # not in params.settings


def test_training_and_evaluation_run_on_the_cores_snakemake_gives_them(lego_run):
    """train and evaluate get their rule's threads capped by --cores as --threads: under
    `--cores 1` neither takes both cores beside another job. The thread count decides how a
    stage runs (and the last bits of training), so a new --cores reruns nothing."""
    work, src, env = lego_run
    assert (
        jobs_planned(snakemake(work, env, "results/lego", "-n", "--cores", "1", "--config", f"lego_source={src}"))
        == set()
    )
    for cores in ("1", "2"):
        forced = snakemake(
            work,
            env,
            "results/lego",
            "-n",
            "-p",
            "--cores",
            cores,
            "--forcerun",
            "train",
            "--config",
            f"lego_source={src}",
        )
        for rule in ("train", "evaluate", "render_video"):
            assert f" --threads {cores} " in job_field(forced, rule, "shell"), (rule, cores)


def lego_test_settings(**override) -> dict:
    """The workflow test's settings (.test/config.yaml over the defaults) for scene lego."""
    config = deep_merge(load_defaults(), yaml.safe_load((REPO / ".test" / "config.yaml").read_text()))
    return scene_config(deep_merge(config, override), "lego")


def test_the_render_chunk_changes_no_result(lego_run, tmp_path):
    """Why evaluate.chunk is operational: every ray is rendered on its own, whatever the chunk
    it travels in, so the metrics agree to float rounding."""
    work, _, _ = lego_run
    settings = lego_test_settings(evaluate={"video_frames": 0})
    model = work / "results" / "train" / "lego" / "model.pt"
    psnr = [
        evaluate(
            model,
            work / "data" / "lego",
            tmp_path / f"c{chunk}",
            deep_merge(settings, {"evaluate": {"chunk": chunk}}),
            progress=False,
        )["psnr"]
        for chunk in (4096, 37)
    ]
    assert abs(psnr[0] - psnr[1]) < 1e-4, psnr


def test_a_view_that_fails_to_write_stops_evaluate_and_leaves_no_results(lego_run, tmp_path, monkeypatch):
    """A view's PNGs are written in a second thread while the next view renders: a failure
    there (here the disk filling up at the third PNG) must stop the stage with that error, and
    leave neither a results folder nor its temporary one."""
    import pipeline.evaluate

    work, _, _ = lego_run
    written = []
    real = pipeline.evaluate.write_png

    def write_png(path, *args, **kwargs):
        written.append(path)
        if len(written) == 3:
            raise OSError(28, "No space left on device", str(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(pipeline.evaluate, "write_png", write_png)
    out = tmp_path / "results" / "lego"
    with pytest.raises(OSError, match="No space left"):
        evaluate(
            work / "results" / "train" / "lego" / "model.pt",
            work / "data" / "lego",
            out,
            lego_test_settings(evaluate={"video_frames": 0}),
            progress=False,
        )
    assert len(written) >= 3 and not out.exists() and list(out.parent.iterdir()) == []


def test_the_log_and_checkpoint_intervals_leave_the_weights_bit_identical(lego_run, tmp_path):
    """Why train.log_every and train.checkpoint_every are operational."""
    import torch

    work, _, _ = lego_run
    short = lego_test_settings(train={"iterations": 6})
    weights = []
    for every in (1, 4):
        run = deep_merge(short, {"train": {"log_every": every, "checkpoint_every": every + 1}})
        train(work / "data" / "lego", tmp_path / f"t{every}", run, progress=False)
        weights.append(torch.load(tmp_path / f"t{every}" / "model.pt", weights_only=True)["model"])
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_the_report_shows_the_stage_figures_of_the_runs_that_made_it(lego_run, tmp_path):
    from tests.test_report import Page

    work, src, env = lego_run
    bench = work / "results" / "benchmarks" / "lego"
    cells = Page((work / "results" / "lego" / "report.html").read_text()).cells
    earlier = ("prepare_lego", "train", "evaluate", "render_video")
    for stage in earlier:
        with open(bench / f"{stage}.tsv", newline="") as f:
            seconds = float(next(csv.DictReader(f, delimiter="\t"))["s"])
        assert cells[cells.index(stage) + 1] == f"{seconds:.3f}", stage
    force = ("--forcerun", "scene_report", "--config", f"lego_source={src}")
    plan = snakemake(work, env, "results/lego", "-n", *force)
    inputs = job_field(plan, "scene_report", "input").split(", ")
    assert {str(Path("results/benchmarks/lego") / f"{s}.tsv") for s in earlier} <= set(inputs)
    # A benchmark file deleted on its own leaves the report; it does not rerun its stage.
    (bench / "train.tsv").rename(tmp_path / "train.tsv")
    try:
        plan = snakemake(work, env, "results/lego", "-n", *force)
        assert jobs_planned(plan) == {"scene_report"}
    finally:
        (tmp_path / "train.tsv").rename(bench / "train.tsv")


def test_a_scene_override_of_the_lego_source_keys_reaches_prepare_lego(lego_run):
    work, src, env = lego_run
    plan = snakemake(
        work, env, "results/lego", "-n", "--config", f"lego_source={src}", "scenes={'lego': {'resolution': 40}}"
    )
    assert "prepare_lego" in jobs_planned(plan) and "Params have changed" in plan.stdout + plan.stderr
    proc = snakemake(
        work,
        env,
        "results/lego",
        "-n",
        "--config",
        f"lego_source={src}",
        "scenes={'mug': {'lego_source': '/x'}}",
        check=False,
    )
    assert proc.returncode != 0 and "'lego_source' should not be valid" in proc.stdout + proc.stderr


def test_prepare_lego_reruns_when_its_source_changes_and_training_only_when_the_data_did(lego_run):
    """A file touched or changed inside the source folder (here in train/, which leaves the
    folder's own mtime alone) reruns prepare_lego; training follows only when a prepared file
    changed (train reads data/lego/checksums.sha256, compared by checksum)."""
    work, src, env = lego_run
    cfg = ["--config", f"lego_source={src}"]
    image = src / "train" / "r_0.png"
    original = image.read_bytes()
    try:
        os.utime(image, ns=(image.stat().st_atime_ns, image.stat().st_mtime_ns + 10**9))  # touched
        assert "prepare_lego" in jobs_planned(snakemake(work, env, "results/lego", "-n", *cfg))
        snakemake(work, env, "data/lego/transforms_train.json", *cfg)
        assert jobs_planned(snakemake(work, env, "results/lego", "-n", *cfg)) == set()  # same data
        import imageio.v3 as iio

        pixels = iio.imread(image)
        pixels[0, 0] = 255 - pixels[0, 0]  # changed
        iio.imwrite(image, pixels)
        snakemake(work, env, "data/lego/transforms_train.json", *cfg)
        assert jobs_planned(snakemake(work, env, "results/lego", "-n", *cfg)) == {
            "train", "evaluate", "render_video", "scene_report"
        }  # fmt: skip
    finally:
        image.write_bytes(original)
        snakemake(work, env, "data/lego/transforms_train.json", *cfg)  # back to the data the model saw
    assert jobs_planned(snakemake(work, env, "results/lego", "-n", *cfg)) == set()
