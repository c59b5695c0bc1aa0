"""The fast model (model: tensorf): it learns, its occupancy mask never hides the object,
its grown checkpoints round-trip with weights_only=True, and it runs through train + evaluate."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from model_fixtures import tensorf

from pipeline import PipelineError
from pipeline.cameras import focal_from_fov, orbit_poses
from pipeline.checkpoint import load_state, model_from_state
from pipeline.evaluate import evaluate
from pipeline.fields.vm import GRID_READ_SPLIT, grid_read, resolution_for
from pipeline.metrics import mse_to_psnr
from pipeline.models import MODELS, TensoRF
from pipeline.occupancy import packed_to_padded, ray_box
from pipeline.rays import get_rays
from pipeline.render import render_samples, transmittance
from pipeline.sampling import stratified_samples
from pipeline.train import train

SMALL = dict(density_rank=4, app_rank=4, app_dim=8, feat_pe=0, view_pe=0, mlp_width=16, march_block=32)
BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def camera_rays(num_views: int, size: int, radius: float = 3.0):
    """Rays (R, 3) of ``num_views`` size×size cameras on an orbit looking at the origin."""
    f = focal_from_fov(size, 0.8)
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    origins, dirs = [], []
    for pose in orbit_poses(num_views, radius, 30.0):
        o, d = get_rays(size, size, K, torch.from_numpy(pose).float())
        origins.append(o.reshape(-1, 3))
        dirs.append(d.reshape(-1, 3))
    return torch.cat(origins), torch.cat(dirs)


def sphere_images(origins, dirs, near=1.0, far=5.0):
    """Ground truth by the classic compositing: a dense sphere (r 0.6) coloured by its normal."""
    t = stratified_samples(
        torch.full((origins.shape[0],), near), torch.full((origins.shape[0],), far), 256, perturb=False
    )
    pts = origins[:, None] + t[..., None] * dirs[:, None]
    r = pts.norm(dim=-1)
    sigma = torch.where(r < 0.6, 40.0, 0.0)
    rgb = 0.5 + 0.5 * pts / r.clamp(min=1e-6)[..., None]
    return render_samples(sigma, rgb, t, dirs, far, background=1.0)["rgb"]


def render(model, origins, dirs, near=1.0, far=5.0, chunk=2048):
    with torch.no_grad():
        parts = []
        for i in range(0, origins.shape[0], chunk):
            o, d = origins[i : i + chunk], dirs[i : i + chunk]
            n = torch.full((o.shape[0],), near)
            parts.append(model(o, d, n, n * 0 + far, num_samples=0, perturb=False, background=1.0)["rgb"])
        return torch.cat(parts)


def test_helpers_by_hand():
    assert resolution_for(1000, torch.tensor([[0.0, 0, 0], [1.0, 2.0, 4.0]])) == [5, 10, 20]
    t_in, t_out = ray_box(
        torch.tensor([[0.0, 0.0, 5.0], [3.0, 3.0, 5.0]]),
        torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]),
        torch.tensor(BOX),
    )
    assert t_in[0] == 4.0 and t_out[0] == 6.0 and t_out[1] <= t_in[1]  # the second ray misses
    col, longest = packed_to_padded(torch.tensor([1, 1, 1, 3]))
    assert col.tolist() == [0, 1, 2, 0] and longest == 3


def fit(model: TensoRF, origins, dirs, target, steps: int, grow: bool = False) -> torch.optim.Optimizer:
    """``steps`` Adam steps on random batches of 256 of the rays (with ``grow``, the model's own
    grid growth and mask updates after each); returns the optimizer."""
    optimizer = torch.optim.Adam(model.param_groups(1.0))
    for step in range(steps):
        idx = torch.randint(0, origins.shape[0], (256,))
        n = torch.full((256,), 1.0)
        out = model(origins[idx], dirs[idx], n, n + 4.0, num_samples=0, perturb=True, background=1.0)
        loss = model.loss(out, target[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if grow:
            model.after_step(step, optimizer)
    return optimizer


@pytest.mark.parametrize("decoder", ["mlp", "sh"])
def test_the_field_overfits_a_small_synthetic_scene(decoder):
    torch.manual_seed(0)
    origins, dirs = camera_rays(6, 16)
    target = sphere_images(origins, dirs)
    model = tensorf(
        BOX, [16, 16, 16], step_ratio=1.0, decoder=decoder, **{**SMALL, "density_rank": 8, "app_rank": 8, "app_dim": 27}
    )
    before = mse_to_psnr(torch.mean((render(model, origins, dirs) - target) ** 2).item())
    fit(model, origins, dirs, target, steps=160)
    after = mse_to_psnr(torch.mean((render(model, origins, dirs) - target) ** 2).item())
    assert before < 14.0  # untrained: an empty white box, the sphere missing
    assert after > 24.0 and after > before + 10.0, (before, after)


def box_model(half: tuple[float, float, float] | None = None, **kw) -> TensoRF:
    """A field that is exactly a box |x| ≤ 0.4, |y| ≤ 0.3, |z| ≤ 0.5 (or ``half``) of σ =
    softplus(10) ≈ 10 (α ≈ 0.2 per step: rays cross several samples before they turn opaque) in
    near-empty space (σ ≈ 5e-5): one rank-1 plane·line pair, indicator × indicator."""
    hx, hy, hz = half or (0.4, 0.3, 0.5)
    model = tensorf(BOX, [41, 41, 41], density_scale=1.0, **{**SMALL, **kw})
    axis = torch.linspace(-1.0, 1.0, 41)
    ind = lambda half: (axis.abs() <= half + 1e-6).float()  # noqa: E731
    with torch.no_grad():
        for p in model.field.density.parameters():
            p.zero_()
        # Plane 0 spans (x, y), stored as (1, r, res_y, res_x); line 0 runs along z.
        model.field.density.planes[0][0, 0] = 20.0 * ind(hy)[:, None] * ind(hx)[None, :]
        model.field.density.lines[0][0, 0, :, 0] = ind(hz)
    return model


def test_the_occupancy_mask_keeps_every_sample_of_a_known_object():
    torch.manual_seed(0)
    model = box_model()
    half = torch.tensor([0.4, 0.3, 0.5])
    assert not model.update_mask(shrink=False)
    inside = (torch.rand(20000, 3) * 2 - 1) * half
    assert model.occupied(inside).all()
    far = torch.rand(20000, 3) * 2 - 1
    far = far[((far.abs() - half) > 0.15).any(-1)]  # > 2 voxels outside the object
    assert far.shape[0] > 10000 and not model.occupied(far).any()  # empty space is skipped
    assert model.update_mask(shrink=True)  # the box shrinks ...
    lo, hi = model.aabb
    assert torch.all(lo <= -half) and torch.all(hi >= half)  # ... but still holds the object
    assert torch.all(lo > -0.6) and torch.all(hi < 0.6)
    assert model.occupied(inside).all()

    # Every sample the exact, dense computation sees before its ray turns opaque survives the march.
    origins, dirs = camera_rays(4, 24)
    n = origins.shape[0]
    t_in, t_out = ray_box(origins, dirs, model.aabb)
    t0, t1 = torch.clamp(t_in, min=1.0), torch.clamp(t_out, max=5.0)
    step_t = model.step_size() / dirs.norm(dim=-1)
    offset = torch.full((n,), 0.5)
    samples = model.march(origins, dirs, torch.full((n,), 1.0), torch.full((n,), 5.0), offset)
    kept = set(zip(samples.ray.tolist(), samples.k.tolist()))
    steps = int(torch.ceil(((t1 - t0) / step_t).max()))
    ks = torch.arange(steps)
    t = t0[:, None] + (ks + 0.5) * step_t[:, None]
    pts = origins[:, None] + t[..., None] * dirs[:, None]
    live = (t < t1[:, None]) & (t_out > t_in)[:, None]
    with torch.no_grad():
        sigma = torch.where(live, model.sigma(pts.reshape(-1, 3)).reshape(n, steps), 0.0)
    trans = transmittance(sigma, torch.full_like(sigma, model.step_size()))
    must = live & ((pts.abs() <= half).all(-1)) & (trans > 10 * model.spec()["early_stop"])
    rows, cols = torch.nonzero(must, as_tuple=True)
    assert rows.numel() > 500
    missing = [(r, c) for r, c in zip(rows.tolist(), cols.tolist()) if (r, c) not in kept]
    assert not missing
    # ... and the rays render as they do with the same box but no mask and no early stop.
    exact = TensoRF(**{**model.spec(), "mask_resolution": None, "early_stop": 1e-9})
    exact.load_state_dict({k: v for k, v in model.state_dict().items() if k != "estimator.occupancy"}, strict=False)
    assert not exact.has_mask
    error = (render(exact, origins, dirs) - render(model, origins, dirs)).abs().max().item()
    assert error < 2e-3, error


def roundtrip(model: TensoRF) -> TensoRF:
    state = {"model_name": model.name, "model_spec": model.spec(), "model": model.state_dict()}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return model_from_state(torch.load(buffer, weights_only=True))


def test_checkpoints_round_trip_after_growth_and_mask():
    torch.manual_seed(0)
    origins, dirs = camera_rays(4, 12)
    target = sphere_images(origins, dirs)
    model = tensorf(
        BOX, [12, 12, 12], init_voxels=12**3, final_voxels=20**3, upsample_steps=[6], mask_steps=[4], **SMALL
    )
    optimizer = fit(model, origins, dirs, target, steps=8, grow=True)
    spec = model.spec()
    assert spec["resolution"] != [12, 12, 12] and spec["mask_resolution"] != [1, 1, 1]
    assert model.has_mask and model.aabb.tolist() == spec["aabb"]
    # The optimizer holds the grown tensors, not the ones they replaced.
    held = {id(p) for g in optimizer.param_groups for p in g["params"]}
    assert all(id(p) in held for p in model.parameters())

    loaded = roundtrip(model)
    assert loaded.spec() == spec
    assert torch.equal(loaded.estimator.occupancy, model.estimator.occupancy)
    assert torch.equal(render(loaded, origins, dirs), render(model, origins, dirs))
    # Eval mode reads density from one precomputed trilinear volume: the same field.
    assert torch.allclose(render(loaded.eval(), origins, dirs), render(model, origins, dirs), atol=1e-5)
    # A resumed optimizer state fits the rebuilt model's parameter groups.
    resumed = torch.optim.Adam(loaded.param_groups(1.0))
    resumed.load_state_dict(optimizer.state_dict())
    # Checkpoints from before the estimator module kept the mask under "occupancy": they load.
    old = {("occupancy" if k == "estimator.occupancy" else k): v for k, v in model.state_dict().items()}
    older = TensoRF(**spec)
    older.load_state_dict(old)
    assert torch.equal(older.estimator.occupancy, model.estimator.occupancy)
    # ... and from before the field module (pipeline.fields.vm) and the faint_steps key: they
    # rebuild as they were (keys moved under "field.", legacy_spec's faint_steps 0).
    flat = {k.removeprefix("field."): v for k, v in old.items()}
    legacy = {k: v for k, v in spec.items() if k not in ("faint_steps", "faint")}
    oldest = model_from_state({"model_name": "tensorf", "model_spec": legacy, "model": flat})
    assert torch.equal(render(oldest, origins, dirs), render(model, origins, dirs))


def test_registered_and_built_from_settings(tiny_settings):
    settings = tiny_settings("model=tensorf")
    assert MODELS["tensorf"] is TensoRF
    model = TensoRF.from_settings(settings, torch.tensor(BOX))
    assert model.spec()["aabb"] == BOX
    assert math.prod(model.spec()["resolution"]) == pytest.approx(settings["tensorf"]["init_voxels"], rel=0.1)


TINY_TENSORF = [
    "model=tensorf",
    "tensorf.init_voxels=4096",
    "tensorf.final_voxels=13824",
    "tensorf.upsample_steps=[6]",
    "tensorf.mask_steps=[8, 16]",
    "tensorf.density_rank=4",
    "tensorf.app_rank=4",
    "tensorf.app_dim=8",
    "tensorf.mlp_width=16",
    "train.batch_rays=256",
    "train.log_every=5",
    "train.checkpoint_every=10",
]


def test_train_resume_and_evaluate_on_a_tiny_dataset(synthetic_dataset, tmp_path, tiny_settings):
    settings = tiny_settings(*TINY_TENSORF, "train.iterations=20")
    seen = []
    summary = train(
        synthetic_dataset,
        tmp_path / "run",
        settings,
        progress=False,
        on_log=lambda step, seconds, model: seen.append((step, model.spec()["resolution"])),
    )
    assert summary["iterations"] == 20 and summary["model"] == "tensorf"
    assert seen[0][1] == [16, 16, 16] and seen[-1][1] != [16, 16, 16]  # it grew (and shrank)
    state = load_state(tmp_path / "run" / "model.pt")
    assert state["model_name"] == "tensorf" and state["model_spec"]["mask_resolution"] != [1, 1, 1]

    metrics = evaluate(tmp_path / "run" / "model.pt", synthetic_dataset, tmp_path / "res", settings, progress=False)
    saved = json.loads((tmp_path / "res" / "metrics.json").read_text())
    assert saved["model"] == "tensorf" and saved["num_views"] == 2
    # The metrics say how it sampled: fixed steps through the grid, not evaluate.samples per ray.
    assert saved["samples_per_ray"] is None and saved["step_size"] > 0
    assert all(math.isfinite(v["psnr"]) for v in metrics["per_view"])


def test_an_interrupted_run_resumes_a_grown_model(synthetic_dataset, tmp_path, tiny_settings, capsys):
    def stop(step, seconds, model):
        if step == 20:
            raise KeyboardInterrupt

    settings = tiny_settings(*TINY_TENSORF, "train.iterations=30")
    with pytest.raises(KeyboardInterrupt):
        train(synthetic_dataset, tmp_path / "run", settings, progress=False, on_log=stop)
    saved = load_state(tmp_path / "run" / "checkpoints" / "last.pt")  # written at step 10
    assert saved["step"] == 10 and saved["model_spec"]["resolution"] != [16, 16, 16]
    summary = train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    assert "resuming from" in capsys.readouterr().out
    assert summary["iterations"] == 30


def ceiling_model(**kw) -> TensoRF:
    """An unbounded field (inner box BOX) that is near-empty (σ ≈ 5e-5) except for a "ceiling":
    the slab 1.6 ≤ z' ≤ 1.8 of contracted space (σ = softplus(25) ≈ 25), which straight above
    the centre is world height 1/(2 − 1.6) = 2.5 to 5, beyond the inner box. One rank-1 pair:
    a constant (x, y) plane times an indicator line along z."""
    res = 41
    model = tensorf(BOX, [res] * 3, density_scale=1.0, unbounded=True, **{**SMALL, **kw})
    axis = torch.linspace(-1.0, 1.0, res)  # grid coordinates: contracted / 2
    with torch.no_grad():
        for p in model.field.density.parameters():
            p.zero_()
        model.field.density.planes[0][0, 0] = 35.0
        model.field.density.lines[0][0, 0, :, 0] = ((axis >= 0.8 - 1e-6) & (axis <= 0.9 + 1e-6)).float()
    return model


def inner_speck_model(**kw) -> TensoRF:
    """An unbounded field, near-empty but for a speck a few grid points wide inside the inner box,
    at world (0.5, 0.2, −0.3) (there grid coordinates are contracted / 2 = world / 2): the
    contracted march's even bins skip the empty space before it."""
    model = tensorf(BOX, [41] * 3, density_scale=1.0, unbounded=True, **{**SMALL, **kw})
    axis = torch.linspace(-1.0, 1.0, 41)
    near = lambda c: ((axis - c).abs() <= 0.05 + 1e-6).float()  # noqa: E731
    with torch.no_grad():
        for p in model.field.density.parameters():
            p.zero_()
        model.field.density.planes[0][0, 0] = 20.0 * near(0.1)[:, None] * near(0.25)[None, :]  # (y, x)
        model.field.density.lines[0][0, 0, :, 0] = near(-0.15)  # z
    return model


def inner_speck_rays(n: int = 3000):
    """Rays from around (−0.6, −0.4, 0.4), ~14 mask points from :func:`inner_speck_model`'s
    speck, aimed within ±0.12 of it, each at its own offset."""
    g = torch.Generator().manual_seed(5)
    origins = torch.tensor([-0.6, -0.4, 0.4]) + (torch.rand(n, 3, generator=g) * 2 - 1) * 0.2
    dirs = torch.tensor([0.5, 0.2, -0.3]) + (torch.rand(n, 3, generator=g) * 2 - 1) * 0.12 - origins
    return origins, dirs / dirs.norm(dim=-1, keepdim=True), torch.rand(n, generator=g)


def up_and_down_rays(n: int = 400):
    """Rays from points near the centre, half within 20° of straight up, half of straight down."""
    g = torch.Generator().manual_seed(0)
    origins = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.3
    tilt = (torch.rand(n, 2, generator=g) * 2 - 1) * 0.25
    z = torch.where(torch.arange(n) < n // 2, 1.0, -1.0)
    dirs = torch.cat([tilt, z[:, None]], dim=1)
    return origins, dirs / dirs.norm(dim=-1, keepdim=True), z > 0


def render_rays(model, origins, dirs):
    with torch.no_grad():
        n = torch.full((origins.shape[0],), 0.05)
        return model(origins, dirs, n, n + 4.0, num_samples=0, perturb=False, background=1.0)


def test_an_unbounded_field_renders_what_lies_beyond_its_inner_box():
    model = ceiling_model()
    assert model.keep_rays is None  # no ray is dropped for missing a box
    origins, dirs, up = up_and_down_rays()
    for masked in (False, True):
        out = render_rays(model, origins, dirs)
        # Up: opaque at the ceiling, far beyond the box and beyond the ray's given far (4.05).
        hit = origins[up] + out["depth"][up, None] / out["acc"][up, None] * dirs[up]
        assert (out["acc"][up] > 0.99).all()
        assert (hit[:, 2] > 2.4).all() and (hit[:, 2] < 5.0).all(), hit[:, 2]
        # Down: nothing there (the faint start density over the few hundred steps to the far
        # end: every step, however much space it spans, counts one step); the rays end on black,
        # not on the background colour asked for.
        assert (out["acc"][~up] < 0.01).all()
        assert (out["rgb"][~up] < 0.01).all()
        if not masked:
            exact = out
            assert not model.update_mask()  # the box never changes ...
            assert model.has_mask and model.spec()["mask_aabb"] == [[-2.0] * 3, [2.0] * 3]  # ... the mask is contracted
    # The mask hides nothing that shows: same colours, same depths.
    assert (out["rgb"] - exact["rgb"]).abs().max() < 2e-3
    assert (out["depth"][up] - exact["depth"][up]).abs().max() < 0.05
    # It holds the ceiling, world height 2.5 to 5 above the centre, and not the empty box.
    assert model.occupied(torch.tensor([[0.0, 0.0, 3.0], [1.0, -1.0, 4.0]])).all()
    assert not model.occupied(torch.rand(500, 3) * 1.6 - 0.8).any()
    # The mask skips empty space: rays going up keep samples near the ceiling only, rays
    # going down none.
    s = model.march(origins, dirs, torch.full((400,), 0.05), torch.full((400,), 4.05), torch.full((400,), 0.5))
    x = origins[s.ray] + s.t[:, None] * dirs[s.ray]
    assert s.ray.numel() > 0 and up[s.ray].all() and (x[:, 2] > 1.5).all()


def test_training_shows_a_random_colour_where_an_unbounded_field_lets_light_through():
    """random_background: in training (perturb) the light a ray does not absorb lands on a
    random colour per ray, so a field cannot fit a photo with translucent fog over black; the
    ceiling's opaque rays show the same colour either way, and a render ends on that colour's
    mean, 0.5 grey (black without the random colour)."""
    origins, dirs, up = up_and_down_rays()
    n = torch.full((origins.shape[0],), 0.05)
    torch.manual_seed(0)
    plain_model = ceiling_model(random_background=False)
    plain = plain_model(origins, dirs, n, n + 4.0, num_samples=0, perturb=True)
    for random in (True, False):
        torch.manual_seed(0)  # the same colour network as `plain`'s
        model = ceiling_model(random_background=random)
        out = model(origins, dirs, n, n + 4.0, num_samples=0, perturb=True, background=1.0)
        down = out["rgb"][~up].detach()
        if random:
            # Nothing below: each ray down shows its own uniform random colour.
            assert down.std(0).min() > 0.2 and (down.mean(0) - 0.5).abs().max() < 0.1, down.mean(0)
        else:
            assert (down < 0.01).all()
        # Up: the ceiling absorbs > 99 % of the light, so at most 1 % of a colour shows behind it.
        assert (out["rgb"][up] - plain["rgb"][up]).abs().max() < 0.01
        rendered = render_rays(model, origins, dirs)["rgb"]
        assert ((rendered[~up] - (0.5 if random else 0.0)).abs() < 0.01).all()
        assert (rendered[up] - render_rays(plain_model, origins, dirs)["rgb"][up]).abs().max() < 0.01


def test_a_capture_split_chooses_the_unbounded_field(tiny_settings):
    from pipeline.dataset import Split

    poses = torch.from_numpy(orbit_poses(5, 3.0, 30.0)).float()
    scene = Split(
        images=torch.zeros(5, 4, 4, 3),
        c2w=poses,
        K=torch.eye(3).expand(5, 3, 3),
        names=["a"] * 5,
        near=0.5,
        far=8.0,
        aabb=torch.tensor(BOX),
        unbounded=True,
    )
    settings = tiny_settings("model=tensorf")
    model = TensoRF.from_settings(settings, scene.aabb, scene=scene)
    spec = model.spec()
    assert spec["unbounded"] and spec["num_images"] == 5 and spec["appearance_dim"] == 8 and model.per_image
    assert spec["faint_steps"] == 100 and spec["faint"] and spec["weight_threshold"] == 1e-3
    assert spec["distortion_weight"] > 0 and spec["tv_weight"] > 0 and spec["random_background"]
    lo, hi = torch.tensor(spec["aabb"])
    centres = poses[:, :3, 3]
    assert (centres > lo).all() and (centres < hi).all()  # the cameras are in the inner box
    scene.unbounded = False
    bounded = TensoRF.from_settings(settings, scene.aabb, scene=scene).spec()
    assert not bounded["unbounded"] and bounded["aabb"] == BOX and bounded["appearance_dim"] == 0
    assert bounded["weight_threshold"] == 1e-3 and bounded["faint_steps"] == 0 and not bounded["faint"]
    assert bounded["distortion_weight"] == bounded["tv_weight"] == 0
    assert not bounded["random_background"]
    with pytest.raises(PipelineError, match="random_background: true is for unbounded scenes"):
        TensoRF.from_settings(tiny_settings("model=tensorf", "tensorf.random_background=true"), scene.aabb, scene=scene)
    forced = TensoRF.from_settings(
        tiny_settings("model=tensorf", "tensorf.unbounded=true", "tensorf.appearance_dim=0"), scene.aabb, scene=scene
    ).spec()
    assert forced["unbounded"] and forced["appearance_dim"] == 0


def test_the_regularisers_of_unbounded_scenes_add_what_they_say():
    """distortion_weight × mean distortion and tv_weight × the planes' total variation, each on
    top of the plain loss; the distortion of a ray whose weight sits in one spot is lower than
    of one whose weight is spread out."""
    from pipeline.render import distortion

    origins, dirs, _ = up_and_down_rays(64)
    target = torch.rand(64, 3)
    n = torch.full((64,), 0.05)

    def loss_with(**weights):
        torch.manual_seed(0)
        model = ceiling_model(**weights)
        out = model(origins, dirs, n, n + 4.0, num_samples=0, perturb=False, background=1.0)
        return model, out, model.loss(out, target)

    _, plain_out, plain = loss_with()
    assert "distortion" not in plain_out
    model, out, loss = loss_with(distortion_weight=0.5)
    assert torch.allclose(loss - plain, 0.5 * out["distortion"].mean(), atol=1e-6)
    assert out["distortion"][:32].mean() > 0  # the rays up meet the ceiling
    model, out, loss = loss_with(tv_weight=2.0)
    assert torch.allclose(loss - plain, 2.0 * (model.field.density.tv() + model.field.appearance.tv()), atol=1e-6)
    # TV by hand: planes that rise by 1 per point along one axis, flat along the other.
    from pipeline.fields.vm import VMGrid

    grid = VMGrid([1, 1, 1], [3, 3, 3])
    with torch.no_grad():
        for p in grid.planes:
            p.copy_(torch.arange(3.0).expand(1, 1, 3, 3))
    assert torch.allclose(grid.tv(), torch.tensor(3 * 0.02 * (1.0 + 0.0)))
    # The O(N) form equals the definition's double sum.
    w, pos = torch.rand(5, 7) / 7, torch.sort(torch.rand(5, 7), dim=1).values
    pairs = (w[:, :, None] * w[:, None, :] * (pos[:, :, None] - pos[:, None, :]).abs()).sum((1, 2))
    assert torch.allclose(distortion(w, pos, torch.full_like(pos, 0.1)), pairs + (w**2 * 0.1).sum(1) / 3, atol=1e-6)
    s = torch.linspace(0, 1, 10)[None]
    compact = torch.zeros(1, 10).index_fill(1, torch.tensor([4]), 0.9)
    spread = torch.full((1, 10), 0.09)
    assert distortion(compact, s, torch.full_like(s, 0.1)) < distortion(spread, s, torch.full_like(s, 0.1))


@pytest.mark.parametrize("dims", [2, 3])
def test_a_split_grid_read_equals_one_grid_sample_with_its_gradient(dims):
    """grid_read reads the points as several batch items (all cores busy on a CPU): the same
    values as one grid_sample call, in point order, and the same gradient to rounding."""
    torch.manual_seed(0)
    shape = (1, 5) + (7, 6, 9)[3 - dims :]
    points = GRID_READ_SPLIT * 256 * 3 + 5  # split, with padding
    grid = torch.randn(shape, requires_grad=True)
    coords = torch.rand(points, dims) * 2.2 - 1.1  # a few outside [-1, 1] (zero padding)
    weights = torch.randn(5, points)
    split = grid_read(grid, coords)
    (g_split,) = torch.autograd.grad((split * weights).sum(), grid)
    plain = F.grid_sample(
        grid, coords.reshape(1, -1, *[1] * (dims - 1), dims), mode="bilinear", align_corners=True
    ).reshape(5, -1)
    (g_plain,) = torch.autograd.grad((plain * weights).sum(), grid)
    assert split.shape == (5, points)
    assert torch.equal(split, plain)
    assert torch.allclose(g_split, g_plain, atol=1e-4)


def test_a_vm_grids_gridpoint_reader_gives_its_features_at_those_points():
    """VMGrid.gridpoint_reader (what a bake stores): at every grid point of a grid with
    non-square planes and ranks apart, the components features() reads there, in its order."""
    from pipeline.fields import vm

    torch.manual_seed(0)
    grid = vm.VMGrid([5, 3, 4], [9, 6, 7])
    ijk = torch.stack(torch.meshgrid(*[torch.arange(n) for n in (9, 6, 7)], indexing="ij"), -1).reshape(-1, 3)
    at = ijk.float() * (2.0 / torch.tensor([8.0, 5.0, 6.0])) - 1.0  # their grid coordinates
    with torch.no_grad():
        expected = grid.features(at)
    got = grid.gridpoint_reader()(ijk)
    assert got.shape == (9 * 6 * 7, 12) and expected.abs().min() > 0
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-5)


def test_the_compiled_plane_line_reads_are_grid_samples_with_its_gradient(monkeypatch):
    """On the CPU a VM grid reads its planes and lines in pipeline.fields.vm_cpu's loops: the
    products and their gradients (planes and lines, through both the summed density and the
    appearance features) are grid_sample's to rounding, points outside [−1, 1] reading zero;
    the gradients are the same bits on one thread and on three."""
    from pipeline.fields import vm

    torch.manual_seed(0)
    grid = vm.VMGrid([5, 3, 4], [9, 6, 7])  # non-square planes, ranks apart
    x = torch.rand(4000, 3) * 2.3 - 1.15  # some outside [-1, 1]: within a spacing, partly zero padding
    x[:3] = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [1.0, -1.0, 0.0]])  # on the edges
    far = torch.rand(100, 3) * 0.1 + 1.45  # more than a grid spacing (2/5 at most) outside on every axis
    x[-100:] = far * torch.randint(0, 2, (100, 3)).mul(2).sub(1)
    w_sum, w_feat = torch.randn(4000), torch.randn(4000, 12)

    def read(compiled: bool, threads: int = 1):
        monkeypatch.setattr(vm, "COMPILED_READS", compiled)
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            products = grid.products(x)
            loss = (grid.summed(x) * w_sum).sum() + (grid.features(x) * w_feat).sum()
            grads = torch.autograd.grad(loss, list(grid.parameters()))
        finally:
            torch.set_num_threads(before)
        return products, grads

    compiled, grads = read(True)
    reference, expected = read(False)
    assert [p.shape for p in compiled] == [(5, 4000), (3, 4000), (4, 4000)]
    assert all(torch.all(p[:, -100:] == 0) and p[:, :-100].abs().min(dim=0).values.max() > 0 for p in compiled)
    for got, want in zip(compiled, reference):
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    for got, want in zip(grads, expected):
        assert want.abs().max() > 1.0
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-5)
    _, threaded = read(True, threads=3)
    assert all(torch.equal(a, b) for a, b in zip(grads, threaded))


def test_the_colour_mlp_takes_its_per_ray_inputs_once_per_ray_with_the_same_result():
    """AppearanceMLP's first layer split into a per-ray term (direction, code, bias) and a
    per-sample term (features) equals the layer over the concatenated input, with per-sample
    rows or with per-ray rows gathered by ``ray``."""
    from pipeline.encoding import positional_encoding
    from pipeline.fields.vm import AppearanceMLP

    torch.manual_seed(0)
    mlp = AppearanceMLP(feat_dim=5, feat_pe=1, view_pe=2, width=16, code_dim=3)
    with torch.no_grad():
        mlp.net[-1].bias.normal_()
    ray = torch.tensor([0, 0, 1, 2, 2, 2])
    feat = torch.randn(6, 5)
    viewdir = F.normalize(torch.randn(3, 3), dim=-1)
    code = torch.randn(3, 3)
    joined = torch.cat([positional_encoding(feat, 1), positional_encoding(viewdir[ray], 2), code[ray]], -1)
    expected = torch.sigmoid(mlp.net(joined))
    torch.testing.assert_close(mlp(feat, viewdir[ray], code[ray]), expected)
    torch.testing.assert_close(mlp(feat, viewdir, code, ray), expected)


def test_the_first_faint_steps_colour_faint_samples_and_then_training_colours_like_a_render():
    """A scene that starts black colours samples down to FAINT_WEIGHT_THRESHOLD for its first
    faint_steps steps; from then on weight_threshold decides, also in a model rebuilt from a
    checkpoint's spec (a resumed run)."""
    from pipeline.models.tensorf import FAINT_WEIGHT_THRESHOLD

    model = box_model(weight_threshold=1e-3, faint_steps=3, early_stop=1e-4)
    origins = torch.tensor([[0.0, 0.0, 3.0], [0.1, -0.1, 3.0]])
    dirs = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    n, f = torch.full((2,), 1.0), torch.full((2,), 5.0)
    optimizer = torch.optim.Adam(model.param_groups(1e-3))

    def coloured() -> tuple[int, torch.Tensor]:
        out = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
        return out["counts"][1], out["weights"].detach()

    for step in range(2):
        count, weights = coloured()
        assert count == int((weights > FAINT_WEIGHT_THRESHOLD).sum()) > int((weights > 1e-3).sum())
        model.after_step(step, optimizer)
        assert model.spec()["faint"]
    model.after_step(2, optimizer)  # 3 steps done
    assert not model.spec()["faint"]
    count, weights = coloured()
    assert count == int((weights > 1e-3).sum())
    rebuilt = TensoRF(**model.spec())
    rebuilt.load_state_dict(model.state_dict())
    model = rebuilt
    assert coloured()[0] == count


def test_a_render_colours_no_sample_below_the_render_threshold_and_training_does():
    """Without gradients, samples of weight <= RENDER_WEIGHT_THRESHOLD get no colour (they
    could move a pixel by at most their weight); a training pass still colours them down to
    the model's own weight_threshold."""
    from pipeline.models.tensorf import RENDER_WEIGHT_THRESHOLD

    model = box_model(weight_threshold=1e-5, early_stop=1e-4)
    origins = torch.tensor([[0.0, 0.0, 3.0], [0.1, -0.1, 3.0]])
    dirs = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    n, f = torch.full((2,), 1.0), torch.full((2,), 5.0)
    train_out = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    trained_colours = train_out["counts"][1]
    weights = train_out["weights"].detach()
    assert trained_colours == int((weights > 1e-5).sum())
    with torch.no_grad():
        render_out = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    assert render_out["counts"][1] == int((weights > RENDER_WEIGHT_THRESHOLD).sum()) < trained_colours
    torch.testing.assert_close(render_out["rgb"], train_out["rgb"].detach(), atol=2e-2, rtol=0)


def coloured_scene(make):
    """``make``'s model at the render's weight threshold (no faint steps, no random background),
    with appearance grids of random values (colours that vary in space, so a sample read at the
    wrong place shows), and rays through it: (model, origins, dirs, near, far)."""
    from pipeline.models.tensorf import RENDER_WEIGHT_THRESHOLD

    model = make(weight_threshold=RENDER_WEIGHT_THRESHOLD, faint_steps=0, faint=False, random_background=False)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.field.appearance.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    origins, dirs = up_and_down_rays(64)[:2] if model.unbounded else camera_rays(2, 8)
    R = origins.shape[0]
    return model, origins, dirs, torch.full((R,), 0.2), torch.full((R,), 6.0)


@pytest.mark.parametrize("make", [box_model, ceiling_model], ids=["bounded", "unbounded"])
def test_a_render_gives_what_a_training_pass_gives_when_both_colour_the_same_samples(make):
    """A render composites the density the gradient-free march read; a training pass reads it
    again at every kept sample, with gradients. With the render's weight threshold for both (and
    no faint steps), the two must be the same computation."""
    model, origins, dirs, n, f = coloured_scene(make)
    trained = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    with torch.no_grad():
        rendered = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    assert rendered["counts"] == trained["counts"] and rendered["counts"][1] > 20
    for key in ("rgb", "depth", "acc"):
        torch.testing.assert_close(rendered[key], trained[key].detach(), atol=1e-6, rtol=0)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch"])
def test_a_baked_grid_reads_what_trilinear_grid_sample_reads_and_says_what_it_lacks(compiled, monkeypatch):
    """BakedGrid: values stored at grid points and read as a weighted sum of a cell's 8 corners
    are grid_sample's trilinear reads (align_corners=True); a point outside the grid, or with a
    corner not kept, is reported missing instead of read wrong. Both reads: the compiled loop
    (the CPU's) and torch's (a GPU's)."""
    from pipeline.fields import baked
    from pipeline.fields.baked import BakedGrid

    monkeypatch.setattr(baked, "COMPILED_READ", compiled)

    torch.manual_seed(0)
    volume = torch.randn(1, 4, 5, 7, 6)  # (1, C, Z, Y, X)

    def values_at(x):  # (P, 3) grid coordinates -> (P, C), the exact read
        return F.grid_sample(volume, x.reshape(1, -1, 1, 1, 3), align_corners=True).reshape(4, -1).T

    def stored(ijk):  # (P, 3) grid points (x, y, z) -> (P, C): what a bake stores
        return volume[0, :, ijk[:, 2], ijk[:, 1], ijk[:, 0]].T

    points = torch.cat([torch.rand(3000, 3) * 2 - 1, torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]])])
    full = BakedGrid(torch.ones(5, 7, 6, dtype=torch.bool), stored)
    values, missing = full.read(points)
    assert not missing.any()
    torch.testing.assert_close(values, values_at(points), atol=1e-5, rtol=0)
    outside = torch.tensor([[1.05, 0.0, 0.0], [0.0, -1.2, 0.0], [0.0, 0.0, 3.0]])
    assert full.read(outside)[1].all()

    keep = torch.ones(5, 7, 6, dtype=torch.bool)
    keep[2, 3, 4] = False  # grid point z=2, y=3, x=4: at grid coordinates (0.6, 0, 0)
    sparse = BakedGrid(keep, stored)
    values, missing = sparse.read(points)
    u = (points + 1) / 2 * torch.tensor([5.0, 6.0, 4.0])  # in grid points, x, y, z
    touches = ((u - torch.tensor([4.0, 3.0, 2.0])).abs() < 1).all(dim=1)  # a cell with that corner
    assert torch.equal(missing, touches) and touches.sum() > 20
    torch.testing.assert_close(values[~missing], values_at(points[~missing]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("make", [box_model, ceiling_model], ids=["bounded", "unbounded"])
def test_a_fixed_model_renders_from_baked_features_what_its_grids_give(make):
    """A model in eval mode reads a render's appearance features from its baked grid (only the
    corners of cells dense enough to be coloured are stored); the images are those of the
    grids' reads (train mode, no gradients) to rounding."""
    model, origins, dirs, n, f = coloured_scene(make)
    with torch.no_grad():
        from_grids = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
        model.eval()
        baked = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    cache = model.field._baked[1]
    assert cache is not None and 0 < cache.table.shape[0] < cache.rows.numel() // 2  # sparse, not empty
    assert baked["counts"] == from_grids["counts"] and baked["counts"][1] > 20
    for key in ("rgb", "depth", "acc"):
        torch.testing.assert_close(baked[key], from_grids[key], atol=1e-5, rtol=0)


def speck_rays(n: int = 3000):
    """Rays from a sphere of radius 3 aimed within ±0.12 of the centre (where :func:`box_model`
    with ``half=0.05`` puts a speck a few grid points wide), each sampled at its own offset."""
    g = torch.Generator().manual_seed(3)
    origins = torch.randn(n, 3, generator=g)
    origins = 3.0 * origins / origins.norm(dim=-1, keepdim=True)
    dirs = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.12 - origins
    return origins, dirs / dirs.norm(dim=-1, keepdim=True), torch.rand(n, generator=g)


@pytest.mark.parametrize("mode", ["fixed", "training"])
@pytest.mark.parametrize("scene", ["box", "speck", "ceiling", "inner speck"])
def test_a_model_with_a_mask_marches_in_the_compiled_loop_what_the_torch_march_keeps(scene, mode, monkeypatch):
    """With a mask, on the CPU, a model marches with pipeline.compiled_march: the samples,
    densities and image of the torch march (the reference, which a GPU runs), whether it reads
    a fixed model's density volume or, in training, the density factors; on one thread or its
    rays split over three. The speck, a few mask points across met by rays at every offset,
    finds a skip that jumps too far (by two bins or more); the ceiling, beyond the inner box of
    an unbounded scene, the contracted march; the inner speck, a skip of the contracted march's
    even bins that jumps too far."""
    from pipeline import compiled_march
    from pipeline.models import tensorf as tensorf_module

    half = (0.05, 0.05, 0.05) if scene == "speck" else None
    boxed = lambda **kw: box_model(half=half, **kw)  # noqa: E731
    make = {"ceiling": ceiling_model, "inner speck": inner_speck_model}.get(scene, boxed)
    model, _, _, _, _ = coloured_scene(make)
    if scene == "inner speck":
        origins, dirs, offset = inner_speck_rays()
    elif scene == "box":
        origins, dirs = camera_rays(4, 24)
        offset = torch.full((origins.shape[0],), 0.5)
    elif scene == "speck":
        origins, dirs, offset = speck_rays()
    else:
        origins, dirs, _ = up_and_down_rays(2000)
        offset = torch.rand(origins.shape[0], generator=torch.Generator().manual_seed(4))
    R = origins.shape[0]
    n, f = torch.full((R,), 0.2), torch.full((R,), 6.0)
    model.update_mask(shrink=False)
    model.train(mode == "training")
    calls = []
    real = compiled_march.march
    monkeypatch.setattr(compiled_march, "march", lambda *a, **kw: calls.append(kw["factors"]) or real(*a, **kw))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        split = model.march(origins, dirs, n, f, offset)
        torch.set_num_threads(1)
        compiled = model.march(origins, dirs, n, f, offset)
        image = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    finally:
        torch.set_num_threads(threads)
    assert calls == [mode == "training"] * 3  # all marched in the compiled loop, reading what they should
    monkeypatch.setattr(tensorf_module, "COMPILED_MARCH", False)
    reference = model.march(origins, dirs, n, f, offset)
    expected = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    assert len(calls) == 3 and reference.ray.numel() > 3000
    for name in ("ray", "k", "t", "sigma"):
        torch.testing.assert_close(getattr(split, name), getattr(compiled, name), rtol=0, atol=0)
    torch.testing.assert_close(compiled.ray, reference.ray, rtol=0, atol=0)
    torch.testing.assert_close(compiled.k, reference.k, rtol=0, atol=0)
    torch.testing.assert_close(compiled.t, reference.t, rtol=0, atol=0)
    # float64 against float32 reads; the contracted point moves the ceiling's reads further
    torch.testing.assert_close(compiled.sigma, reference.sigma, rtol=1e-4, atol=1e-4 if scene == "ceiling" else 1e-6)
    for key in ("rgb", "depth", "acc"):
        torch.testing.assert_close(image[key], expected[key], atol=1e-5, rtol=0)


def test_the_compiled_march_skips_by_each_mask_points_chebyshev_distance_to_the_nearest_occupied_one():
    """march_distances: for every point of the padded mask, the Chebyshev distance to the nearest
    occupied point (0 on one, at most 255), flattened as the padded mask; with nothing occupied,
    255 everywhere (no point is near anything)."""
    from pipeline.compiled_march import march_distances
    from pipeline.occupancy import OccupancyGrid

    grid = OccupancyGrid([[-1.0] * 3, [1.0] * 3], [7, 9, 8])
    occupied = torch.zeros(7, 9, 8, dtype=torch.bool)
    occupied[1, 2, 3] = occupied[5, 7, 1] = occupied[6, 0, 7] = True
    grid.occupancy.copy_(occupied)
    distances, strides = march_distances(grid)
    padded = torch.nn.functional.pad(occupied, (1, 1, 1, 1, 1, 1))
    points = torch.stack(torch.meshgrid(*[torch.arange(n) for n in padded.shape], indexing="ij"), -1).reshape(-1, 3)
    brute = (points[:, None, :] - torch.nonzero(padded)[None]).abs().amax(-1).amin(-1)  # (P,)
    flat = (points.double() @ strides.double()).long()  # where the march reads each point
    assert torch.equal(torch.from_numpy(distances).long()[flat], brute)
    assert (distances == 0).sum() == 3 and brute.max() > 3  # the points, and far from them

    grid.occupancy.zero_()
    assert (march_distances(grid)[0] == 255).all()


def test_the_chessboard_distances_are_scipys_on_random_masks_and_stop_at_255():
    """The compiled chamfer transform equals scipy's chessboard ``distance_transform_cdt``, an
    independent implementation, on masks of every density and odd shapes, and saturates at 255
    along a line longer than that."""
    from scipy.ndimage import distance_transform_cdt

    from pipeline.compiled_march import _chessboard_distances

    rng = np.random.default_rng(0)
    cases = [rng.random(tuple(rng.integers(1, 24, 3))) < p for p in (0.002, 0.02, 0.2, 0.6) for _ in range(25)]
    line = np.zeros((3, 2, 600), bool)
    line[1, 0, 3] = True
    for occupied in [*cases, line]:
        if not occupied.any():
            continue
        got = np.empty(occupied.shape, np.uint8)
        _chessboard_distances(occupied, got)
        assert np.array_equal(got, np.minimum(distance_transform_cdt(~occupied, metric="chessboard"), 255))
    assert got.max() == 255 and got[1, 0, 258] == 255 and got[1, 0, 257] == 254


@pytest.mark.parametrize("change", ["in place", "rebuilt"])
def test_the_compiled_march_follows_a_mask_that_changed(change, monkeypatch):
    """The compiled march caches the mask as it reads it (pipeline.compiled_march.march_distances):
    after the mask changes, in place or rebuilt by an update, it keeps what the torch march keeps
    from the new mask, not the old one."""
    from pipeline.models import tensorf as tensorf_module

    model, _, _, _, _ = coloured_scene(box_model)
    origins, dirs = camera_rays(4, 24)
    R = origins.shape[0]
    n, f, offset = torch.full((R,), 0.2), torch.full((R,), 6.0), torch.full((R,), 0.5)
    model.update_mask(shrink=False)
    model.eval()

    def both():
        with torch.no_grad():
            compiled = model.march(origins, dirs, n, f, offset)
            monkeypatch.setattr(tensorf_module, "COMPILED_MARCH", False)
            reference = model.march(origins, dirs, n, f, offset)
            monkeypatch.setattr(tensorf_module, "COMPILED_MARCH", True)
        return compiled, reference

    before, _ = both()
    occupancy = model.estimator.occupancy
    if change == "in place":
        occupancy[: occupancy.shape[0] // 2] = False
    else:
        with torch.no_grad():
            model.field.density.planes[0][:, :, :, : occupancy.shape[0] // 2] -= 100.0  # x < 0 empty
        model.update_mask(shrink=False)
    after, reference = both()
    assert 0 < reference.ray.numel() < before.ray.numel()
    torch.testing.assert_close(after.ray, reference.ray, rtol=0, atol=0)
    torch.testing.assert_close(after.k, reference.k, rtol=0, atol=0)


def test_a_grid_too_big_to_bake_is_read_from_its_grids(monkeypatch):
    """Above BAKED_LIMIT_BYTES nothing is baked: a render reads the grids, the same image."""
    from pipeline.fields import vm

    monkeypatch.setattr(vm, "BAKED_LIMIT_BYTES", 0)
    model, origins, dirs, n, f = coloured_scene(box_model)
    with torch.no_grad():
        from_grids = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
        model.eval()
        rendered = model(origins, dirs, n, f, num_samples=0, perturb=False, background=1.0)
    assert model.field._baked[1] is None
    torch.testing.assert_close(rendered["rgb"], from_grids["rgb"], atol=1e-6, rtol=0)
