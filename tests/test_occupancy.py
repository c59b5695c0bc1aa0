"""The occupancy estimator (pipeline/occupancy.py) on analytic fields: its mask, its update
schedule, ray–box clipping, and a march (with the coarse skip) that keeps every sample that
matters, in a bounded box and in contracted space."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.contraction import contract, even_steps, lin_disp_steps, uncontract
from pipeline.occupancy import OccupancyGrid, dilate_mask, ray_box
from pipeline.render import compositing_weights, transmittance

BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def test_ray_box_by_hand():
    t_in, t_out = ray_box(
        torch.tensor([[0.0, 0.0, 5.0], [3.0, 3.0, 5.0], [0.5, 0.0, 0.0]]),
        torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]),
        torch.tensor(BOX),
    )
    assert t_in[0] == 4.0 and t_out[0] == 6.0
    assert t_out[1] <= t_in[1]  # misses
    assert t_in[2] == -1.5 and t_out[2] == 0.5  # starts inside: leaves after 0.5


@pytest.mark.parametrize("radius", [1, 2, 4, 9])
def test_dilation_marks_every_point_within_its_chebyshev_radius_of_an_occupied_one(radius):
    mask = torch.zeros(7, 40, 5, dtype=torch.bool)  # two axes shorter than 2·9 + 1
    mask[1, 3, 0] = mask[5, 30, 4] = mask[6, 31, 2] = True
    points = torch.stack(torch.meshgrid(*[torch.arange(n) for n in mask.shape], indexing="ij"), -1).reshape(-1, 3)
    occupied = torch.nonzero(mask)
    chebyshev = (points[:, None, :] - occupied[None, :, :]).abs().amax(-1)  # (all, occupied)
    expected = (chebyshev <= radius).any(1).reshape(mask.shape)
    assert 0 < int(expected.sum()) < mask.numel()
    assert torch.equal(dilate_mask(mask, radius), expected)


def test_update_marks_what_is_opaque_dilated_and_keeps_the_old_mask_when_nothing_is():
    grid = OccupancyGrid(BOX, [9, 9, 9])
    alpha = torch.zeros(9, 9, 9)
    alpha[4, 4, 4] = 0.5
    assert grid.update(alpha, threshold=0.01)
    occ = grid.occupancy
    assert occ[3:6, 3:6, 3:6].all() and occ.sum() == 27  # the point and its 26 neighbours
    assert not grid.update(torch.zeros(9, 9, 9), threshold=0.01)  # nothing learnt: keep the mask
    assert torch.equal(grid.occupancy, occ)
    faint = torch.full((9, 9, 9), 1e-6)
    faint[0, 0, 0] = 1e-5  # far below the threshold, but above the mean: a faint field is not emptied
    assert grid.update(faint, threshold=0.01)
    assert grid.occupancy[0, 0, 0] and grid.occupancy.sum() == 8


def sphere_alpha(points: torch.Tensor, radius: float = 0.5) -> torch.Tensor:
    return (points.norm(dim=-1) < radius).float() * 0.9


def test_update_every_n_steps_follows_its_schedule():
    grid = OccupancyGrid(BOX, [33, 33, 33], steps=[3], every=5)
    calls = []

    def occ_eval_fn(points):
        calls.append(points.shape[0])
        return sphere_alpha(points)

    updated = [step for step in range(12) if grid.update_every_n_steps(step, occ_eval_fn, 0.01)]
    assert updated == [2, 4, 9]  # after steps 3, 5 and 10 (1-based)
    assert sum(calls) == 3 * 33**3
    torch.manual_seed(0)
    inside = (torch.rand(5000, 3) * 2 - 1) * 0.28  # |x| < 0.49: inside the sphere
    assert grid.occupied(inside).all()
    far = torch.rand(5000, 3) * 2 - 1
    far = far[far.norm(dim=-1) > 0.5 + 3 * 2 / 32]  # > 3 mask cells from the sphere
    assert far.shape[0] > 2000 and not grid.occupied(far).any()


def box_sigma(x: torch.Tensor) -> torch.Tensor:
    """σ = 8 inside |x| ≤ 0.4, |y| ≤ 0.3, |z| ≤ 0.5 (α ≈ 0.15 per 0.02 step: rays cross many
    samples before they turn opaque) and in a thin plate |x|, |y| ≤ 0.8, |z − 0.8| ≤ 0.02 (less
    than a mask cell thick: the coarse skip must not step over it); else 0."""
    box = (x.abs() <= torch.tensor([0.4, 0.3, 0.5])).all(-1)
    plate = (x[..., :2].abs() <= 0.8).all(-1) & ((x[..., 2] - 0.8).abs() <= 0.02)
    return (box | plate).float() * 8.0


def orbit_rays(count: int, radius: float = 3.0, seed: int = 0):
    """Rays from ``count`` random points on a sphere of ``radius`` towards random points near the centre."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(count, 3, generator=g)
    origins = origins / origins.norm(dim=-1, keepdim=True) * radius
    targets = (torch.rand(count, 3, generator=g) * 2 - 1) * 0.6
    dirs = targets - origins
    return origins, dirs / dirs.norm(dim=-1, keepdim=True)


def test_the_march_keeps_every_sample_that_matters_in_a_box():
    grid = OccupancyGrid(BOX, [41, 41, 41], steps=[1])
    assert grid.update_every_n_steps(0, lambda p: 1 - torch.exp(-box_sigma(p) * 0.05), 0.01)
    origins, dirs = orbit_rays(3000)
    n = origins.shape[0]
    step = 0.02
    t_in, t_out = ray_box(origins, dirs, torch.tensor(BOX))
    t0, t1 = t_in.clamp(min=0.5), t_out.clamp(max=6.0)
    plan = even_steps(t0, t1, torch.full((n,), step))
    offset = torch.rand(n, generator=torch.Generator().manual_seed(1))
    calls = []

    def sigma_fn(ray, t):
        calls.append(ray.shape[0])
        return box_sigma(origins[ray] + t[:, None] * dirs[ray])

    s = grid.sampling(origins, dirs, plan, offset, sigma_fn, step_world=step, t_end=t1, early_stop_eps=1e-3, block=16)
    # The dense reference: every bin of every ray, exact transmittance.
    steps = int(plan.n.max())
    k = torch.arange(steps)[None].expand(n, -1)
    t = plan.t_at(k + offset[:, None])
    live = (k < plan.n[:, None]) & (t < t1[:, None])
    sigma = torch.where(live, box_sigma(origins[:, None] + t[..., None] * dirs[:, None]), 0.0)
    trans = transmittance(sigma, torch.full_like(sigma, step))
    must = live & (sigma > 0) & (trans > 10 * 1e-3)
    kept = set(zip(s.ray.tolist(), s.k.tolist()))
    rows, cols = torch.nonzero(must, as_tuple=True)
    assert rows.numel() > 5000
    assert all((r, c) in kept for r, c in zip(rows.tolist(), cols.tolist()))
    # What it returns is the plan's sample, bin length and density ...
    assert torch.allclose(s.t, t[s.ray, s.k]) and torch.allclose(s.delta, torch.full_like(s.delta, step))
    assert torch.equal(s.sigma, sigma[s.ray, s.k])
    # ... and nothing behind an opaque point.
    assert (trans[s.ray, s.k] > 1e-3 * 0.999).all()
    # The coarse skip starts each ray before its first sample that matters and ends it after
    # its last, yet skips most of the empty prefix; the mask spares most density evaluations.
    first, end = grid.skip_empty(grid.mask_rays(origins, dirs), origins, dirs, plan, offset, t1)
    first_must = torch.where(must, k, steps).amin(1)
    last_must = torch.where(must, k, -1).amax(1)
    assert (first <= first_must).all() and (end > last_must).all()
    hits = must.any(1)
    assert first[hits].float().mean() > 0.25 * first_must[hits].float().mean()
    unmasked = []

    def unmasked_sigma(ray, t):
        unmasked.append(ray.shape[0])
        return box_sigma(origins[ray] + t[:, None] * dirs[ray])

    OccupancyGrid(BOX).sampling(
        origins, dirs, plan, offset, unmasked_sigma, step_world=step, t_end=t1, early_stop_eps=1e-3, block=16
    )
    assert sum(calls) < 0.5 * sum(unmasked)
    # The composited opacity matches the dense one.
    w = torch.zeros(n, steps).index_put(
        (s.ray, s.k),
        compositing_weights(torch.zeros(n, steps).index_put((s.ray, s.k), s.sigma), torch.full((n, steps), step))[
            s.ray, s.k
        ],
    )
    dense = compositing_weights(sigma, torch.full_like(sigma, step)).sum(1)
    assert torch.allclose(w.sum(1), dense, atol=2e-3)


# A shell of world radius 2 to 2.6 around the centre, outside the inner box [−1, 1]³: two
# mask cells thick in contracted space (thinner than a cell, samples could step over it).
WALL = (2.0, 2.6)
WALL_SIGMA = 40.0  # per step of optical length: α ≈ 0.92 per bin


def wall_sigma(x: torch.Tensor) -> torch.Tensor:
    r = x.norm(dim=-1)
    return ((r > WALL[0]) & (r < WALL[1])).float() * WALL_SIGMA


@pytest.mark.parametrize("start", ["inside", "outside"])
def test_the_march_through_contracted_space_finds_a_distant_wall(start):
    """From cameras inside the inner box, and from cameras out in the shell beyond the wall
    (radius 3), looking inwards: every ray meets the wall, in front of it."""
    res = 65
    grid = OccupancyGrid([[-2.0] * 3, [2.0] * 3], [res] * 3, contracted=True, steps=[1])
    step = 4.0 / (res - 1)

    def occ_eval_fn(y):
        return 1 - torch.exp(-wall_sigma(uncontract(y)) * step)  # every bin is one step long

    assert grid.update_every_n_steps(0, occ_eval_fn, 0.01)
    assert not grid.occupied(contract(torch.randn(2000, 3) * 0.3)).any()  # empty inside
    g = torch.Generator().manual_seed(2)
    n = 2000
    origins = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.8
    dirs = torch.randn(n, 3, generator=g)
    if start == "outside":
        origins = origins / origins.norm(dim=-1, keepdim=True) * 3.0
        dirs = -origins + 0.5 * torch.randn(n, 3, generator=g)  # inwards, within ~45° of the centre
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    far = torch.full((n,), 1e3)
    plan = lin_disp_steps(torch.full((n,), 0.01), far, torch.full((n,), step), origins, dirs)
    calls = []

    def sigma_fn(ray, t):
        calls.append(ray.shape[0])
        return wall_sigma(origins[ray] + t[:, None] * dirs[ray])

    s = grid.sampling(
        origins, dirs, plan, torch.full((n,), 0.5), sigma_fn, step_world=step, t_end=far, early_stop_eps=1e-3
    )
    # Every ray meets the wall where it should and turns opaque there.
    counts = torch.bincount(s.ray, minlength=n)
    col = torch.arange(s.ray.shape[0]) - (torch.cumsum(counts, 0) - counts)[s.ray]
    m = int(counts.max())
    sig = torch.zeros(n, m).index_put((s.ray, col), s.sigma)
    dl = torch.ones(n, m).index_put((s.ray, col), s.delta)
    tt = torch.zeros(n, m).index_put((s.ray, col), s.t)
    w = compositing_weights(sig, dl)
    assert (w.sum(1) > 0.99).all()
    hit = origins + ((w * tt).sum(1) / w.sum(1))[:, None] * dirs
    assert ((hit.norm(dim=-1) > WALL[0] - 0.3) & (hit.norm(dim=-1) < WALL[1])).all()
    # Only samples near the wall (give or take the mask's dilation) are kept: the empty space
    # in front of it is masked.
    x = origins[s.ray] + s.t[:, None] * dirs[s.ray]
    assert ((x.norm(dim=-1) > 1.4) & (x.norm(dim=-1) < 3.5)).all()
    assert sum(calls) < 20 * n
    assert math.isfinite(float(s.delta.sum()))
