"""Image quality, as the NeRF papers report it."""

from __future__ import annotations

import math

import cv2
import numpy as np

# skimage's Gaussian SSIM window (σ 1.5, truncate 3.5: radius int(3.5 · 1.5 + 0.5) = 5)
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_BAND = 32  # rows of the SSIM map made at a time (see ssim)


def mse_to_psnr(mse: float) -> float:
    """PSNR in dB of images in [0, 1] from their mean squared error.

    >>> mse_to_psnr(0.01)
    20.0
    """
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)


def psnr(pred: np.ndarray, target: np.ndarray) -> float:
    """−10·log10(MSE) of two images with values in [0, 1]."""
    return mse_to_psnr(float(np.mean((np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2)))


def ssim(pred: np.ndarray, target: np.ndarray) -> float:
    """SSIM with the mip-NeRF settings: 11×11 Gaussian window, σ = 1.5, per channel, averaged.

    The value of skimage's ``structural_similarity(..., gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False)`` (its window: truncate 3.5, radius 5): the means, variances
    and covariance filtered with the separable 11-tap Gaussian, the SSIM map averaged over the
    pixels at least 5 from the border (where the window lies inside the image, so the border
    mode is moot) and over channels. The filters run in OpenCV (float64): a 400×400 view's
    SSIM took 0.11 s with skimage, ~0.03 s here.

    The map is made ``SSIM_BAND`` rows at a time, each band read with the 5 rows either side
    its windows need: the same sums, pixel for pixel, so the same value to the last bit, from
    temporaries a band in size instead of the image's twenty (a Lego view's: 66-77 → 40 ms,
    ~9,000 → ~2,000 page faults).
    """
    p, t = (np.asarray(v) for v in (pred, target))
    p, t = (v.reshape(*v.shape[:2], -1) for v in (p, t))  # (H, W, C)
    if min(p.shape[:2]) <= 2 * SSIM_RADIUS:
        raise ValueError(f"SSIM needs images larger than its {2 * SSIM_RADIUS + 1}-pixel window, not {p.shape[:2]}")
    taps = np.arange(-SSIM_RADIUS, SSIM_RADIUS + 1)
    kernel = np.exp(-0.5 * (taps / SSIM_SIGMA) ** 2)
    kernel /= kernel.sum()

    def blur(z: np.ndarray) -> np.ndarray:  # (h, W, C) -> (h − 10, W − 10, C)
        # OpenCV filters up to 4 channels in one call (3: one call ~5x faster than three)
        parts = [np.ascontiguousarray(z[..., c : c + 4]) for c in range(0, z.shape[2], 4)]
        out = [cv2.sepFilter2D(q, cv2.CV_64F, kernel, kernel).reshape(q.shape) for q in parts]
        out = out[0] if len(out) == 1 else np.concatenate(out, axis=2)
        return out[SSIM_RADIUS:-SSIM_RADIUS, SSIM_RADIUS:-SSIM_RADIUS]

    c1, c2 = 0.01**2, 0.03**2  # (K1 · data range)², (K2 · data range)², data range 1
    rows = p.shape[0] - 2 * SSIM_RADIUS
    s = np.empty((rows, p.shape[1] - 2 * SSIM_RADIUS, p.shape[2]))  # the SSIM map
    for top in range(0, rows, SSIM_BAND):
        bottom = min(top + SSIM_BAND, rows)
        x, y = (v[top : bottom + 2 * SSIM_RADIUS].astype(np.float64) for v in (p, t))
        ux, uy = blur(x), blur(y)
        vx, vy, vxy = blur(x * x) - ux * ux, blur(y * y) - uy * uy, blur(x * y) - ux * uy
        s[top:bottom] = (2 * ux * uy + c1) * (2 * vxy + c2) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return float(np.mean(s.reshape(-1, s.shape[2]).mean(axis=0)))
