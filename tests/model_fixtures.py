"""Models built with workflow/config.yaml's defaults (the constructors have none of their own),
and a field of known shape and colour with cameras around it."""

from __future__ import annotations

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from pipeline import synthetic
from pipeline.checkpoint import save_state
from pipeline.config import load_defaults
from pipeline.io import write_json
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


# --- a field of known shape and colour (export and viewer tests) ----------------------------
HALF = np.array([0.4, 0.3, 0.5])  # the box |x| <= 0.4, |y| <= 0.3, |z| <= 0.5
BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
COLOUR = (0.8, 0.2, 0.4)


def box_field() -> TensoRF:
    """σ ≈ 10 inside the box, ≈ 5e-5 outside (one rank-1 plane·line pair), and one colour
    everywhere (the colour MLP's weights zero, its output bias the logit of COLOUR)."""
    model = tensorf(
        BOX,
        [41, 41, 41],
        density_scale=1.0,
        density_rank=4,
        app_rank=4,
        app_dim=8,
        feat_pe=0,
        view_pe=0,
        mlp_width=16,
        march_block=32,
        early_stop=1e-4,
    )
    axis = torch.linspace(-1.0, 1.0, 41)
    ind = lambda half: (axis.abs() <= half + 1e-6).float()  # noqa: E731
    with torch.no_grad():
        for p in model.field.density.parameters():
            p.zero_()
        model.field.density.planes[0][0, 0] = 20.0 * ind(HALF[1])[:, None] * ind(HALF[0])[None, :]
        model.field.density.lines[0][0, 0, :, 0] = ind(HALF[2])
        for p in model.field.decoder.parameters():
            p.zero_()
        model.field.decoder.net[-1].bias.copy_(torch.logit(torch.tensor(COLOUR)))
    return model.eval()


def box_scene(folder: Path, cameras: int = 6) -> tuple[Path, Path]:
    """The box field saved as ``folder/model.pt`` and a dataset ``folder/data`` of ``cameras``
    cameras around it, 3 units away (48×36 blank images: only the cameras matter)."""
    model = box_field()
    model_path = folder / "model.pt"
    save_state(model_path, {"model_name": model.name, "model_spec": model.spec(), "model": model.state_dict()})
    data = folder / "data"
    (data / "train").mkdir(parents=True)
    w, h = 48, 36
    K = synthetic.intrinsics_for(w, h, 50.0)
    frames = []
    for i, c2w in enumerate(synthetic.orbit_cameras(cameras, radius=3.0, elevation_deg=30.0)):
        iio.imwrite(data / "train" / f"{i}.png", np.zeros((h, w, 3), np.uint8))
        frames.append({"file_path": f"train/{i}", "transform_matrix": c2w.tolist()})
    write_json(
        data / "transforms_train.json",
        {"camera_angle_x": 2 * math.atan(w / (2 * K[0, 0])), "near": 1.0, "far": 5.0, "aabb": BOX, "frames": frames},
    )
    return model_path, data
