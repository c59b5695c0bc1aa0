"""Per-image appearance codes (tensorf.appearance_dim) and their evaluation protocol
(pipeline/appearance.py): the codes absorb exposure differences between training images, the
trainer feeds each ray its image's code, a code fitted on the left half of a held-out view
explains its right half, and evaluate reports both scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from model_fixtures import tensorf

from pipeline import PipelineError
from pipeline.appearance import PROTOCOL, fit_test_code, half_rays
from pipeline.cameras import focal_from_fov, orbit_poses
from pipeline.checkpoint import load_state
from pipeline.dataset import load_split
from pipeline.evaluate import evaluate
from pipeline.metrics import mse_to_psnr
from pipeline.models import TensoRF, build_model
from pipeline.rays import get_rays
from pipeline.render import render_samples
from pipeline.sampling import stratified_samples
from pipeline.train import train
from tests.conftest import TINY_TENSORF, write_synthetic_dataset

BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
SIZE = 16
GAINS = (1.0, 0.5)  # even views as they are, odd views at half exposure


def view(pose, gain: float, size: int = SIZE):
    """Rays (size², 3) and the image of a sphere (r 0.6, coloured by its normal) on white,
    the sphere's colour scaled by ``gain`` (an exposure change: the background stays white)."""
    f = focal_from_fov(size, 0.8)
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    o, d = get_rays(size, size, K, torch.from_numpy(pose).float())
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    t = stratified_samples(torch.full((o.shape[0],), 1.0), torch.full((o.shape[0],), 5.0), 256, perturb=False)
    pts = o[:, None] + t[..., None] * d[:, None]
    r = pts.norm(dim=-1)
    sigma = torch.where(r < 0.6, 40.0, 0.0)
    rgb = gain * (0.5 + 0.5 * pts / r.clamp(min=1e-6)[..., None])
    return o, d, render_samples(sigma, rgb, t, d, 5.0, background=1.0)["rgb"], K


def training_views(count: int = 6):
    origins, dirs, target, index = [], [], [], []
    for i, pose in enumerate(orbit_poses(count, 3.0, 30.0)):
        o, d, img, _ = view(pose, GAINS[i % 2])
        origins.append(o), dirs.append(d), target.append(img), index.append(torch.full((o.shape[0],), i))
    return torch.cat(origins), torch.cat(dirs), torch.cat(target), torch.cat(index)


def small_model(appearance_dim: int, num_images: int = 6, **overrides) -> TensoRF:
    return tensorf(
        BOX,
        [16, 16, 16],
        step_ratio=1.0,
        density_rank=8,
        app_rank=8,
        app_dim=27,
        feat_pe=0,
        view_pe=0,
        mlp_width=32,
        num_images=num_images,
        appearance_dim=appearance_dim,
        **overrides,
    )


def fit(model, origins, dirs, target, index, steps=200):
    optimizer = torch.optim.Adam(model.param_groups(1.0))
    for _ in range(steps):
        idx = torch.randint(0, origins.shape[0], (256,))
        n = torch.full((256,), 1.0)
        out = model(origins[idx], dirs[idx], n, n + 4.0, perturb=True, background=1.0, image_index=index[idx])
        loss = model.loss(out, target[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def psnr_of(model, origins, dirs, target, index=None):
    with torch.no_grad():
        n = torch.full((origins.shape[0],), 1.0)
        rgb = model(origins, dirs, n, n + 4.0, background=1.0, image_index=index)["rgb"]
    return mse_to_psnr(torch.mean((rgb - target) ** 2).item())


def test_codes_absorb_exposure_and_a_fitted_code_explains_a_held_out_view():
    torch.manual_seed(0)
    origins, dirs, target, index = training_views()
    dark = index % 2 == 1
    with_codes, without = small_model(4), small_model(0)
    assert with_codes.per_image and not without.per_image
    fit(with_codes, origins, dirs, target, index)
    torch.manual_seed(0)
    fit(without, origins, dirs, target, index)
    # One colour per point cannot be both bright and dark: only the codes fit both exposures.
    psnr_codes = psnr_of(with_codes, origins[dark], dirs[dark], target[dark], index[dark])
    psnr_plain = psnr_of(without, origins[dark], dirs[dark], target[dark])
    assert psnr_codes > 24.0 and psnr_codes > psnr_plain + 3.0, (psnr_codes, psnr_plain)
    codes = with_codes.field.codes.weight.detach()
    spread = (codes[0::2].mean(0) - codes[1::2].mean(0)).norm()
    assert spread > 10 * 0.01 * 2, spread  # far beyond the initial spread (std 0.01)

    # A held-out pose at the dark exposure: the mean code renders it mid-way; a code fitted on
    # its left half brings the right half (never seen by the fit) much closer.
    pose = orbit_poses(7, 3.0, 30.0)[3]
    o, d, img, K = view(pose, GAINS[1])
    code = fit_test_code(
        with_codes,
        img.reshape(SIZE, SIZE, 3),
        K,
        torch.from_numpy(pose).float(),
        1.0,
        5.0,
        background=1.0,
        device="cpu",
    )
    right = (torch.arange(SIZE * SIZE) % SIZE) >= SIZE // 2
    mean_psnr = psnr_of(with_codes, o[right], d[right], img[right])
    with with_codes.using_code(code):
        fitted_psnr = psnr_of(with_codes, o[right], d[right], img[right])
    assert fitted_psnr > mean_psnr + 3.0, (mean_psnr, fitted_psnr)
    # The fit leaves the model alone.
    assert all(p.requires_grad for p in with_codes.parameters())
    assert psnr_of(with_codes, o[right], d[right], img[right]) == mean_psnr


@pytest.mark.parametrize("unbounded", [False, True])
def test_frozen_rays_recoloured_with_a_code_render_what_the_model_renders_with_it(unbounded):
    """The fit computes each batch's geometry once and recolours it with the code it is
    optimising: that must be the model's own render with that code, colour, depth and opacity,
    bounded (background behind the box) and unbounded."""
    torch.manual_seed(0)
    origins, dirs, target, index = training_views()
    # (unbounded: a field that starts denser, so a short fit already colours samples everywhere)
    model = small_model(4, unbounded=unbounded, **({"density_shift": -3.0} if unbounded else {}))
    fit(model, origins, dirs, target, index, steps=60)
    model.eval()
    idx = torch.arange(0, origins.shape[0], 7)
    o, d = origins[idx], dirs[idx]
    n = torch.full((o.shape[0],), 1.0)
    recolour = model.frozen_rays(o, d, n, n + 4.0, background=1.0)
    for code in (model.mean_code(), model.field.codes.weight[1].detach(), torch.randn(4)):
        with torch.no_grad(), model.using_code(code):
            want = model(o, d, n, n + 4.0, background=1.0)
        got = recolour(code)
        assert want["counts"][1] > 50  # some samples were coloured
        for key in ("rgb", "depth", "acc"):
            assert torch.allclose(got[key], want[key], atol=1e-6), key


@pytest.mark.parametrize("W", [16, 17])
def test_the_half_views_rays_are_those_of_the_whole_views_columns(W):
    """The fit reads the left half and the score renders only the right half: each half's rays
    must be the whole view's rays of those columns (an odd width: the middle column is right)."""
    H = 6
    K = torch.tensor([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1.0]])
    c2w = torch.from_numpy(orbit_poses(5, 3.0, 30.0)[2]).float()
    o, d = get_rays(H, W, K, c2w)
    for right, columns in ((False, slice(0, W // 2)), (True, slice(W // 2, W))):
        ho, hd = half_rays(H, W, K, c2w, right=right)
        assert torch.allclose(ho, o[:, columns].reshape(-1, 3)) and torch.allclose(hd, d[:, columns].reshape(-1, 3))


def write_unbounded_dataset(root, size=24):
    """A small RGB dataset (no alpha) marked ``unbounded``, as to_transforms writes a capture
    (24 px: half a view is still wider than the 11×11 SSIM window)."""
    import imageio.v3 as iio

    rng = np.random.default_rng(0)
    for split, count in {"train": 4, "val": 1, "test": 2}.items():
        (root / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for i, pose in enumerate(orbit_poses(count, 4.0, 30.0)):
            iio.imwrite(root / split / f"r_{i}.png", rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": pose.tolist()})
        meta = {
            "camera_angle_x": 0.8,
            "frames": frames,
            "near": 0.5,
            "far": 8.0,
            "aabb": [[-1.0] * 3, [1.0] * 3],
            "unbounded": True,
        }
        (root / f"transforms_{split}.json").write_text(json.dumps(meta))
    return root


TINY = TINY_TENSORF + [
    "train.batch_rays=256",
    "train.log_every=5",
    "train.checkpoint_every=10",
    "evaluate.video_frames=0",
]


def test_a_capture_trains_with_codes_and_evaluate_reports_both_scores(tmp_path, tiny_settings):
    data = write_unbounded_dataset(tmp_path / "capture")
    settings = tiny_settings(*TINY, "train.iterations=20")
    train(data, tmp_path / "run", settings, progress=False)
    state = load_state(tmp_path / "run" / "model.pt")
    spec = state["model_spec"]
    assert spec["unbounded"] and spec["num_images"] == 4 and spec["appearance_dim"] == 8  # auto: a capture
    # The trainer gave each ray its own image's code: the codes moved apart from their start
    # (the mean code alone would move every code by the same amount).
    split = load_split(data, "train", 1, "white", 2.0, 6.0)
    torch.manual_seed(settings["seed"])
    start = build_model(settings, split.aabb, scene=split).field.codes.weight.detach()
    trained = state["model"]["field.codes.weight"]
    assert not torch.allclose(trained - trained[0], start - start[0], atol=1e-4)

    metrics = evaluate(tmp_path / "run" / "model.pt", data, tmp_path / "res", settings, progress=False)
    assert metrics["unbounded"] is True and metrics["appearance"]["protocol"] == PROTOCOL
    for key in ("psnr_right_mean", "psnr_right_fitted", "ssim_right_mean", "ssim_right_fitted"):
        assert np.isfinite(metrics["appearance"][key]) and all(key in row for row in metrics["per_view"])
    saved = json.loads((tmp_path / "res" / "metrics.json").read_text())
    assert saved["appearance"] == metrics["appearance"]


def test_which_datasets_are_unbounded(tmp_path):
    """RGBA images: bounded whatever the JSON says (the background is known); otherwise the
    JSON's flag; without one, bounded (Lego-style per-split JSONs)."""

    def flagged(root, value):
        for split in ("train", "val", "test"):
            path = root / f"transforms_{split}.json"
            meta = json.loads(path.read_text())
            meta["unbounded"] = value
            path.write_text(json.dumps(meta))
        return root

    rgba = flagged(write_synthetic_dataset(tmp_path / "rgba"), True)
    rgb = write_synthetic_dataset(tmp_path / "rgb", rgba=False)
    assert not load_split(rgba, "train").unbounded
    assert not load_split(rgb, "train").unbounded
    assert load_split(flagged(rgb, True), "train").unbounded
    assert not load_split(flagged(rgb, False), "train").unbounded
    with pytest.raises(PipelineError, match="unbounded must be true or false"):
        load_split(flagged(rgb, "yes"), "train")
