"""What every radiance model is: rays in, pixels out, through the shared compositing code.

As in nerfstudio, a *field* answers "what is at this point" (density, colour) and a *model*
turns rays into pixels: it chooses where to sample and calls :mod:`pipeline.render`.
Fields live in :mod:`pipeline.fields` (the classic MLP, TensoRF's grids); models here.
"""

from __future__ import annotations

import torch
from torch import nn


class RadianceModel(nn.Module):
    """Base class. Subclasses set ``name`` and implement ``forward`` and ``spec``.

    ``spec()`` returns the constructor keyword arguments (plain numbers, lists, strings), so a
    checkpoint rebuilds the model with ``cls(**spec)`` and loads with ``weights_only=True``.
    """

    name: str = ""
    # Constructor keys added after checkpoints were first written, with the value that rebuilds
    # an older checkpoint as it behaved (model_from_state fills them in when a spec lacks them).
    legacy_spec: dict = {}

    def spec(self) -> dict:
        raise NotImplementedError

    def forward(
        self,
        origins: torch.Tensor,
        dirs: torch.Tensor,
        near: torch.Tensor,
        far: torch.Tensor,
        *,
        num_samples: int,
        perturb: bool,
        background: torch.Tensor | float | None,
    ) -> dict[str, torch.Tensor]:
        """Render rays.

        Args:
            origins, dirs: (R, 3) rays (directions with unit depth, see :mod:`pipeline.rays`).
            near, far: (R,) ray bounds.
            num_samples: samples per ray (for models that sample on a fixed budget).
            perturb: stratified jitter (training) or bin midpoints (evaluation).
            background: colour behind the scene.

        Returns:
            dict with at least ``rgb`` (R, 3), ``depth`` (R,), ``acc`` (R,).
        """
        raise NotImplementedError

    # The field at world points, for what looks at it without rays (pipeline/export.py).
    def density_at(self, points: torch.Tensor) -> torch.Tensor:
        """(P, 3) world points -> (P,) density per world unit."""
        raise NotImplementedError

    def colour_at(self, points: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """(P, 3) world points seen along (P, 3) unit directions -> (P, 3) colours in [0, 1]
        (a test view's appearance)."""
        raise NotImplementedError

    def sampling(self, num_samples: int) -> dict:
        """How this model places samples along a ray, for the metrics file: by default the
        fixed ``num_samples`` the renderer asks for."""
        return {"samples_per_ray": num_samples}

    def param_groups(self, lr: float) -> list[dict]:
        """Optimizer parameter groups; models with grids give them their own learning rates."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    def lr_decay(self, train_settings: dict) -> float:
        """Learning rate at the last step over the rate at step 0 (the trainer decays
        exponentially between them): ``train.lr_final / train.lr`` unless a model has its own."""
        return train_settings["lr_final"] / train_settings["lr"]

    def loss(self, out: dict[str, torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """Training loss of a batch; the photometric MSE unless a model adds terms."""
        return torch.mean((out["rgb"] - target) ** 2)

    def after_step(self, step: int, optimizer: torch.optim.Optimizer) -> bool | None:
        """Called after each optimizer step (grid growth, occupancy updates); no-op by default.

        Return True when :meth:`keep_rays` would now answer differently (the trainer re-filters).
        """

    # Which training rays are worth drawing: None (the default) means all of them. A model may
    # define ``keep_rays(origins (R, 3), dirs (R, 3)) -> (R,) bool``, e.g. the rays that cross
    # its scene box; the trainer then samples only pixels whose rays it keeps.
    keep_rays = None
