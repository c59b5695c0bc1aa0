"""Positional encoding (Mildenhall et al. 2020; Tancik et al. 2020)."""

from __future__ import annotations

import math

import torch


def encoded_size(in_dim: int, num_freqs: int, include_input: bool = True) -> int:
    """Width of :func:`positional_encoding` for ``in_dim`` inputs.

    >>> encoded_size(2, 4, include_input=False)
    16
    """
    return in_dim * (2 * num_freqs + int(include_input))


def positional_encoding(x: torch.Tensor, num_freqs: int, include_input: bool = True) -> torch.Tensor:
    """γ(x) = (x, sin 2⁰πx, cos 2⁰πx, …, sin 2^{L−1}πx, cos 2^{L−1}πx), elementwise on x.

    Args:
        x: (..., D) coordinates, any D.
        num_freqs: L, the number of octaves.
        include_input: put x itself in front of its encoding.

    Returns:
        (..., D·(2L + include_input)): for each frequency, the sines of all D coordinates, then
        their cosines.

    >>> positional_encoding(torch.tensor([[0.25, 0.5]]), 1, include_input=False)
    tensor([[ 7.0711e-01,  1.0000e+00,  7.0711e-01, -4.3711e-08]])
    """
    if num_freqs == 0 and include_input:
        return x  # nothing to append: x itself, not a copy of it (the colour MLP's features)
    freqs = (2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)) * math.pi
    angles = x[..., None, :] * freqs[:, None]  # (..., L, D)
    enc = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-2)  # (..., L, 2, D)
    enc = enc.flatten(-3)
    return torch.cat([x, enc], dim=-1) if include_input else enc
