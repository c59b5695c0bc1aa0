"""Where to query the field along each ray."""

from __future__ import annotations

import torch


def stratified_samples(near: torch.Tensor, far: torch.Tensor, num_samples: int,
                       perturb: bool = True, generator: torch.Generator | None = None) -> torch.Tensor:
    """Ray parameters t: one per equal bin of [near, far], uniform within it (midpoint if not perturb).

    Args:
        near, far: (R,) per-ray bounds.
        num_samples: N, bins per ray.
        perturb: draw uniformly inside each bin (training); False puts each sample at its bin's
            midpoint (evaluation, deterministic).

    Returns:
        t: (R, N), sorted along the ray.

    >>> stratified_samples(torch.tensor([2.0]), torch.tensor([6.0]), 4, perturb=False)
    tensor([[2.5000, 3.5000, 4.5000, 5.5000]])
    """
    edges = torch.linspace(0.0, 1.0, num_samples + 1, device=near.device, dtype=near.dtype)
    lower, width = edges[:-1], edges[1] - edges[0]
    if perturb:
        u = torch.rand((near.shape[0], num_samples), generator=generator,
                       device=near.device, dtype=near.dtype)
    else:
        u = torch.full((near.shape[0], num_samples), 0.5, device=near.device, dtype=near.dtype)
    frac = lower + width * u  # (R, N) in [0, 1]
    return near[:, None] + (far - near)[:, None] * frac
