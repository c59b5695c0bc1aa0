"""The classic NeRF with ``occupancy: true``: even steps through the scene box, empty space
skipped by an occupancy mask, rays stopped once opaque (pipeline/models/nerf.py)."""

import io

import pytest
import torch
from model_fixtures import nerf
from torch import nn

from pipeline.checkpoint import model_from_state
from pipeline.dataset import load_split
from pipeline.metrics import mse_to_psnr
from pipeline.occupancy import ray_box
from pipeline.render import render_image
from pipeline.train import train

BOX = [[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]]
SMALL = dict(depth=3, width=32, skip=2, pe_freqs=4)


def occupancy_nerf(**overrides):
    return nerf(**{**SMALL, "occupancy": True, "occupancy_aabb": BOX, **overrides})


def rays_towards_the_box(count, seed=0):
    """(R, 3) origins on the +z side and unit-depth directions (norm > 1) through the box."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.tensor([[0.0, 0.0, 4.0]]).expand(count, -1).contiguous()
    dirs = torch.randn(count, 3, generator=g) * 0.25 + torch.tensor([0.0, 0.0, -1.0])
    dirs = dirs / -dirs[:, 2:3]  # unit depth, as pipeline.rays makes them
    return origins, dirs, torch.full((count,), 2.0), torch.full((count,), 6.0)


def test_an_empty_field_with_occupancy_renders_exactly_the_background():
    model = occupancy_nerf().eval()
    with torch.no_grad():
        model.field.head.bias[0] = -30.0  # softplus(-30) ~ 1e-13: alpha of a step is exactly 0 in float32
    origins, dirs, near, far = rays_towards_the_box(128)
    dirs[:8] = torch.tensor([1.0, 0.0, -1.0])  # these miss the box altogether: no sample at all
    with torch.no_grad():
        for background in (1.0, 0.0, torch.tensor([0.2, 0.5, 0.9])):
            out = model(origins, dirs, near, far, num_samples=0, perturb=False, background=background)
            assert torch.equal(out["rgb"], torch.as_tensor(background).expand(128, 3).float())
            assert torch.equal(out["acc"], torch.zeros(128))
            assert out["counts"][0] > 0  # the rays that cross the box were marched


def test_the_occupancy_march_renders_the_same_integral_as_dense_stratified_sampling():
    torch.manual_seed(0)
    fine_step = 0.002  # x the box diagonal: ~0.01 world units
    model = occupancy_nerf(occupancy_step=fine_step, occupancy_early_stop=1e-6).eval()
    plain = nerf(**SMALL).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if k.startswith("field.")})
    with torch.no_grad():
        for m in (model, plain):
            m.field.head.bias[0] = 0.5  # half-opaque through the box: every sample counts
    origins, dirs, near, far = rays_towards_the_box(96)
    t_in, t_out = ray_box(origins, dirs, torch.tensor(BOX))
    hit = t_out > t_in  # the rays through the box (the others are the empty-field test's)
    origins, dirs, near, far, t_in, t_out = (v[hit] for v in (origins, dirs, near, far, t_in, t_out))
    assert hit.sum() > 64
    with torch.no_grad():
        occ = model(origins, dirs, near, far, num_samples=0, perturb=False, background=1.0)
        # The plain model from box entry to box exit: outside it the occupancy model sees nothing.
        ref = plain(origins, dirs, t_in, t_out, num_samples=2048, perturb=False, background=1.0)
    assert 0.5 < float(ref["acc"].mean()) < 0.98  # neither empty nor opaque: the test can tell
    assert torch.allclose(occ["acc"], ref["acc"], atol=5e-3), (occ["acc"] - ref["acc"]).abs().max()
    assert torch.allclose(occ["rgb"], ref["rgb"], atol=5e-3), (occ["rgb"] - ref["rgb"]).abs().max()
    assert torch.allclose(occ["depth"] / occ["acc"], ref["depth"] / ref["acc"], rtol=5e-3)


def ball_field(model, centre, radius, density=50.0):
    """Replace the model's field by a solid ball (density inside, 0 outside), grey everywhere."""
    centre = torch.tensor(centre)

    def query(points, dirs=None, field=None):
        inside = (points - centre).norm(dim=-1) < radius
        sigma = torch.where(inside, density, 0.0) + 0.0 * model.field.head.bias[0]  # keeps a graph
        return sigma, torch.full((*points.shape[:-1], 3), 0.5)

    model.query = query
    return model


def test_after_a_mask_update_no_sample_lies_outside_the_dilated_occupied_region():
    centre, radius = [0.5, 0.0, 0.0], 0.2
    model = ball_field(occupancy_nerf(occupancy_resolution=32, occupancy_steps=[1], occupancy_every=0), centre, radius)
    g = torch.Generator().manual_seed(1)
    # Rays from the +z side aimed all over the box, so many pass beside the ball.
    targets = (torch.rand(2000, 3, generator=g) * 2 - 1) * 1.2
    origins = torch.tensor([[0.0, 0.0, 4.0]]).expand(2000, -1).contiguous()
    dirs = (targets - origins) / (origins[:, 2:3] - targets[:, 2:3])
    near, far = torch.full((2000,), 2.0), torch.full((2000,), 6.0)

    def samples():
        s = model.march(origins, dirs, near, far, torch.full((2000,), 0.5))
        return torch.addcmul(origins[s.ray], s.t[:, None], dirs[s.ray]), s

    before, _ = samples()
    model.after_step(0, None)  # occupancy_steps [1]: the update after the first step
    assert not model.estimator.occupancy.all()
    after, s = samples()
    cell = 3.0 / (32 - 1)
    # Occupied points lie within the radius (+ half a cell: a point near the surface); dilation
    # adds one point, a lookup rounds to the nearest point: 2 cells more, per axis.
    reach = radius + 2.5 * cell
    outside = ((after - torch.tensor(centre)).abs() > reach).any(dim=-1)
    assert int(outside.sum()) == 0, f"{int(outside.sum())} of {after.shape[0]} samples outside the occupied region"
    assert 0 < after.shape[0] < before.shape[0] / 20, (after.shape[0], before.shape[0])
    # ... and the rays still see the ball: opaque through its middle, empty beside it.
    out = model(origins, dirs, near, far, num_samples=0, perturb=False, background=1.0)
    along = nn.functional.normalize(dirs, dim=-1)
    to_centre = torch.tensor(centre) - origins
    miss = torch.linalg.cross(along, to_centre, dim=-1).norm(dim=-1)  # (R,) distance of the centre from the ray
    through = miss < 0.5 * radius
    beside = miss > reach * 3**0.5  # clear of the occupied cube around the ball
    assert through.sum() > 5 and torch.all(out["acc"][through] > 0.99)
    assert beside.sum() > 100 and torch.all(out["acc"][beside] == 0)


def round_trip(model):
    buffer = io.BytesIO()
    torch.save({"model_name": "nerf", "model_spec": model.spec(), "model": model.state_dict()}, buffer)
    buffer.seek(0)
    return model_from_state(torch.load(buffer, weights_only=True)).eval()


def test_an_occupancy_model_renders_the_same_after_a_checkpoint_round_trip_and_old_specs_load():
    torch.manual_seed(0)
    model = occupancy_nerf(view_dependence=True, occupancy_resolution=24, occupancy_step=0.02, occupancy_threshold=0.05)
    with torch.no_grad():  # a density that varies across the box, so the mask is partial
        model.field.sigma_head.weight *= 20.0
        model.field.sigma_head.bias[0] = -3.0
    model.update_mask()
    assert 0 < model.estimator.occupancy.float().mean() < 1  # a real, partial mask
    model.eval()
    loaded = round_trip(model)
    assert torch.equal(loaded.estimator.occupancy, model.estimator.occupancy)
    assert loaded.spec() == model.spec()
    origins, dirs, near, far = rays_towards_the_box(256)
    with torch.no_grad():
        a = model(origins, dirs, near, far, num_samples=0, perturb=False, background=1.0)
        b = loaded(origins, dirs, near, far, num_samples=0, perturb=False, background=1.0)
    for key in ("rgb", "depth", "acc"):
        assert torch.equal(a[key], b[key]), key

    # A checkpoint from before occupancy: its spec has none of the new keys.
    old = nerf(**SMALL).eval()
    spec = {k: v for k, v in old.spec().items() if not k.startswith("occupancy")}
    state = {"model_name": "nerf", "model_spec": spec, "model": old.state_dict()}
    rebuilt = model_from_state(state).eval()
    assert rebuilt.estimator is None and not rebuilt.spec()["occupancy"]
    with torch.no_grad():
        a = old(origins, dirs, near, far, num_samples=16, perturb=False, background=1.0)
        b = rebuilt(origins, dirs, near, far, num_samples=16, perturb=False, background=1.0)
    assert torch.equal(a["rgb"], b["rgb"])


def test_occupancy_refuses_fine_samples_naming_both_keys():
    with pytest.raises(ValueError, match="fine_samples.*occupancy"):
        occupancy_nerf(fine_samples=8)


def psnr_on_training_views(model_path, data, settings):
    state = torch.load(model_path, weights_only=True)
    model = model_from_state(state).eval()
    split = load_split(data, "train", 1, settings["background"], settings["near"], settings["far"])
    errors = []
    for i in range(len(split)):
        out = render_image(
            model, split.height, split.width, split.K[i], split.c2w[i], split.near, split.far,
            num_samples=settings["evaluate"]["samples"], background=1.0,
        )  # fmt: skip
        errors.append(torch.mean((out["rgb"] - split.images[i]) ** 2))
    return mse_to_psnr(float(torch.stack(errors).mean())), model


def test_a_short_training_run_with_occupancy_beats_its_untrained_psnr(synthetic_dataset, tmp_path, tiny_settings):
    # Steps of 0.04 x the diagonal: ~20 samples a ray through the box, as the tiny run's 16 stratified ones.
    common = [
        "nerf.occupancy=true",
        "nerf.occupancy_steps=[20, 40]",
        "nerf.occupancy_resolution=16",
        "nerf.occupancy_step=0.04",
    ]
    untrained = tiny_settings(*common, "train.iterations=0")
    train(synthetic_dataset, tmp_path / "untrained", untrained, progress=False)
    settings = tiny_settings(*common, "train.iterations=60")
    summary = train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    assert summary["iterations"] == 60
    before, _ = psnr_on_training_views(tmp_path / "untrained" / "model.pt", synthetic_dataset, untrained)
    after, model = psnr_on_training_views(tmp_path / "run" / "model.pt", synthetic_dataset, settings)
    assert model.spec()["occupancy"] and model.spec()["occupancy_aabb"] == BOX  # the scene box
    assert after > before + 1.0, (before, after)
