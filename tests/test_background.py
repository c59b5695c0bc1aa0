"""The classic NeRF shows its background: empty space is transparent, an untrained field starts
(nearly) empty, and a field trained on Lego leaves the pixels around the object blank."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from model_fixtures import nerf

from pipeline.cameras import focal_from_fov, orbit_poses
from pipeline.models import Nerf
from pipeline.render import render_image

SMALL = dict(depth=3, width=32, skip=2, pe_freqs=4)


def view(size: int = 12):
    """K (3, 3) and OpenGL c2w (4, 4) of a size×size camera 4 units from the origin, looking at it."""
    f = focal_from_fov(size, 0.8)
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    return K, torch.from_numpy(orbit_poses(1, 4.0, 30.0)[0]).float()


def with_density(model: Nerf, raw: float) -> Nerf:
    """``model`` with the same density softplus(raw) everywhere (the density output's weights
    zeroed), in both networks; colours untouched."""
    with torch.no_grad():
        for field in filter(None, (model.field, model.fine)):
            head = field.sigma_head if field.dir_dim else field.head
            head.weight[0] = 0.0
            head.bias[0] = raw
    return model


def render(model, background, samples: int = 32):
    K, c2w = view()
    return render_image(model, 12, 12, K, c2w, 2.0, 6.0, num_samples=samples, background=background)


VARIANTS = {"position only": {}, "view dependence": {"view_dependence": True}, "hierarchical": {"fine_samples": 16}}


@pytest.mark.parametrize("variant", VARIANTS)
def test_an_empty_field_renders_exactly_the_background(variant):
    torch.manual_seed(0)
    # softplus(−200) is exactly 0 in float32: an empty field
    model = with_density(nerf(**SMALL, **VARIANTS[variant]), -200.0)
    for background in (1.0, 0.0):
        out = render(model, background)
        assert torch.equal(out["rgb"], torch.full((12, 12, 3), background))
        assert torch.equal(out["acc"], torch.zeros(12, 12)) and torch.equal(out["depth"], torch.zeros(12, 12))


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_ray_through_nearly_empty_space_stays_transparent(variant):
    # softplus never reaches 0: ~4.5e-5 per unit everywhere must still leave acc ≈ 0 and the
    # background showing (an unbounded last interval made every such ray opaque).
    torch.manual_seed(0)
    out = render(with_density(nerf(**SMALL, **VARIANTS[variant]), -10.0), 1.0)
    assert out["acc"].max() < 1e-3, out["acc"].max()
    assert torch.allclose(out["rgb"], torch.ones(12, 12, 3), atol=1e-3)


@pytest.mark.parametrize(
    "settings",
    [
        {},
        SMALL,
        {**SMALL, "view_dependence": True},
        {**SMALL, "fine_samples": 16},
        {**SMALL, "pe_freqs": 0, "activation": "siren", "input_scale": 1 / 1.5},
        {**SMALL, "pe_freqs": 0, "activation": "garf", "input_scale": 1 / 1.5},
    ],
    ids=["seed 8x256", "small", "view dependence", "hierarchical", "siren", "garf"],
)
def test_an_untrained_classic_model_starts_nearly_empty(settings):
    # Training starts from an empty scene on a white background, not from a grey fog that must
    # first learn to be transparent (the density output's initial bias, DENSITY_BIAS).
    torch.manual_seed(0)
    out = render(nerf(**settings), 1.0, samples=64)
    assert out["acc"].max() < 0.15, out["acc"].max()
    assert out["rgb"].min() > 0.9, out["rgb"].min()


def lego_alpha(lego_dir, name: str, downscale: int) -> np.ndarray:
    """(H, W) alpha of a Lego image, area-averaged as the loader downsizes it (block means)."""
    alpha = iio.imread(lego_dir / f"{name}.png")[..., 3].astype(np.float64) / 255.0
    h, w = alpha.shape[0] // downscale, alpha.shape[1] // downscale
    return alpha[: h * downscale, : w * downscale].reshape(h, downscale, w, downscale).mean(axis=(1, 3))


@pytest.mark.slow
def test_a_trained_lego_field_leaves_the_background_blank(lego_subset, lego_dir, tmp_path, tiny_settings):
    """Depth maps can blank empty pixels: after a short training on Lego the accumulated opacity
    of a held-out view is low where the ground-truth alpha is 0 and high on the object."""
    import json

    from pipeline.checkpoint import load_state, model_from_state
    from pipeline.dataset import load_split
    from pipeline.train import train

    settings = tiny_settings(
        "downscale=8", "train.iterations=300", "train.checkpoint_every=1000", "train.log_every=100"
    )
    train(lego_subset, tmp_path / "train", settings, progress=False)
    model = model_from_state(load_state(tmp_path / "train" / "model.pt")).eval()
    test = load_split(lego_subset, "test", downscale=8)
    name = json.loads((lego_subset / "transforms_test.json").read_text())["frames"][0]["file_path"]
    alpha = lego_alpha(lego_dir, name, 8)
    out = render_image(
        model, test.height, test.width, test.K[0], test.c2w[0], test.near, test.far, num_samples=32, background=1.0
    )
    acc = out["acc"].numpy()
    background, solid = alpha == 0, alpha > 0.99
    assert background.sum() > 100 and solid.sum() > 100
    assert acc[background].mean() < 0.1, acc[background].mean()
    assert acc[solid].mean() > 0.5, acc[solid].mean()
