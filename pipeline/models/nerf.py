"""The classic NeRF of the seed, and its extras as switches of the same model.

* position only (the seed): 8 ReLU layers on γ(x), one head for density and colour;
* ``view_dependence``: the colour branch also takes γ(d), the encoded viewing direction;
* ``fine_samples > 0``: hierarchical sampling with a coarse and a fine network, the fine
  samples drawn by inverse-CDF sampling of the coarse weights, both losses trained;
* ``activation: siren | garf``: periodic (Sitzmann et al. 2020) or Gaussian (Chng et al. 2022)
  activations on raw coordinates, without positional encoding.
"""

from __future__ import annotations

import torch
from torch import nn

from pipeline.config import model_settings
from pipeline.encoding import encoded_size, positional_encoding
from pipeline.fields.mlp import MLPField
from pipeline.models.base import RadianceModel
from pipeline.render import render_samples
from pipeline.sampling import sample_pdf, stratified_samples


class Nerf(RadianceModel):
    """Stratified samples along each ray, queried in :class:`MLPField`, composited; with
    ``fine_samples`` a second, fine network renders at coarse + importance samples."""

    name = "nerf"

    def __init__(
        self,
        *,
        depth: int,
        width: int,
        skip: int,
        pe_freqs: int,
        include_input: bool,
        view_dependence: bool,
        dir_freqs: int,
        fine_samples: int,
        activation: str,
        siren_w0: float,
        garf_sigma: float,
        input_scale: float = 1.0,
    ):
        # Hyper-parameters without defaults: workflow/config.yaml is their one source
        # (input_scale is derived from the scene box by from_settings).
        super().__init__()
        self._spec = dict(
            depth=depth,
            width=width,
            skip=skip,
            pe_freqs=pe_freqs,
            include_input=include_input,
            view_dependence=view_dependence,
            dir_freqs=dir_freqs,
            fine_samples=fine_samples,
            activation=activation,
            siren_w0=siren_w0,
            garf_sigma=garf_sigma,
            input_scale=input_scale,
        )
        in_dim = encoded_size(3, pe_freqs, include_input)
        dir_dim = encoded_size(3, dir_freqs, True) if view_dependence else 0

        def make() -> MLPField:
            return MLPField(
                in_dim, depth, width, skip, dir_dim=dir_dim, activation=activation, w0=siren_w0, garf_sigma=garf_sigma
            )

        self.field = make()
        self.fine = make() if fine_samples > 0 else None

    @classmethod
    def from_settings(cls, settings: dict, aabb: torch.Tensor) -> "Nerf":
        kwargs = model_settings(settings)
        if kwargs.get("activation", "relu") != "relu":
            # Periodic/Gaussian activations see raw coordinates: bring the scene box to [−1, 1].
            kwargs["input_scale"] = 1.0 / float(aabb.abs().max())
        return cls(**kwargs)

    def spec(self) -> dict:
        return dict(self._spec)

    def sampling(self, num_samples: int) -> dict:
        fine = self._spec["fine_samples"]
        return {"samples_per_ray": num_samples + fine, "coarse_samples": num_samples, "fine_samples": fine}

    def query(
        self, points: torch.Tensor, dirs: torch.Tensor | None = None, field: MLPField | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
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

    def density_at(self, points: torch.Tensor) -> torch.Tensor:
        # Density comes from the position branch alone; any direction serves the colour branch.
        return self.query(points, points.new_tensor([0.0, 0.0, -1.0]).expand_as(points))[0]

    def colour_at(self, points: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return self.query(points, dirs)[1]

    def _render(self, field, origins, dirs, t, far, background):
        points = origins[:, None, :] + t[..., None] * dirs[:, None, :]  # (R, N, 3)
        view = dirs[:, None, :].expand_as(points)
        sigma, rgb = self.query(points, view, field)
        return render_samples(sigma, rgb, t, dirs, far, background)

    def forward(self, origins, dirs, near, far, *, num_samples, perturb, background):
        t = stratified_samples(near, far, num_samples, perturb)  # (R, N)
        coarse = self._render(self.field, origins, dirs, t, far, background)
        if self.fine is None:
            return coarse
        # Fine samples where the coarse pass put its weight (bins between sample midpoints).
        mids = 0.5 * (t[:, 1:] + t[:, :-1])
        t_fine = sample_pdf(mids, coarse["weights"][:, 1:-1].detach(), self._spec["fine_samples"], perturb)
        t_all = torch.sort(torch.cat([t, t_fine], dim=-1), dim=-1).values
        fine = self._render(self.fine, origins, dirs, t_all, far, background)
        fine["rgb_coarse"] = coarse["rgb"]
        return fine

    def loss(self, out, target):
        loss = torch.mean((out["rgb"] - target) ** 2)
        if "rgb_coarse" in out:
            loss = loss + torch.mean((out["rgb_coarse"] - target) ** 2)
        return loss
