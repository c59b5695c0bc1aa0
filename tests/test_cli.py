"""`python -m pipeline`: every stage a rule runs exists, documents itself, and accepts exactly
the arguments the rule passes (taken from a real Snakemake dry run of every rule)."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cli import STAGES, main, stage_parser
from tests.conftest import REPO


def test_top_level_help_lists_every_stage(subprocess_env):
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "--help"], env=subprocess_env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    listed = re.findall(r"^  (\w+)\s{2,}\S", proc.stdout.split("stages:", 1)[1], flags=re.M)
    assert listed == list(STAGES)


@pytest.mark.parametrize("stage", list(STAGES))
def test_every_stage_has_a_working_help(stage, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([stage, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: python -m pipeline {stage}") and STAGES[stage][1] in " ".join(out.split())


@pytest.mark.parametrize("stage", ["evaluate", "render_video", "export"])
def test_a_stage_given_a_missing_model_says_which_stage_to_run(stage, synthetic_dataset, tmp_path, capsys):
    code = main(
        [stage, "--model", str(tmp_path / "none.pt"), "--data", str(synthetic_dataset), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err
    assert code == 1 and f"[{stage}] {tmp_path / 'none.pt'} does not exist: run the train stage first" in err, err
    assert not (tmp_path / "o").exists()


def test_an_unknown_stage_fails_naming_the_choices(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["no_such_stage"])
    assert exit_.value.code == 2 and "prepare_lego" in capsys.readouterr().err


def planned_commands(workdir: Path, env: dict, *targets: str) -> list[tuple[str, str]]:
    """(rule, shell command) of every job a dry run with printed shell commands plans."""
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "-d",
        str(workdir),
        "-n",
        "-p",
        "--cores",
        "2",
        *targets,
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    jobs, rule = [], None
    for line in (proc.stdout + proc.stderr).splitlines():
        if m := re.match(r"^(?:local)?rule (\w+):", line):
            rule = m.group(1)
        elif line.startswith("Shell command: "):
            jobs.append((rule, line[len("Shell command: ") :]))
    return jobs


@pytest.mark.slow
def test_every_rule_runs_a_stage_whose_parser_takes_the_rules_arguments(tmp_path, subprocess_env):
    """Every rule of the workflow (Snakemake's own list) appears in a dry run of all targets;
    each shell command is `python -m pipeline <stage> ARGS 2>&1 | tee LOG` and the stage's
    parser accepts ARGS as given, so the command runs the same without Snakemake."""
    (tmp_path / "data" / "clip").mkdir(parents=True)
    (tmp_path / "data" / "clip" / "video.mp4").write_bytes(b"")  # a capture (not read by -n)
    targets = [
        "results/clip",
        "results/lego",
        "results/demo",
        "results/image2d/astronaut",
        "results/ablation/lego",
        "results/export/lego",
    ]
    jobs = planned_commands(tmp_path, subprocess_env, *targets)
    listed = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(tmp_path), "--list-rules"],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    rules = set(listed.stdout.split()) - {"all"}
    assert rules and {rule for rule, _ in jobs} == rules
    for rule, command in jobs:
        words = shlex.split(command)
        assert words[:3] == ["python", "-m", "pipeline"] and words[-4:-1] == ["2>&1", "|", "tee"], command
        stage, args = words[3], words[4:-4]
        assert stage in STAGES, f"rule {rule} runs unknown stage {stage}"
        parser, _ = stage_parser(stage)
        parser.parse_args(args)  # exits (fails the test) on a misfit
    by_rule = {}
    for rule, command in jobs:
        by_rule.setdefault(rule, []).append(command)
    # scene_report passes the capture stages' reports for captures only, and every stage's benchmark.
    clip = next(c for c in by_rule["scene_report"] if "--data data/clip" in c)
    assert all(
        f in clip
        for f in (
            "--frames-json data/clip/frames.json",
            "--sfm-json data/clip/colmap/sfm.json",
            "--points-ply data/clip/colmap/points3D.ply",
            "--benchmark results/benchmarks/clip/sfm.tsv",
            "--benchmark results/benchmarks/clip/evaluate.tsv",
            "--benchmark results/benchmarks/clip/render_video.tsv",
        )
    )
    lego = next(c for c in by_rule["scene_report"] if "--data data/lego" in c)
    assert "--frames-json" not in lego and "--benchmark results/benchmarks/lego/train.tsv" in lego


def test_threads_reach_torch_and_the_run_record(synthetic_dataset, tmp_path, capsys):
    """`--threads N` (what the rules pass) sets torch's thread count before training, and the
    model records it; 0 is refused by the parser, naming the flag."""
    import torch

    from pipeline.checkpoint import load_state
    from tests.conftest import TINY

    threads = torch.get_num_threads()
    other = 1 if threads != 1 else 2
    overrides = [a for kv in [*TINY, "train.iterations=2"] for a in ("--set", kv)]
    try:
        code = main(
            [
                "train",
                "--data",
                str(synthetic_dataset),
                "--out",
                str(tmp_path / "run"),
                "--threads",
                str(other),
                "--no-progress",
                *overrides,
            ]
        )
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    assert load_state(tmp_path / "run" / "model.pt")["runtime"]["threads"] == other
    with pytest.raises(SystemExit):
        main(["train", "--data", str(synthetic_dataset), "--out", str(tmp_path / "r2"), "--threads", "0"])
    assert "--threads: must be at least 1" in capsys.readouterr().err
