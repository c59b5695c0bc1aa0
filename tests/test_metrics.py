"""Image metrics as the NeRF papers report them: PSNR per image then averaged over the views,
SSIM with the mip-NeRF settings (11×11 Gaussian window, σ = 1.5, K1 = 0.01, K2 = 0.03)."""

from __future__ import annotations

import math

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from pipeline.metrics import mse_to_psnr, psnr, ssim


def test_psnr_by_hand():
    target = np.zeros((4, 5, 3))
    assert psnr(np.full((4, 5, 3), 0.1), target) == pytest.approx(20.0)  # MSE 0.01
    assert psnr(np.full((4, 5, 3), 0.01), target) == pytest.approx(40.0)  # MSE 1e-4
    half = np.zeros((4, 5, 3))
    half[:2, :4] = 0.5  # error 0.25 on 8 of 20 pixels: MSE 0.1
    assert psnr(half, target) == pytest.approx(10.0)
    assert psnr(target, target) == math.inf and mse_to_psnr(0.0) == math.inf
    assert mse_to_psnr(1.0) == 0.0


def mipnerf_ssim(img0: np.ndarray, img1: np.ndarray, max_val: float = 1.0) -> float:
    """SSIM as mip-NeRF's ``compute_ssim`` computes it (written out here independently of
    skimage): a separable 11-tap Gaussian (σ 1.5) over the valid region, population
    (co)variances, the SSIM map averaged over pixels and channels."""
    x = np.arange(11) - 5
    filt = np.exp(-0.5 * (x / 1.5) ** 2)
    filt /= filt.sum()

    def blur(z):  # (H, W, C) -> (H − 10, W − 10, C), 'valid' convolution in y then x
        z = np.lib.stride_tricks.sliding_window_view(z, 11, axis=0) @ filt
        return np.lib.stride_tricks.sliding_window_view(z, 11, axis=1) @ filt

    mu0, mu1 = blur(img0), blur(img1)
    s00 = np.maximum(0.0, blur(img0 * img0) - mu0**2)
    s11 = np.maximum(0.0, blur(img1 * img1) - mu1**2)
    s01 = blur(img0 * img1) - mu0 * mu1
    s01 = np.sign(s01) * np.minimum(np.sqrt(s00 * s11), np.abs(s01))
    c1, c2 = (0.01 * max_val) ** 2, (0.03 * max_val) ** 2
    ssim_map = ((2 * mu0 * mu1 + c1) * (2 * s01 + c2)) / ((mu0**2 + mu1**2 + c1) * (s00 + s11 + c2))
    return float(ssim_map.mean())


def test_ssim_of_identical_images_is_one_and_of_constants_the_luminance_term():
    rng = np.random.default_rng(0)
    img = rng.random((20, 24, 3))
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-12)
    # Constant images: both variances and the covariance are 0, so SSIM is the luminance term
    # (2·a·b + C1) / (a² + b² + C1) with C1 = 0.01², at every pixel.
    a, b = 0.2, 0.4
    expected = (2 * a * b + 1e-4) / (a * a + b * b + 1e-4)
    assert ssim(np.full((16, 16, 3), a), np.full((16, 16, 3), b)) == pytest.approx(expected, rel=1e-9)


def test_ssim_uses_the_mipnerf_window():
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[:40, :48] / 10.0
    smooth = 0.5 + 0.4 * np.sin(np.stack([xx, yy, xx + yy], -1))
    noisy = np.clip(smooth + rng.normal(0, 0.1, smooth.shape), 0, 1)
    value = ssim(noisy, smooth)
    assert 0.2 < value < 0.95  # a case where the window matters
    assert value == pytest.approx(mipnerf_ssim(noisy, smooth), abs=1e-6)
    assert value == pytest.approx(
        structural_similarity(
            noisy,
            smooth,
            data_range=1.0,
            channel_axis=-1,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
        ),
        abs=1e-9,
    )
    # Another window gives another value: the comparison above can tell them apart.
    assert abs(value - structural_similarity(noisy, smooth, data_range=1.0, channel_axis=-1, win_size=7)) > 1e-3


@pytest.mark.parametrize("channels", [1, 3, 5])
def test_ssim_of_an_image_of_several_bands_is_skimages(channels):
    """ssim makes its map SSIM_BAND rows at a time: an image of two bands and a part, of one,
    three and five channels (OpenCV filters at most four at once), scores as skimage scores it."""
    from pipeline.metrics import SSIM_BAND, SSIM_RADIUS

    rng = np.random.default_rng(channels)
    shape = (2 * SSIM_RADIUS + 2 * SSIM_BAND + 7, 37, channels)
    yy, xx = np.mgrid[: shape[0], : shape[1]] / 9.0
    smooth = 0.5 + 0.4 * np.sin(xx[..., None] * (1 + np.arange(channels)) + yy[..., None])
    noisy = np.clip(smooth + rng.normal(0, 0.1, shape), 0, 1)
    expected = structural_similarity(
        noisy, smooth, data_range=1.0, channel_axis=-1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    assert ssim(noisy, smooth) == pytest.approx(expected, abs=1e-9)


def test_evaluate_averages_psnr_per_view_not_over_pooled_pixels(synthetic_dataset, tmp_path, tiny_settings):
    """metrics.json's psnr is the mean of each view's −10·log10(MSE of that view); each view's
    render PNG holds exactly the render that was scored, beside the truth."""
    from pipeline.checkpoint import load_state, model_from_state
    from pipeline.dataset import load_split
    from pipeline.evaluate import evaluate
    from pipeline.io import to_uint8
    from pipeline.render import render_image
    from pipeline.train import train

    # The second test view a plain light grey: the views' errors differ, and so do the protocols.
    iio.imwrite(synthetic_dataset / "test" / "r_1.png", np.full((16, 16, 4), 200, np.uint8))
    settings = tiny_settings("train.iterations=0", "evaluate.video_frames=0")
    train(synthetic_dataset, tmp_path / "train", settings, progress=False)
    metrics = evaluate(tmp_path / "train" / "model.pt", synthetic_dataset, tmp_path / "eval", settings, progress=False)
    # Each view's MSE, computed here from a render of the same (deterministic) model.
    model = model_from_state(load_state(tmp_path / "train" / "model.pt")).eval()
    test = load_split(synthetic_dataset, "test")
    mses = []
    for i in range(len(test)):
        out = render_image(
            model,
            test.height,
            test.width,
            test.K[i],
            test.c2w[i],
            test.near,
            test.far,
            num_samples=settings["evaluate"]["samples"],
            background=1.0,
        )
        mses.append(float(torch.mean((out["rgb"].double() - test.images[i].double()) ** 2)))
        # its PNG: the render beside the truth, losslessly, in RGB order
        side = iio.imread(tmp_path / "eval" / "renders" / f"r_{i}.png")
        np.testing.assert_array_equal(side, to_uint8(torch.cat([out["rgb"], test.images[i]], dim=1)))
    per_view = [-10 * math.log10(m) for m in mses]
    assert [v["psnr"] for v in metrics["per_view"]] == pytest.approx(per_view, abs=1e-4)
    assert metrics["psnr"] == pytest.approx(np.mean(per_view), abs=1e-4)
    pooled = -10 * math.log10(np.mean(mses))
    assert abs(metrics["psnr"] - pooled) > 0.5, (mses, pooled)  # the two protocols differ here
