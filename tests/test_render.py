import math
import time

import pytest
import torch
from model_fixtures import tensorf

from pipeline.occupancy import packed_to_padded, padded
from pipeline.render import (
    RenderCancelled,
    composite,
    composite_packed,
    compositing_weights,
    packed_compositing_weights,
    render_rays,
    render_samples,
    sample_deltas,
)
from pipeline.sampling import stratified_samples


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


def test_the_last_interval_runs_to_far_in_world_units():
    t = torch.tensor([[1.0, 1.5, 2.5], [1.0, 1.5, 2.5]])
    # far per ray; the second ray's last sample lies at far, its last interval is empty
    d = sample_deltas(t, torch.tensor([4.0, 2.5]), torch.tensor([[0.0, 3.0, 4.0], [0.0, 0.0, -1.0]]))
    assert torch.allclose(d, torch.tensor([[2.5, 5.0, 7.5], [0.5, 1.0, 0.0]]))
    # a scalar far works the same, and an interval never has negative length
    assert torch.equal(sample_deltas(t, 4.0), torch.tensor([[0.5, 1.0, 1.5], [0.5, 1.0, 1.5]]))
    assert torch.equal(sample_deltas(t, 2.0)[:, -1], torch.zeros(2))


def test_a_homogeneous_medium_absorbs_as_beer_lambert_says():
    # Constant density σ from the first sample t_0 to far: acc = 1 − exp(−σ·|d|·(far − t_0)).
    near, far, sigma = 2.0, 6.0, 0.3
    t = stratified_samples(torch.full((1,), near), torch.full((1,), far), 16, perturb=False)
    dirs = torch.tensor([[0.6, 0.0, -1.0]])
    out = render_samples(torch.full((1, 16), sigma), torch.rand(1, 16, 3), t, dirs, far, background=1.0)
    expected = 1 - math.exp(-sigma * dirs.norm().item() * (far - t[0, 0].item()))
    assert math.isclose(out["acc"].item(), expected, rel_tol=1e-5)


def test_a_ray_through_empty_space_shows_the_background():
    t = stratified_samples(torch.full((3,), 2.0), torch.full((3,), 6.0), 32, perturb=False)
    dirs = torch.tensor([[0.0, 0.0, -1.0], [0.3, -0.2, -1.0], [-0.4, 0.1, -1.0]])
    rgb = torch.rand(3, 32, 3)
    for background, expected in (
        (1.0, torch.ones(3, 3)),
        (None, torch.zeros(3, 3)),
        (torch.tensor([0.2, 0.5, 0.9]), torch.tensor([0.2, 0.5, 0.9]).expand(3, 3)),
    ):
        empty = render_samples(torch.zeros(3, 32), rgb, t, dirs, 6.0, background)
        assert torch.equal(empty["rgb"], expected) and torch.equal(empty["acc"], torch.zeros(3))
    # A softplus density is never 0: ~1e-3 per unit over 4 units must stay nearly transparent
    # (with an unbounded last interval this ray was opaque at its last sample).
    faint = render_samples(torch.full((3, 32), 1e-3), rgb, t, dirs, 6.0, background=1.0)
    assert torch.all(faint["acc"] < 5e-3), faint["acc"]
    assert torch.allclose(faint["rgb"], torch.ones(3, 3), atol=5e-3)


def test_weights_never_exceed_one():
    torch.manual_seed(0)
    sigma = torch.rand(64, 32) * 5
    t = torch.sort(torch.rand(64, 32) * 4 + 2, dim=-1).values
    out = render_samples(sigma, torch.rand(64, 32, 3), t, torch.randn(64, 3), 6.0, background=1.0)
    assert torch.all(out["acc"] <= 1 + 1e-6) and torch.all(out["weights"] >= 0)
    assert torch.allclose(out["acc"], out["weights"].sum(-1))


def random_packed_samples(num_rays: int, seed: int = 0):
    """Packed samples of ``num_rays`` rays, 0 to 40 a ray, densities from empty to opaque (a
    march's output): (ray, sigma, deltas, t), each (P,)."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 41, (num_rays,), generator=g)
    ray = torch.repeat_interleave(torch.arange(num_rays), counts)
    sigma = torch.rand(ray.shape[0], generator=g) ** 4 * 200.0  # mostly faint, a few opaque
    deltas = torch.rand(ray.shape[0], generator=g) * 0.05
    t = torch.rand(ray.shape[0], generator=g) + ray.float()  # any values: composite only sums them
    return ray, sigma, deltas, t


def test_packed_compositing_is_the_padded_one_on_the_same_samples():
    """A march's samples composited packed (the fast model, the NeRF's occupancy march) give the
    weights, colour, depth and opacity of the same samples padded into (R, M), in a chunk of
    4,096 rays whose optical depths add up to ~8·10^4 (the running sum must not swamp a ray's own),
    gradients included; colouring a subset equals colouring the rest black."""
    R = 4096
    ray, sigma, deltas, t = random_packed_samples(R)
    col, M = packed_to_padded(ray)
    assert float((sigma * deltas).sum()) > 5e4
    sigma.requires_grad_(True)
    rgb = torch.rand(ray.shape[0], 3)
    weights = packed_compositing_weights(sigma, deltas, ray)
    ref_weights = compositing_weights(padded(sigma, ray, col, R, M), padded(deltas, ray, col, R, M))
    torch.testing.assert_close(padded(weights, ray, col, R, M), ref_weights, atol=2e-6, rtol=1e-5)

    out = composite_packed(weights, t, ray, R, rgb, background=1.0)
    ref = composite(ref_weights, padded(rgb, ray, col, R, M), padded(t, ray, col, R, M), background=1.0)
    for key in ("rgb", "depth", "acc"):
        torch.testing.assert_close(out[key], ref[key], atol=1e-5, rtol=1e-5)
    (grad,) = torch.autograd.grad(out["rgb"].sum() + out["depth"].sum(), sigma)
    (ref_grad,) = torch.autograd.grad(ref["rgb"].sum() + ref["depth"].sum(), sigma)
    torch.testing.assert_close(grad, ref_grad, atol=1e-4, rtol=1e-4)

    some = torch.nonzero(torch.rand(ray.shape[0]) < 0.3).squeeze(1)
    black = torch.zeros_like(rgb).index_copy(0, some, rgb.index_select(0, some))
    subset = composite_packed(weights, t, ray, R, rgb.index_select(0, some), some, background=1.0)
    torch.testing.assert_close(subset["rgb"], composite_packed(weights, t, ray, R, black, background=1.0)["rgb"])


def test_chunks_rendered_side_by_side_give_the_image_one_thread_renders():
    # A random field (density_shift 0: visible) seen by 400 rays from a point outside its box,
    # in 8 chunks: two worker threads must give one thread's image bit for bit, and hand the
    # thread count back.
    torch.manual_seed(0)
    model = tensorf([[-1.0] * 3, [1.0] * 3], [24, 24, 24], density_shift=0.0).eval()
    dirs = torch.nn.functional.normalize(torch.randn(400, 3) * 0.3 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    origins = torch.tensor([0.0, 0.0, 3.0]).expand(400, 3)
    kw = dict(num_samples=16, background=1.0, chunk=50)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        alone = render_rays(model, origins, dirs, 1.0, 5.0, workers=1, **kw)
        torch.set_num_threads(2)
        side_by_side = render_rays(model, origins, dirs, 1.0, 5.0, workers=2, **kw)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert 0.1 < float(alone["acc"].mean()) < 0.9  # the field is neither empty nor opaque
    for key in ("rgb", "depth", "acc"):
        assert torch.equal(alone[key], side_by_side[key]), key

    asked = []

    def cancel() -> bool:
        asked.append(1)
        return len(asked) == 3

    with pytest.raises(RenderCancelled):
        render_rays(model, origins, dirs, 1.0, 5.0, workers=2, cancel=cancel, **kw)
    assert len(asked) == 3  # the third answer stopped it: no chunk asked (or started) after that


def test_what_a_fixed_model_builds_on_first_use_is_built_once_however_many_threads_render():
    """A fresh model in eval mode builds its summed density volume and its baked features in
    whichever rendering thread asks first; the others wait for it (pipeline.caches), so each is
    built once and every chunk reads the same one."""
    from pipeline.fields.vm import TensoRFField

    torch.manual_seed(0)
    model = tensorf([[-1.0] * 3, [1.0] * 3], [24, 24, 24], density_shift=0.0).eval()
    dirs = torch.nn.functional.normalize(torch.randn(400, 3) * 0.3 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    origins = torch.tensor([0.0, 0.0, 3.0]).expand(400, 3)
    builds = {"_dense_density": 0, "_bake_colour": 0}

    def counted(name):
        build = getattr(TensoRFField, name)

        def slow_build(*args):
            builds[name] += 1
            time.sleep(0.05)  # long enough for every other thread to ask meanwhile
            return build(*args)

        return slow_build

    with pytest.MonkeyPatch.context() as patch:
        for name in builds:
            patch.setattr(TensoRFField, name, counted(name))
        out = render_rays(model, origins, dirs, 1.0, 5.0, workers=4, num_samples=16, background=1.0, chunk=50)
    assert builds == {"_dense_density": 1, "_bake_colour": 1}
    assert 0.1 < float(out["acc"].mean()) < 0.9  # something was rendered
