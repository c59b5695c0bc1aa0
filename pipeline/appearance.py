"""How held-out views of a model with per-image appearance codes are scored.

A model trained with a learned code per training image (exposure, white balance; the fast
model's ``appearance_dim``) has no code for a test image. Two renders are scored, as NeRF-W
(Martin-Brualla et al. 2021) does:

* **mean code** (the headline ``psnr``/``ssim`` of ``metrics.json``, on the whole image): the
  mean of the training images' codes, i.e. the capture's average exposure. No information
  from the test image is used.
* **fitted code**: a code optimised on the *left half* of the test image with the model frozen
  (``FIT_STEPS`` Adam steps of ``FIT_RAYS`` random left-half pixels, rate ``FIT_LR``, from the
  mean code), then scored on the *right half* only, which it never saw. For a like-for-like
  comparison the mean code's score on the same right half is reported beside it.

The fitted code can only change colours (it enters the colour network, not the density), so
the gap between the two right-half scores is how much of the error is exposure / white balance.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.metrics import psnr, ssim
from pipeline.rays import rays_from_pixels
from pipeline.render import render_rays

FIT_STEPS = 100
FIT_RAYS = 1024
FIT_LR = 0.05
PROTOCOL = (
    f"mean: every test view rendered with the mean of the training images' codes (psnr, ssim: "
    f"whole image); fitted: a code optimised on the left half of the test view ({FIT_STEPS} Adam "
    f"steps of {FIT_RAYS} pixels, rate {FIT_LR}, model frozen), both scored on the right half"
)


def has_codes(model) -> bool:
    """Whether ``model`` has per-image appearance codes (a ``mean_code`` that is not None)."""
    return getattr(model, "mean_code", None) is not None and model.mean_code() is not None


def half_rays(H: int, W: int, K: torch.Tensor, c2w: torch.Tensor, right: bool = False):
    """Rays (P, 3), (P, 3) of the pixels in columns 0 … W//2 − 1 (``right``: W//2 … W − 1),
    row-major."""
    columns = torch.arange(W // 2, W) if right else torch.arange(W // 2)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32) + 0.5, columns.float() + 0.5, indexing="ij")
    return rays_from_pixels(u.reshape(-1), v.reshape(-1), K, c2w)


def fit_test_code(
    model,
    image: torch.Tensor,
    K: torch.Tensor,
    c2w: torch.Tensor,
    near: float,
    far: float,
    *,
    background: float,
    device,
    seed: int = 0,
) -> torch.Tensor:
    """The code (appearance_dim,) that best explains the left half of ``image`` (H, W, 3),
    the model's weights untouched (see the module docstring)."""
    H, W = image.shape[:2]
    origins, dirs = half_rays(H, W, K, c2w)
    target = image[:, : W // 2].reshape(-1, 3)
    code = model.mean_code().clone().to(device).requires_grad_(True)
    optimizer = torch.optim.Adam([code], lr=FIT_LR)
    generator = torch.Generator().manual_seed(seed)  # the same pixels on every run
    picks = [torch.randint(0, target.shape[0], (FIT_RAYS,), generator=generator) for _ in range(FIT_STEPS)]
    # The model is frozen and the code only enters the colour network, so each step's
    # geometry and appearance features are computed once, without gradients; a step then runs
    # the colour network alone (on a capture, ~1/5 of the fit's time before).
    n = torch.full((FIT_RAYS,), near, device=device)
    batches = [
        model.frozen_rays(origins[idx].to(device), dirs[idx].to(device), n, n * 0 + far, background=background)
        for idx in picks
    ]
    frozen = [p for p in model.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        with torch.enable_grad():
            for idx, recolour in zip(picks, batches):
                loss = torch.mean((recolour(code)["rgb"] - target[idx].to(device)) ** 2)
                if not loss.requires_grad:
                    continue  # no sample of these rays is coloured: the code changes nothing
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
    finally:
        for p in frozen:
            p.requires_grad_(True)
    return code.detach()


def appearance_scores(model, pred: np.ndarray, split, i: int, render: dict, with_ssim: bool) -> dict:
    """Right-half scores of test view ``i`` with the mean code (``pred``, (H, W, 3), already
    rendered) and with a code fitted on its left half: ``{psnr_right_mean, psnr_right_fitted,
    ssim_right_mean, ssim_right_fitted}`` (SSIM only if ``with_ssim``)."""
    gt = split.images[i]
    W = split.width
    code = fit_test_code(
        model,
        gt,
        split.K[i],
        split.c2w[i],
        split.near,
        split.far,
        background=render["background"],
        device=render["device"],
    )
    # Only the right half is scored, so only it is rendered again.
    origins, dirs = half_rays(split.height, W, split.K[i], split.c2w[i], right=True)
    with model.using_code(code):
        fitted = render_rays(model, origins, dirs, split.near, split.far, **render)["rgb"]
    right = (slice(None), slice(W // 2, None))
    fitted = fitted.reshape(split.height, W - W // 2, 3).numpy()
    gt = gt.numpy()[right]
    row = {"psnr_right_mean": psnr(pred[right], gt), "psnr_right_fitted": psnr(fitted, gt)}
    if with_ssim:
        row["ssim_right_mean"] = ssim(pred[right], gt)
        row["ssim_right_fitted"] = ssim(fitted, gt)
    return row


def summary(per_view: list[dict]) -> dict | None:
    """Means of the per-view appearance scores and the protocol; None when there are none."""
    keys = [
        k
        for k in ("psnr_right_mean", "psnr_right_fitted", "ssim_right_mean", "ssim_right_fitted")
        if per_view and k in per_view[0]
    ]
    if not keys:
        return None
    return {"protocol": PROTOCOL, **{k: float(np.mean([r[k] for r in per_view])) for k in keys}}
