"""Where to query the field along each ray."""

from __future__ import annotations

import torch


def stratified_samples(
    near: torch.Tensor,
    far: torch.Tensor,
    num_samples: int,
    perturb: bool = True,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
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
        u = torch.rand((near.shape[0], num_samples), generator=generator, device=near.device, dtype=near.dtype)
    else:
        u = torch.full((near.shape[0], num_samples), 0.5, device=near.device, dtype=near.dtype)
    frac = lower + width * u  # (R, N) in [0, 1]
    return near[:, None] + (far - near)[:, None] * frac


def sample_pdf(
    bins: torch.Tensor,
    weights: torch.Tensor,
    num_samples: int,
    perturb: bool = True,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Inverse-CDF sampling of the piecewise-constant density ``weights`` over ``bins``.

    The hierarchical sampling of NeRF: fine samples go where the coarse pass put its weight.
    Bin i spans [bins_i, bins_{i+1}] and holds probability ∝ weights_i (+ a small floor so
    that an empty ray still samples uniformly).

    Args:
        bins: (R, M + 1) sorted bin edges.
        weights: (R, M) non-negative weights of the bins.
        num_samples: S, samples per ray.
        perturb: uniform random u (training); False uses the S quantile midpoints
            u = (k + 0.5) / S (deterministic).

    Returns:
        (R, S) sorted samples inside [bins_0, bins_M].

    >>> sample_pdf(torch.tensor([[0.0, 1.0, 2.0]]), torch.tensor([[0.0, 1.0]]), 2, perturb=False)
    tensor([[1.2500, 1.7500]])
    """
    weights = weights + 1e-5
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)  # (R, M + 1)
    cdf[:, -1] = 1.0
    if perturb:
        u = torch.rand((bins.shape[0], num_samples), generator=generator, device=bins.device, dtype=bins.dtype)
    else:
        u = (torch.arange(num_samples, device=bins.device, dtype=bins.dtype) + 0.5) / num_samples
        u = u.expand(bins.shape[0], -1)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)  # upper edge index
    lo, hi = idx - 1, idx
    cdf_lo, cdf_hi = torch.gather(cdf, 1, lo), torch.gather(cdf, 1, hi)
    bin_lo, bin_hi = torch.gather(bins, 1, lo), torch.gather(bins, 1, hi)
    span = torch.where(cdf_hi - cdf_lo < 1e-8, torch.ones_like(cdf_hi), cdf_hi - cdf_lo)
    samples = bin_lo + (u - cdf_lo) / span * (bin_hi - bin_lo)
    return torch.sort(samples, dim=-1).values
