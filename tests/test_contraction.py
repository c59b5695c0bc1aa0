"""Scene contraction (pipeline/contraction.py): known points, a bounded and monotonic map with
an inverse, and sample plans that tile each ray, stay inside the contracted cube and keep
about one step apart there."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.contraction import (
    contract,
    even_steps,
    inner_box,
    lin_disp_steps,
    uncontract,
)


def test_known_points():
    inside = torch.tensor([[0.5, -0.2, 0.1], [1.0, -1.0, 1.0], [0.0, 0.0, 0.0]])
    assert torch.equal(contract(inside), inside)  # the inner box is kept exactly
    # L∞: ‖(4, 2, 0)‖∞ = 4 -> (2 − 1/4) · (4, 2, 0) / 4
    assert torch.allclose(contract(torch.tensor([[4.0, 2.0, 0.0]])), torch.tensor([[1.75, 0.875, 0.0]]))
    # L2 (Mip-NeRF 360): ‖(3, 4, 0)‖ = 5 -> (2 − 1/5) · (0.6, 0.8, 0)
    assert torch.allclose(contract(torch.tensor([[3.0, 4.0, 0.0]]), ord=2), torch.tensor([[1.08, 1.44, 0.0]]))
    assert torch.allclose(uncontract(torch.tensor([[1.75, 0.875, 0.0]])), torch.tensor([[4.0, 2.0, 0.0]]))


@pytest.mark.parametrize("ord", [math.inf, 2])
def test_all_of_space_lands_inside_the_cube_of_side_4(ord):
    torch.manual_seed(0)
    x = torch.randn(20000, 3) * torch.logspace(-2, 6, 20000)[:, None]  # from the centre to 1e6 away
    y = contract(x, ord=ord)
    assert torch.isfinite(y).all()
    assert y.abs().max() < 2.0
    # ... and in the shell exactly when outside the unit ball of the norm
    outside = torch.linalg.vector_norm(x, ord=ord, dim=-1) > 1.0
    assert torch.equal(torch.linalg.vector_norm(y, ord=ord, dim=-1) > 1.0, outside)


@pytest.mark.parametrize("ord", [math.inf, 2])
def test_contraction_is_monotonic_along_rays_from_the_centre(ord):
    torch.manual_seed(1)
    v = torch.randn(64, 3)
    s = torch.logspace(-2, 4, 400)
    norms = torch.linalg.vector_norm(contract(v[:, None] * s[None, :, None], ord=ord), ord=ord, dim=-1)
    assert (norms[:, 1:] > norms[:, :-1]).all()


@pytest.mark.parametrize("ord", [math.inf, 2])
def test_uncontract_inverts_contract(ord):
    torch.manual_seed(2)
    x = torch.randn(5000, 3, dtype=torch.float64) * torch.logspace(-1, 2, 5000, dtype=torch.float64)[:, None]
    assert torch.allclose(uncontract(contract(x, ord), ord), x, rtol=1e-9, atol=1e-12)
    y = (torch.rand(5000, 3, dtype=torch.float64) * 2 - 1) * 1.99
    y = y[torch.linalg.vector_norm(y, ord=ord, dim=-1) < 1.99]
    assert torch.allclose(contract(uncontract(y, ord), ord), y, atol=1e-9)


def test_the_inner_box_holds_the_cameras_and_the_scene_box():
    cams = np.array([[-4.0, 0.5, 1.0], [3.0, -3.5, 3.0], [0.0, 4.0, 0.2]])
    aabb = np.array([[-1.0, -1.0, -0.5], [1.0, 1.0, 0.5]])
    box = inner_box(cams, aabb, padding=0.1)
    assert np.all(box[0] < cams.min(0)) and np.all(box[1] > cams.max(0))
    assert np.all(box[0] <= aabb[0]) and np.all(box[1] >= aabb[1])
    assert np.allclose(box[1] - box[0], 1.2 * (np.maximum(cams.max(0), aabb[1]) - np.minimum(cams.min(0), aabb[0])))


def unbounded_plan(num_rays=500, step=0.02, far=1e3, seed=3):
    """Random rays from cameras inside the unit box, normalised coordinates."""
    torch.manual_seed(seed)
    origins = (torch.rand(num_rays, 3) * 2 - 1) * 0.9
    dirs = torch.randn(num_rays, 3)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    from pipeline.occupancy import ray_box

    t_exit = ray_box(origins, dirs, torch.tensor([[-1.0] * 3, [1.0] * 3]))[1]
    near = torch.full((num_rays,), 0.01)
    plan = lin_disp_steps(near, torch.full((num_rays,), far), torch.full((num_rays,), step), origins, dirs)
    return origins, dirs, t_exit, plan


def test_unbounded_samples_tile_the_ray_up_to_far_and_stay_in_the_cube():
    origins, dirs, t_exit, plan = unbounded_plan()
    n_max = int(plan.n.max())
    k = torch.arange(n_max + 1, dtype=torch.float32)[None].expand(plan.n.shape[0], -1)
    edges = plan.t_at(k)
    within = k <= plan.n[:, None]
    # Bin edges increase from near, the last one is far: the bins tile [near, far] exactly.
    assert torch.all((edges[:, 1:] > edges[:, :-1]) | ~within[:, 1:])
    assert torch.allclose(edges[:, 0], torch.full_like(edges[:, 0], 0.01))
    last = edges.gather(1, plan.n.long()[:, None])[:, 0]
    assert torch.allclose(last, torch.full_like(last, 1e3), rtol=1e-4)
    # Evenly spaced (the step) inside the box, as many bins as the box takes.
    lengths = edges[:, 1:] - edges[:, :-1]
    inside = k[:, 1:] <= plan.n_lin[:, None]
    assert torch.allclose(lengths[inside & within[:, 1:]], torch.tensor(0.02), atol=1e-5)
    assert torch.all(plan.n_lin >= torch.ceil((t_exit - 0.01) / 0.02))
    # Samples (mid-bin) contract into the cube, never onto its surface.
    mid = plan.t_at(k[:, :-1] + 0.5)
    y = contract(origins[:, None] + mid[..., None] * dirs[:, None])
    assert y[within[:, 1:]].abs().max() < 2.0


def test_unbounded_samples_keep_about_one_step_apart_in_contracted_space():
    origins, dirs, _, plan = unbounded_plan(step=0.02)
    k = torch.arange(int(plan.n.max()), dtype=torch.float32)[None].expand(plan.n.shape[0], -1)
    y = contract(origins[:, None] + plan.t_at(k + 0.5)[..., None] * dirs[:, None])
    gap = (y[:, 1:] - y[:, :-1]).abs().amax(-1)  # L∞ distance between neighbours
    both = k[:, 1:] < plan.n[:, None]
    # ‖d‖ = 1 so the L∞ gap inside is 0.02·‖d‖∞ ≤ 0.02; in the shell it may shrink (farther
    # out, where nothing needs resolving) but never exceeds a few steps.
    assert gap[both].max() < 3 * 0.02
    # ... and a ray takes at most 1/du bins outside the box, not thousands.
    assert torch.all(plan.n - plan.n_lin <= torch.ceil(1.0 / plan.du) + 1)
    assert int(plan.n.max()) < 400


def test_a_bounded_plan_is_the_even_steps_of_old():
    t0, t1, step = torch.tensor([2.0, 3.0, 5.0]), torch.tensor([4.0, 3.05, 4.0]), torch.tensor([0.5, 0.1, 0.5])
    plan = even_steps(t0, t1, step)
    assert plan.n.tolist() == [4, 1, 0] and not plan.outer
    k = torch.tensor([[0.5, 1.5], [0.5, 1.5], [0.5, 1.5]])
    assert torch.equal(plan.t_at(k), t0[:, None] + k * step[:, None])
