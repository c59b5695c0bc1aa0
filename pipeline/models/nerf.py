"""The classic NeRF of the seed: an MLP on positionally encoded positions."""

from __future__ import annotations

import torch
from torch import nn

from pipeline.encoding import encoded_size, positional_encoding
from pipeline.models.base import RadianceModel
from pipeline.render import render_samples
from pipeline.sampling import stratified_samples


class NerfModel(nn.Module):
    """The field: 8 fully connected ReLU layers of width 256, the encoded input re-concatenated
    after layer ``skip``; a linear head gives density (softplus, non-negative) and RGB (sigmoid).

    Softplus rather than the seed's ReLU on the density: a ReLU head that starts negative
    everywhere renders nothing and gets no gradient (a dead network, seen with small widths).

    Position only (no view dependence), as in the seed assignment.

    Args:
        in_dim: width of the (already encoded) input.
    """

    def __init__(self, in_dim: int, depth: int = 8, width: int = 256, skip: int = 4):
        super().__init__()
        self.skip = skip
        layers = []
        for i in range(depth):
            fan_in = in_dim if i == 0 else width
            if i == skip and i > 0:
                fan_in += in_dim
            layers.append(nn.Linear(fan_in, width))
        self.layers = nn.ModuleList(layers)
        self.head = nn.Linear(width, 4)

    def forward(self, x_encoded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(P, in_dim) encoded points -> density (P,) ≥ 0 and colour (P, 3) in [0, 1]."""
        h = x_encoded
        for i, layer in enumerate(self.layers):
            if i == self.skip and i > 0:
                h = torch.cat([h, x_encoded], dim=-1)
            h = torch.relu(layer(h))
        out = self.head(h)
        return nn.functional.softplus(out[..., 0]), torch.sigmoid(out[..., 1:])


class Nerf(RadianceModel):
    """Stratified samples along each ray, queried in :class:`NerfModel`, composited."""

    name = "nerf"

    def __init__(self, depth: int = 8, width: int = 256, skip: int = 4, pe_freqs: int = 10,
                 include_input: bool = True):
        super().__init__()
        self._spec = dict(depth=depth, width=width, skip=skip, pe_freqs=pe_freqs,
                          include_input=include_input)
        self.field = NerfModel(encoded_size(3, pe_freqs, include_input), depth, width, skip)

    @classmethod
    def from_settings(cls, settings: dict, aabb: torch.Tensor) -> "Nerf":
        return cls(**settings["nerf"])

    def spec(self) -> dict:
        return dict(self._spec)

    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) world points -> density (...) and colour (..., 3)."""
        enc = positional_encoding(points.reshape(-1, 3), self._spec["pe_freqs"], self._spec["include_input"])
        sigma, rgb = self.field(enc)
        return sigma.reshape(points.shape[:-1]), rgb.reshape(*points.shape[:-1], 3)

    def forward(self, origins, dirs, near, far, *, num_samples, perturb, background):
        t = stratified_samples(near, far, num_samples, perturb)  # (R, N)
        points = origins[:, None, :] + t[..., None] * dirs[:, None, :]  # (R, N, 3)
        sigma, rgb = self.query(points)
        return render_samples(sigma, rgb, t, dirs, background)
