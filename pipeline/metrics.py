"""Image quality, as the NeRF papers report it."""

from __future__ import annotations

import math

import numpy as np
from skimage.metrics import structural_similarity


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

    skimage's Gaussian window with truncate 3.5 and σ 1.5 has radius 5, i.e. 11×11.
    """
    return float(
        structural_similarity(
            np.asarray(pred, np.float64),
            np.asarray(target, np.float64),
            data_range=1.0,
            channel_axis=-1,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            K1=0.01,
            K2=0.03,
        )
    )
