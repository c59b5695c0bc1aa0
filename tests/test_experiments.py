"""The seed's experiments: 2D fits (spectral bias, SIREN, GARF) and the ablation report."""

from __future__ import annotations

import json
import re
import subprocess

import pytest
import torch

from pipeline import PipelineError
from pipeline.config import resolve, variant_settings
from pipeline.evaluate import evaluate
from pipeline.experiments import ablation_report, image2d_report
from pipeline.image2d import ImageMLP, fit_image, load_target, multiply_adds, variant_config
from pipeline.train import train
from tests.conftest import REPO, TINY

SMALL_2D = [
    "image2d.size=32",
    "image2d.iterations=300",
    "image2d.batch=512",
    "image2d.log_every=100",
    "image2d.defaults.width=64",
] + [f"image2d.variants.{v}.width=64" for v in ("improved", "siren", "garf")]


def test_positional_encoding_beats_spectral_bias_and_all_variants_report(tmp_path):
    settings = resolve(overrides=SMALL_2D)
    runs = []
    for variant in settings["image2d"]["variants"]:
        fit_image("skimage:astronaut", tmp_path / variant, settings, variant, progress=False)
        runs.append(tmp_path / variant)
    psnr = {p.name: json.loads((p / "metrics.json").read_text())["psnr"] for p in runs}
    # The same MLP on raw coordinates learns only the low frequencies (spectral bias).
    assert psnr["baseline"] > psnr["no_encoding"] + 1.0, psnr
    assert psnr["improved"] > psnr["no_encoding"] + 1.0, psnr
    summary = image2d_report(runs, tmp_path / "report")
    assert set(summary["variants"]) == set(psnr)
    table = (tmp_path / "report" / "table.md").read_text()
    for variant, value in psnr.items():
        assert re.search(rf"\| {variant} \| {value:.2f} \|", table)
    for name in ("psnr.png", "reconstructions.png", "target.png", "table.csv", "metrics.json"):
        assert (tmp_path / "report" / name).stat().st_size > 0


def test_target_images_load_from_files_and_scikit_image(tmp_path):
    import imageio.v3 as iio
    import numpy as np

    iio.imwrite(tmp_path / "a.png", np.full((40, 60, 3), 200, np.uint8))
    img = load_target(str(tmp_path / "a.png"), 32)
    assert img.shape == (32, 32, 3) and abs(img.mean() - 200 / 255) < 1e-3
    assert load_target("skimage:astronaut", 256).shape == (256, 256, 3)
    with pytest.raises(PipelineError, match="no sample image"):
        load_target("skimage:nope", 32)
    with pytest.raises(PipelineError, match="does not exist"):
        load_target(str(tmp_path / "missing.png"), 32)
    with pytest.raises(PipelineError, match="smaller than"):
        load_target(str(tmp_path / "a.png"), 64)


def test_ablation_variants_train_the_same_steps_and_report(synthetic_dataset, tmp_path):
    base = resolve(overrides=TINY + ["ablation.iterations=6", "ablation.downscale=1", "ablation.evaluate_every=1"])
    runs = []
    for variant in ("baseline", "view_dependence"):
        settings = variant_settings(base, variant)
        assert settings["train"]["iterations"] == 6 and settings["evaluate"]["video_frames"] == 0
        train(synthetic_dataset, tmp_path / variant, settings, progress=False)
        evaluate(
            tmp_path / variant / "model.pt", synthetic_dataset, tmp_path / variant / "eval", settings, progress=False
        )
        runs.append((variant, tmp_path / variant, tmp_path / variant / "eval"))
    assert variant_settings(base, "view_dependence")["nerf"]["view_dependence"] is True
    summary = ablation_report(runs, tmp_path / "report")
    assert set(summary) == {"baseline", "view_dependence"}
    assert [s["iterations"] for s in summary.values()] == [6, 6]  # the step count ended both
    assert all(s["train_seconds"] > 0 for s in summary.values())
    table = (tmp_path / "report" / "table.md").read_text()
    assert "6 steps each" in table and re.search(r"\| baseline \| nerf \| [\d.]+ \| [\d.]+ \| 6 \|", table)
    for name in ("table.md", "table.csv", "psnr_vs_time.png", "psnr_vs_steps.png", "renders.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0
    with pytest.raises(PipelineError, match="no ablation variant"):
        variant_settings(base, "nope")


def test_every_default_ablation_variant_is_step_bounded():
    """Reproducible by default: each variant ends at ablation.iterations steps, no clock involved."""
    settings = resolve(scene="lego")
    assert settings["ablation"]["time_budget_s"] is None
    for variant in settings["ablation"]["variants"]:
        train_cfg = variant_settings(settings, variant)["train"]
        assert train_cfg["iterations"] == settings["ablation"]["iterations"] and train_cfg["time_budget_s"] is None


def test_garf_gaussian_matches_autograd_and_is_exactly_zero_past_the_cutoff():
    """The hand-written forward and backward of GARF's activation (one autograd Function, for
    speed) against torch's own autograd of the same formula, and exact zeros (no subnormals,
    which slow a CPU ~100x) where the exponent is below the cutoff."""

    from pipeline.fields.mlp import GAUSSIAN_CUTOFF, Gaussian

    sigma = 0.1
    torch.manual_seed(0)
    x = (torch.randn(6, 5, dtype=torch.float64) * 0.3).requires_grad_()  # gradcheck: a Jacobian per element
    assert torch.autograd.gradcheck(Gaussian(sigma), (x,))
    x32 = (torch.randn(2048, 64) * 3.0).requires_grad_()  # most far outside ±σ, as in training
    upstream = torch.randn(2048, 64)
    y = Gaussian(sigma)(x32)
    (y * upstream).sum().backward()
    ref_x = x32.detach().clone().requires_grad_()
    ref = torch.exp(-(ref_x**2) / (2 * sigma**2))
    (ref * upstream).sum().backward()
    far = (-0.5 * (x32.detach() / sigma) ** 2) < GAUSSIAN_CUTOFF
    assert far.float().mean() > 0.5
    assert torch.equal(y.detach()[far], torch.zeros(int(far.sum()))) and torch.all(x32.grad[far] == 0)
    # float32: the exponent's rounding (6e-8 relative) grows by |exponent| <= 60 through exp
    assert torch.allclose(y.detach()[~far], ref.detach()[~far], rtol=1e-5, atol=0)
    assert torch.allclose(x32.grad[~far], ref_x.grad[~far], rtol=2e-5, atol=1e-30)
    tiny = torch.finfo(torch.float32).tiny
    assert not torch.any((y.detach() > 0) & (y.detach() < tiny)) and not torch.any(
        (x32.grad.abs() > 0) & (x32.grad.abs() < tiny)
    )


@pytest.mark.slow
def test_experiment_targets_plan_every_variant(subprocess_env, tmp_path):
    proc = subprocess.run(
        [
            "snakemake",
            "-s",
            str(REPO / "Snakefile"),
            "-d",
            str(tmp_path),
            "-n",
            "results/image2d/astronaut",
            "results/ablation/lego",
            "--config",
            f"lego_source={tmp_path}",
        ],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs, rule, priority = [], None, {}
    for line in (proc.stdout + proc.stderr).splitlines():  # each job: "rule X:" ... "wildcards: ..."
        if m := re.match(r"^(?:local)?rule (\w+):", line):
            rule = m[1]
        elif (m := re.match(r"^\s+wildcards: (.*)", line)) and rule:
            jobs.append((rule, m[1]))
        elif (m := re.match(r"^\s+priority: (\d+)", line)) and rule == "fit_image":
            priority[re.search(r"variant=(\w+)", jobs[-1][1])[1]] = int(m[1])
    fits = {w for rule, w in jobs if rule == "fit_image"}
    trains = {w for rule, w in jobs if rule == "ablation_train"}
    settings = resolve()
    assert len(fits) == len(settings["image2d"]["variants"])
    assert len(trains) == len(settings["ablation"]["variants"])
    # The costliest fits start first (so -c2 never ends on one alone): each variant's priority
    # is its MLP's multiply-adds, which order the fits as their measured step times do.
    cfg = settings["image2d"]
    assert priority == {v: multiply_adds(variant_config(cfg, v)) for v in cfg["variants"]}
    assert min(priority["siren"], priority["garf"]) > priority["improved"] > priority["baseline"]
    assert priority["baseline"] > priority["no_encoding"]


def test_multiply_adds_count_what_the_mlp_multiplies():
    cfg = resolve()["image2d"]
    for variant in cfg["variants"]:
        v = variant_config(cfg, variant)
        model = ImageMLP(v["pe_freqs"], v["include_input"], v["hidden"], v["width"], v["activation"])
        weights = [m.weight for m in model.modules() if isinstance(m, torch.nn.Linear)]
        assert multiply_adds(v) == sum(w.numel() for w in weights), variant
