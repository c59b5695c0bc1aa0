"""Models built with workflow/config.yaml's defaults: the constructors have none of their own."""

from __future__ import annotations

import torch

from pipeline.config import load_defaults
from pipeline.models import Nerf, TensoRF

# What describes a TensoRF's current state rather than a setting (see TensoRF.spec).
STATE_KEYS = ("aabb", "resolution", "mask_aabb", "mask_resolution", "faint", "num_images")


def tensorf(aabb, resolution, **overrides) -> TensoRF:
    """A TensoRF over ``aabb`` with ``resolution`` grid points, the config's settings (as for a
    bounded scene) and ``overrides``."""
    settings = {**load_defaults(), "model": "tensorf"}
    spec = TensoRF.from_settings(settings, torch.tensor(aabb, dtype=torch.float32)).spec()
    spec = {k: v for k, v in spec.items() if k not in STATE_KEYS}
    return TensoRF(aabb=aabb, resolution=resolution, **{**spec, **overrides})


def nerf(**overrides) -> Nerf:
    """The classic NeRF with the config's settings and ``overrides``."""
    spec = Nerf.from_settings({**load_defaults(), "model": "nerf"}, torch.ones(2, 3)).spec()
    return Nerf(**{**spec, **overrides})
