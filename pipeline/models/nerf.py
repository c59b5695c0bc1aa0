"""The classic NeRF of the seed, and its extras as switches of the same model.

* position only (the seed): 8 ReLU layers on γ(x), one head for density and colour;
* ``view_dependence``: the colour branch also takes γ(d), the encoded viewing direction;
* ``fine_samples > 0``: hierarchical sampling with a coarse and a fine network, the fine
  samples drawn by inverse-CDF sampling of the coarse weights, both losses trained;
* ``activation: siren | garf``: periodic (Sitzmann et al. 2020) or Gaussian (Chng et al. 2022)
  activations on raw coordinates, without positional encoding.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from pipeline.encoding import encoded_size, positional_encoding
from pipeline.models.base import RadianceModel
from pipeline.render import render_samples
from pipeline.sampling import sample_pdf, stratified_samples

ACTIVATIONS = ("relu", "siren", "garf")


class Sine(nn.Module):
    """sin(ω₀ x), SIREN's activation."""

    def __init__(self, w0: float):
        super().__init__()
        self.w0 = w0

    def forward(self, x):
        return torch.sin(self.w0 * x)


class Gaussian(nn.Module):
    """exp(−x² / (2σ²)), GARF's activation."""

    def __init__(self, sigma: float):
        super().__init__()
        self.sigma = sigma

    def forward(self, x):
        # The exponent is clamped at −60 (exp = 9e-27, a difference nothing downstream sees):
        # on a CPU, exp of arguments that underflow float32 takes a slow path, which made GARF
        # ~3× slower per step than SIREN; the clamp halves the activation's cost.
        return torch.exp(torch.clamp(torch.square(x / self.sigma) * -0.5, min=-60.0))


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


class NerfModel(nn.Module):
    """The field: ``depth`` fully connected layers of width ``width``, the (encoded) input
    re-concatenated before layer ``skip``; density through softplus (non-negative), colour
    through a sigmoid (in [0, 1]).

    Without directions (``dir_dim = 0``, the seed's model) one linear head gives both. With
    directions, density comes from the trunk and colour from a branch that also sees the
    encoded direction (a width/2 layer), as in Mildenhall et al. 2020.

    Softplus rather than the seed's ReLU on the density: a ReLU head that starts negative
    everywhere renders nothing and gets no gradient (a dead network, seen with small widths).
    """

    def __init__(self, in_dim: int, depth: int = 8, width: int = 256, skip: int = 4, *,
                 dir_dim: int = 0, activation: str = "relu", w0: float = 30.0, garf_sigma: float = 0.1):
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


class Nerf(RadianceModel):
    """Stratified samples along each ray, queried in :class:`NerfModel`, composited; with
    ``fine_samples`` a second, fine network renders at coarse + importance samples."""

    name = "nerf"

    def __init__(self, depth: int = 8, width: int = 256, skip: int = 4, pe_freqs: int = 10,
                 include_input: bool = True, view_dependence: bool = False, dir_freqs: int = 4,
                 fine_samples: int = 0, activation: str = "relu", siren_w0: float = 30.0,
                 garf_sigma: float = 0.1, input_scale: float = 1.0):
        super().__init__()
        self._spec = dict(depth=depth, width=width, skip=skip, pe_freqs=pe_freqs,
                          include_input=include_input, view_dependence=view_dependence,
                          dir_freqs=dir_freqs, fine_samples=fine_samples, activation=activation,
                          siren_w0=siren_w0, garf_sigma=garf_sigma, input_scale=input_scale)
        in_dim = encoded_size(3, pe_freqs, include_input)
        dir_dim = encoded_size(3, dir_freqs, True) if view_dependence else 0
        make = lambda: NerfModel(in_dim, depth, width, skip, dir_dim=dir_dim, activation=activation,
                                 w0=siren_w0, garf_sigma=garf_sigma)
        self.field = make()
        self.fine = make() if fine_samples > 0 else None

    @classmethod
    def from_settings(cls, settings: dict, aabb: torch.Tensor) -> "Nerf":
        kwargs = dict(settings["nerf"])
        if kwargs.get("activation", "relu") != "relu":
            # Periodic/Gaussian activations see raw coordinates: bring the scene box to [−1, 1].
            kwargs["input_scale"] = 1.0 / float(aabb.abs().max())
        return cls(**kwargs)

    def spec(self) -> dict:
        return dict(self._spec)

    def sampling(self, num_samples: int) -> dict:
        fine = self._spec["fine_samples"]
        return {"samples_per_ray": num_samples + fine, "coarse_samples": num_samples, "fine_samples": fine}

    def query(self, points: torch.Tensor, dirs: torch.Tensor | None = None,
              field: NerfModel | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) world points [and (..., 3) view directions] -> density (...), colour (..., 3)."""
        s = self._spec
        field = field or self.field
        x = positional_encoding(points.reshape(-1, 3) * s["input_scale"], s["pe_freqs"], s["include_input"])
        d = None
        if s["view_dependence"]:
            if dirs is None:
                raise ValueError("a view-dependent model needs directions")
            unit = nn.functional.normalize(dirs.reshape(-1, 3), dim=-1)
            d = positional_encoding(unit, s["dir_freqs"], True)
        sigma, rgb = field(x, d)
        return sigma.reshape(points.shape[:-1]), rgb.reshape(*points.shape[:-1], 3)

    def _render(self, field, origins, dirs, t, background):
        points = origins[:, None, :] + t[..., None] * dirs[:, None, :]  # (R, N, 3)
        view = dirs[:, None, :].expand_as(points)
        sigma, rgb = self.query(points, view, field)
        return render_samples(sigma, rgb, t, dirs, background)

    def forward(self, origins, dirs, near, far, *, num_samples, perturb, background):
        t = stratified_samples(near, far, num_samples, perturb)  # (R, N)
        coarse = self._render(self.field, origins, dirs, t, background)
        if self.fine is None:
            return coarse
        # Fine samples where the coarse pass put its weight (bins between sample midpoints).
        mids = 0.5 * (t[:, 1:] + t[:, :-1])
        t_fine = sample_pdf(mids, coarse["weights"][:, 1:-1].detach(), self._spec["fine_samples"], perturb)
        t_all = torch.sort(torch.cat([t, t_fine], dim=-1), dim=-1).values
        fine = self._render(self.fine, origins, dirs, t_all, background)
        fine["rgb_coarse"] = coarse["rgb"]
        return fine

    def loss(self, out, target):
        loss = torch.mean((out["rgb"] - target) ** 2)
        if "rgb_coarse" in out:
            loss = loss + torch.mean((out["rgb_coarse"] - target) ** 2)
        return loss
