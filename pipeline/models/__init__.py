"""Radiance models, selected by the config key ``model``.

Every model renders through :mod:`pipeline.render`; a checkpoint stores the model's name and
constructor arguments (``spec``) next to its weights, so it rebuilds without the config.
"""

from __future__ import annotations

import torch

from pipeline.models.base import RadianceModel
from pipeline.models.nerf import Nerf
from pipeline.models.tensorf import TensoRF

MODELS: dict[str, type[RadianceModel]] = {Nerf.name: Nerf, TensoRF.name: TensoRF}

__all__ = ["MODELS", "Nerf", "RadianceModel", "TensoRF", "build_model"]


def build_model(settings: dict, aabb: torch.Tensor, scene=None) -> RadianceModel:
    """A fresh model of kind ``settings["model"]`` for a scene inside ``aabb`` (2, 3). ``scene``,
    the training :class:`pipeline.dataset.Split`, goes to models that read it (``uses_scene``:
    the fast model's unbounded flag, inner box and per-image codes)."""
    cls = MODELS[settings["model"]]
    if scene is not None and getattr(cls, "uses_scene", False):
        return cls.from_settings(settings, aabb, scene=scene)
    return cls.from_settings(settings, aabb)
