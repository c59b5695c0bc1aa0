"""The seed's extras: inverse-CDF sampling, SIREN's initialisation, view dependence, coarse+fine."""

import torch
from model_fixtures import nerf

from pipeline.fields.mlp import Gaussian, siren_init_
from pipeline.sampling import sample_pdf, stratified_samples


def test_inverse_cdf_samples_are_sorted_inside_the_bins_and_follow_the_weights():
    torch.manual_seed(0)
    bins = torch.linspace(2.0, 6.0, 33).expand(500, -1).contiguous()
    weights = torch.zeros(500, 32)
    weights[:, 10] = 1.0  # all weight in [3.25, 3.375]
    weights[:, 20] = 3.0  # three times as much in [4.5, 4.625]
    for perturb in (True, False):
        s = sample_pdf(bins, weights, 64, perturb=perturb)
        assert s.shape == (500, 64)
        assert torch.all(s[:, 1:] >= s[:, :-1])
        assert torch.all((s >= 2.0) & (s <= 6.0))
        in_a = ((s >= 3.25) & (s <= 3.375)).float().mean().item()
        in_b = ((s >= 4.5) & (s <= 4.625)).float().mean().item()
        assert in_a + in_b > 0.99
        assert abs(in_b / in_a - 3.0) < 0.3


def test_inverse_cdf_of_uniform_weights_is_uniform():
    torch.manual_seed(0)
    bins = torch.linspace(0.0, 1.0, 9).expand(4000, -1).contiguous()
    s = sample_pdf(bins, torch.ones(4000, 8), 16, perturb=True)
    hist = torch.histc(s, bins=8, min=0.0, max=1.0) / s.numel()
    assert torch.allclose(hist, torch.full((8,), 1 / 8), atol=0.01)


def test_siren_initialisation_keeps_the_activation_spread_through_depth():
    # Sitzmann et al. 2020, Sec. 3.2: with U(-sqrt(6/n)/w0, sqrt(6/n)/w0) weights, every hidden
    # pre-activation w0·(Wx + b) is ~N(0, 1) whatever the depth, so the activations' spread
    # neither grows nor collapses. (Exactly: Var(sin z) = (1 − e^{−2v})/2 for z ~ N(0, v), so
    # the pre-activation variance settles at the fixed point v = 1 − e^{−2v} ≈ 0.80, std 0.89.)
    torch.manual_seed(0)
    w0, width = 30.0, 256
    layers = [torch.nn.Linear(2, width)] + [torch.nn.Linear(width, width) for _ in range(7)]
    siren_init_(layers, w0)
    h = torch.rand(20000, 2) * 2 - 1
    pre_stds, stds = [], []
    for layer in layers:
        pre = w0 * layer(h)
        h = torch.sin(pre)
        pre_stds.append(pre.std().item())
        stds.append(h.std().item())
    for pre in pre_stds[1:]:
        assert 0.85 < pre < 1.1, pre_stds
    assert abs(pre_stds[-1] - pre_stds[-2]) < 0.015, pre_stds  # settled, not drifting
    assert max(stds[2:]) - min(stds[2:]) < 0.03, stds
    assert all(0.6 < s < 0.72 for s in stds), stds


def test_view_dependent_colour_changes_with_direction_and_position_only_does_not():
    torch.manual_seed(0)
    pts = torch.randn(100, 3) * 0.5
    d1 = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1)
    d2 = -d1
    vd = nerf(depth=4, width=64, pe_freqs=4, view_dependence=True)
    s1, c1 = vd.query(pts, d1)
    s2, c2 = vd.query(pts, d2)
    assert torch.equal(s1, s2)  # density never depends on the direction
    assert (c1 - c2).abs().max() > 1e-3
    po = nerf(depth=4, width=64, pe_freqs=4)
    assert torch.equal(po.query(pts, d1)[1], po.query(pts, d2)[1])


def test_hierarchical_model_trains_coarse_and_fine_networks():
    torch.manual_seed(0)
    model = nerf(depth=3, width=32, skip=2, pe_freqs=4, fine_samples=16)
    origins = torch.tensor([[0.0, 0.0, 4.0]]).expand(64, -1)
    dirs = torch.nn.functional.normalize(torch.randn(64, 3) * 0.1 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    near, far = torch.full((64,), 2.0), torch.full((64,), 6.0)
    out = model(origins, dirs, near, far, num_samples=16, perturb=True, background=1.0)
    assert out["weights"].shape == (64, 32) and "rgb_coarse" in out
    loss = model.loss(out, torch.zeros(64, 3))
    loss.backward()
    assert model.field.layers[0].weight.grad.abs().sum() > 0
    assert model.fine.layers[0].weight.grad.abs().sum() > 0


def test_siren_and_garf_nerfs_render_without_positional_encoding():
    for activation in ("siren", "garf"):
        model = nerf(depth=3, width=32, skip=2, pe_freqs=0, activation=activation, input_scale=1 / 1.5)
        assert model.field.layers[0].in_features == 3
        t = stratified_samples(torch.full((8,), 2.0), torch.full((8,), 6.0), 8, perturb=False)
        out = model(
            torch.zeros(8, 3), torch.randn(8, 3), t[:, 0], t[:, -1], num_samples=8, perturb=False, background=1.0
        )
        assert torch.all(torch.isfinite(out["rgb"]))


def test_garf_activation_is_the_gaussian_with_its_gradient():
    sigma = 0.1
    x = torch.linspace(-3.0, 3.0, 2001, dtype=torch.float64, requires_grad=True)
    y = Gaussian(sigma)(x)
    exact = torch.exp(-(x.detach() ** 2) / (2 * sigma**2))
    assert torch.allclose(y.detach(), exact, rtol=1e-12, atol=1e-25)  # the clamp is below 1e-25
    y.sum().backward()
    assert torch.allclose(x.grad, -x.detach() / sigma**2 * exact, rtol=1e-9, atol=1e-22)
    assert y.detach().max() > 1 - 1e-12 and torch.isfinite(x.grad).all()
