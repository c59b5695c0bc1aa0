"""The classic NeRF's field: an MLP from an encoded point (and direction) to density and colour.

:class:`MLPField` is the seed's 8×256 network with its skip connection; its activation is a
ReLU on positional encodings, or SIREN's sine (:class:`Sine`) or GARF's Gaussian
(:class:`Gaussian`) on raw coordinates. The model that samples rays and renders them is
:class:`pipeline.models.nerf.Nerf`.
"""

from __future__ import annotations

import math

import torch
from torch import nn

ACTIVATIONS = ("relu", "siren", "garf")
# Initial bias of the density output (before softplus). With a zero bias softplus gives ~0.7 per
# world unit everywhere, and 4 units of ray make an untrained field ~95 % opaque: a flat grey
# scene that must first learn to be empty. At −4 it starts ~8 % opaque, nearly the background
# (as TensoRF's density_shift starts it); on a tiny Lego run it passes 16 dB in fewer steps.
DENSITY_BIAS = -4.0


class Sine(nn.Module):
    """sin(ω₀ x), SIREN's activation."""

    def __init__(self, w0: float):
        super().__init__()
        self.w0 = w0

    def forward(self, x):
        return torch.sin(self.w0 * x)


# Below this exponent GARF's Gaussian is exactly 0, value and gradient (exp(−60) = 9e-27).
# On a CPU, exp of an argument under about −87 (a result that is subnormal or underflows) is
# ~100× slower per element, and subnormal products in the backward GEMMs slow those as much.
GAUSSIAN_CUTOFF = -60.0


class _GaussianFunction(torch.autograd.Function):
    """y = exp(−x²/(2σ²)), 0 where the exponent is below GAUSSIAN_CUTOFF; dy/dx = −x/σ² · y.

    One function instead of autograd's chain (div, square, mul, clamp, exp and a backward op for
    each): forward and backward together ~3.5x cheaper on a (2048, 256) tensor, GARF's 2D-fit
    step ~15-25 % (bench/bench_image2d.py)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, sigma: float) -> torch.Tensor:
        exponent = torch.square(x).mul_(-0.5 / sigma**2)
        # 1.0 / 0.0 in x's dtype: multiplying by it is ~3x cheaper than by a bool mask
        keep = torch.gt(exponent, GAUSSIAN_CUTOFF, out=torch.empty_like(exponent))
        y = exponent.clamp_(min=GAUSSIAN_CUTOFF).exp_().mul_(keep)  # in place: one buffer
        ctx.save_for_backward(x, y)
        ctx.scale = -1.0 / sigma**2
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, y = ctx.saved_tensors
        return (grad * y).mul_(x).mul_(ctx.scale), None  # exactly 0 where y is


class Gaussian(nn.Module):
    """exp(−x² / (2σ²)), GARF's activation (see _GaussianFunction)."""

    def __init__(self, sigma: float):
        super().__init__()
        self.sigma = sigma

    def forward(self, x):
        return _GaussianFunction.apply(x, self.sigma)


def make_activation(name: str, w0: float = 30.0, sigma: float = 0.1) -> nn.Module:
    if name == "relu":
        return nn.ReLU()
    if name == "siren":
        return Sine(w0)
    if name == "garf":
        return Gaussian(sigma)
    raise ValueError(f"unknown activation {name!r}; one of {ACTIVATIONS}")


@torch.no_grad()
def siren_init_(layers: list[nn.Linear], w0: float) -> None:
    """SIREN's initialisation: the first layer U(−1/n, 1/n), later ones U(−√(6/n)/ω₀, √(6/n)/ω₀),
    n the fan-in. With it, pre-activations stay ~N(0, 1)-like and sin(ω₀·) outputs follow the
    arcsine distribution (variance 1/2) through any depth (Sitzmann et al. 2020, Sec. 3.2)."""
    for i, layer in enumerate(layers):
        n = layer.in_features
        bound = 1.0 / n if i == 0 else math.sqrt(6.0 / n) / w0
        layer.weight.uniform_(-bound, bound)
        if layer.bias is not None:
            layer.bias.uniform_(-bound, bound)


class MLPField(nn.Module):
    """The field: ``depth`` fully connected layers of width ``width``, the (encoded) input
    re-concatenated before layer ``skip``; density through softplus (non-negative), colour
    through a sigmoid (in [0, 1]).

    Without directions (``dir_dim = 0``, the seed's model) one linear head gives both. With
    directions, density comes from the trunk and colour from a branch that also sees the
    encoded direction (a width/2 layer), as in Mildenhall et al. 2020.

    Softplus rather than the seed's ReLU on the density: a ReLU head that starts negative
    everywhere renders nothing and gets no gradient (a dead network, seen with small widths).
    """

    def __init__(
        self,
        in_dim: int,
        depth: int = 8,
        width: int = 256,
        skip: int = 4,
        *,
        dir_dim: int = 0,
        activation: str = "relu",
        w0: float = 30.0,
        garf_sigma: float = 0.1,
    ):
        super().__init__()
        self.skip = skip
        self.dir_dim = dir_dim
        self.act = make_activation(activation, w0, garf_sigma)
        layers = []
        for i in range(depth):
            fan_in = in_dim if i == 0 else width
            if i == skip and i > 0:
                fan_in += in_dim
            layers.append(nn.Linear(fan_in, width))
        self.layers = nn.ModuleList(layers)
        if dir_dim:
            self.sigma_head = nn.Linear(width, 1)
            self.feature = nn.Linear(width, width)
            self.rgb_layer = nn.Linear(width + dir_dim, width // 2)
            self.rgb_head = nn.Linear(width // 2, 3)
        else:
            self.head = nn.Linear(width, 4)
        if activation == "siren":
            siren_init_(list(self.layers), w0)
        with torch.no_grad():
            (self.sigma_head if dir_dim else self.head).bias[0] = DENSITY_BIAS

    def forward(self, x: torch.Tensor, d: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(P, in_dim) encoded points [+ (P, dir_dim) encoded directions] -> density (P,) ≥ 0
        and colour (P, 3) in [0, 1]."""
        h = x
        for i, layer in enumerate(self.layers):
            if i == self.skip and i > 0:
                h = torch.cat([h, x], dim=-1)
            h = self.act(layer(h))
        if not self.dir_dim:
            out = self.head(h)
            return nn.functional.softplus(out[..., 0]), torch.sigmoid(out[..., 1:])
        sigma = nn.functional.softplus(self.sigma_head(h)[..., 0])
        branch = self.act(self.rgb_layer(torch.cat([self.feature(h), d], dim=-1)))
        return sigma, torch.sigmoid(self.rgb_head(branch))
