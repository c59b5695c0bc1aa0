import math

import torch

from pipeline.render import LAST_DELTA, composite, compositing_weights, render_samples, sample_deltas


def test_weights_by_hand():
    sigma = torch.tensor([[1.0, 1.0, 0.0]])
    deltas = torch.tensor([[1.0, 1.0, 1.0]])
    a = 1 - math.exp(-1)
    expected = torch.tensor([[a, (1 - a) * a, 0.0]])
    assert torch.allclose(compositing_weights(sigma, deltas), expected, atol=1e-6)


def test_colour_depth_opacity_and_white_background():
    sigma = torch.tensor([[0.5, 2.0]])
    t = torch.tensor([[2.0, 3.0]])
    deltas = torch.tensor([[1.0, 1.0]])
    w = compositing_weights(sigma, deltas)
    w0, w1 = 1 - math.exp(-0.5), math.exp(-0.5) * (1 - math.exp(-2.0))
    rgb = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    out = composite(w, rgb, t, background=1.0)
    acc = w0 + w1
    assert math.isclose(out["acc"].item(), acc, rel_tol=1e-6)
    assert math.isclose(out["depth"].item(), 2 * w0 + 3 * w1, rel_tol=1e-6)
    assert torch.allclose(out["rgb"], torch.tensor([[w0 + 1 - acc, 1 - acc, w1 + 1 - acc]]), atol=1e-6)
    black = composite(w, rgb, t, background=None)["rgb"]
    assert torch.allclose(black, torch.tensor([[w0, 0.0, w1]]), atol=1e-6)


def test_last_interval_absorbs_the_rest_and_deltas_scale_with_direction_length():
    t = torch.tensor([[1.0, 1.5, 2.5]])
    d = sample_deltas(t, torch.tensor([[0.0, 3.0, 4.0]]))
    assert torch.allclose(d[0, :2], torch.tensor([2.5, 5.0]))
    assert d[0, 2] == LAST_DELTA * 5.0
    # any density at the last sample makes the ray opaque
    out = render_samples(torch.tensor([[0.0, 0.0, 1e-3]]), torch.ones(1, 3, 3) * 0.2, t,
                         torch.tensor([[0.0, 0.0, -1.0]]), background=1.0)
    assert math.isclose(out["acc"].item(), 1.0, rel_tol=1e-6)
    assert torch.allclose(out["rgb"], torch.full((1, 3), 0.2))


def test_empty_ray_shows_background_and_weights_never_exceed_one():
    torch.manual_seed(0)
    sigma = torch.rand(64, 32) * 5
    t = torch.sort(torch.rand(64, 32) * 4 + 2, dim=-1).values
    out = render_samples(sigma, torch.rand(64, 32, 3), t, torch.randn(64, 3), background=1.0)
    assert torch.all(out["acc"] <= 1 + 1e-6) and torch.all(out["weights"] >= 0)
    empty = render_samples(torch.zeros(1, 8), torch.rand(1, 8, 3), t[:1, :8], torch.ones(1, 3), 1.0)
    assert torch.allclose(empty["rgb"], torch.ones(1, 3)) and empty["acc"].item() == 0
