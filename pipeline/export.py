"""Stage ``export``: a trained radiance field -> files other tools open.

Writes ``out_dir`` (atomically, ``export.json`` last):

* ``mesh.ply`` and ``mesh.glb``: a triangle mesh of the field's surface with vertex colours.
  The density is sampled on a regular grid over the dataset's scene box (a capture: the box of
  its sparse points, not the contracted background) and meshed by marching cubes
  (scikit-image) at the density where one grid step turns half opaque (``ln 2 / step``:
  the level a ray would call a surface at that resolution). Each vertex takes the colour the
  field shows there to a viewer looking at it along the surface normal.
* ``points.ply``: a dense coloured point cloud, the expected depth of every
  ``export.point_stride``-th pixel of each training view where the field is opaque.
* ``cameras.json``: each training camera (name, OpenGL camera-to-world, K, size).

Colours: the PLY files carry sRGB, as MeshLab and Blender read PLY; the GLB carries linear
values, since glTF 2.0 defines COLOR_0 as linear (a viewer that follows it, three.js in the
browser, would otherwise show every colour washed out).

PLY (binary) is what MeshLab, Blender and Open3D read; GLB (binary glTF) also opens in a
browser. trimesh writes the mesh files.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch

from pipeline import PipelineError
from pipeline.checkpoint import load_state, model_from_state, pick_device
from pipeline.dataset import load_split
from pipeline.io import atomic_dir, to_uint8, write_json, write_ply_points
from pipeline.progress import bar
from pipeline.rays import get_rays

STAGE = "export"


def density_grid(model, lo: np.ndarray, hi: np.ndarray, resolution: int, chunk: int = 65536) -> np.ndarray:
    """(n_x, n_y, n_z) density per world unit at the corners of a grid over the box lo..hi whose
    longest side has ``resolution`` steps (cubic cells)."""
    step = float(np.max(hi - lo)) / resolution
    axes = [
        torch.linspace(float(a), float(a) + step * n, n + 1)
        for a, n in zip(lo, np.maximum(np.ceil((hi - lo) / step).astype(int), 1))
    ]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        sigma = torch.cat([model.density_at(grid[i : i + chunk]) for i in range(0, grid.shape[0], chunk)])
    return sigma.reshape(*[len(a) for a in axes]).numpy()


def surface_mesh(model, lo: np.ndarray, hi: np.ndarray, resolution: int, threshold) -> dict:
    """Marching cubes on :func:`density_grid`: ``vertices`` (V, 3) world, ``faces`` (F, 3),
    ``normals`` (V, 3) pointing out of the surface, ``colours`` (V, 3) uint8, ``level``."""
    from skimage.measure import marching_cubes

    step = float(np.max(hi - lo)) / resolution
    level = math.log(2.0) / step if threshold == "auto" else float(threshold)
    sigma = density_grid(model, lo, hi, resolution)
    if not sigma.min() < level < sigma.max():
        raise PipelineError(
            STAGE,
            f"the field's density never crosses the surface level {level:.3g} inside the "
            f"scene box (it ranges {sigma.min():.3g}-{sigma.max():.3g}): nothing to mesh. "
            "Train longer, or set export.density_threshold",
        )
    # Density grows into the object: "ascent" winds the faces counter-clockwise seen from outside,
    # with normals pointing out.
    verts, faces, normals, _ = marching_cubes(sigma, level, spacing=(step,) * 3, gradient_direction="ascent")
    verts = verts + lo
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(verts)).float()
        n = torch.from_numpy(np.ascontiguousarray(normals)).float()
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        # Half a step inside, where a ray that meets the surface collects its colour, seen
        # looking at the surface (against its normal).
        rgb = torch.cat(
            [
                model.colour_at(x[i : i + 65536] - 0.5 * step * n[i : i + 65536], -n[i : i + 65536])
                for i in range(0, x.shape[0], 65536)
            ]
        )
    return {
        "vertices": verts,
        "faces": faces,
        "normals": normals,
        "level": level,
        "colours": to_uint8(rgb.numpy()),
    }


def dense_points(
    model, split, stride: int, min_opacity: float, chunk: int, samples: int, progress: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) and colours (P, 3) uint8: the expected depth of every ``stride``-th pixel
    of each view of ``split`` where the rendered opacity reaches ``min_opacity``, within far."""
    xyz, rgb = [], []
    for i in bar(range(len(split)), desc=f"{STAGE}: points", disable=not progress):
        o, d = get_rays(split.height, split.width, split.K[i], split.c2w[i])
        o, d = o[::stride, ::stride].reshape(-1, 3), d[::stride, ::stride].reshape(-1, 3)
        with torch.no_grad():
            outs = [
                model(
                    o[j : j + chunk],
                    d[j : j + chunk],
                    torch.full((len(o[j : j + chunk]),), split.near),
                    torch.full((len(o[j : j + chunk]),), split.far),
                    num_samples=samples,
                    perturb=False,
                    background=None,
                )
                for j in range(0, o.shape[0], chunk)
            ]
        depth = torch.cat([r["depth"] for r in outs])
        acc = torch.cat([r["acc"] for r in outs])
        colour = torch.cat([r["rgb"] for r in outs])
        # depth is the opacity-weighted t: divided by acc it is the depth of what is seen
        t = depth / acc.clamp_min(1e-6)
        keep = (acc >= min_opacity) & (t > 0) & (t <= split.far)
        xyz.append((o[keep] + t[keep, None] * d[keep]).numpy())
        rgb.append(to_uint8(colour[keep].numpy()))
    return np.concatenate(xyz), np.concatenate(rgb)


def camera_records(split) -> list[dict]:
    return [
        {"name": name, "camera_to_world": c2w.tolist(), "K": K.tolist(), "w": split.width, "h": split.height}
        for name, c2w, K in zip(split.names, split.c2w.numpy(), split.K.numpy())
    ]


def srgb_to_linear(colours: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> uint8 linear light (the sRGB transfer function inverted).

    >>> srgb_to_linear(np.array([0, 188, 255], np.uint8))  # sRGB 188 is half the light of 255
    array([  0, 128, 255], dtype=uint8)
    """
    c = colours.astype(np.float64) / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(linear * 255.0).astype(np.uint8)


def write_mesh(mesh: dict, folder: Path) -> None:
    """``mesh.ply`` (sRGB vertex colours) and ``mesh.glb`` (linear ones) into ``folder``."""
    import trimesh

    def with_colours(rgb: np.ndarray):
        return trimesh.Trimesh(
            mesh["vertices"],
            mesh["faces"],
            vertex_normals=mesh["normals"],
            vertex_colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1),
            process=False,
        )

    with_colours(mesh["colours"]).export(folder / "mesh.ply", encoding="binary")
    with_colours(srgb_to_linear(mesh["colours"])).export(folder / "mesh.glb")


def export_summary(model_path, data_dir, mesh: dict, points, cfg: dict, lo, hi, views: int) -> dict:
    """export.json's contents (the stage adds its seconds)."""
    return {
        "stage": STAGE,
        "model": str(model_path),
        "data": str(data_dir),
        "mesh": {
            "vertices": int(len(mesh["vertices"])),
            "faces": int(len(mesh["faces"])),
            "density_level": mesh["level"],
            "resolution": cfg["resolution"],
            "box": [lo.tolist(), hi.tolist()],
        },
        "points": {
            "count": int(len(points)),
            "stride": cfg["point_stride"],
            "min_opacity": cfg["min_opacity"],
            "views": views,
        },
        "cameras": views,
    }


def export_scene(
    model_path: str | Path, data_dir: str | Path, out_dir: str | Path, settings: dict, *, progress: bool = True
) -> dict:
    """Mesh, dense points and cameras of a trained model (see the module docstring)."""
    t0 = time.perf_counter()
    cfg = settings["export"]
    device = pick_device(settings["device"])
    model = model_from_state(load_state(Path(model_path)), model_path).to(device).eval()
    split = load_split(
        data_dir, "train", settings["downscale"], settings["background"], settings["near"], settings["far"]
    )
    lo, hi = split.aabb.double().numpy()
    mesh = surface_mesh(model, lo, hi, cfg["resolution"], cfg["density_threshold"])
    points, colours = dense_points(
        model,
        split,
        cfg["point_stride"],
        cfg["min_opacity"],
        settings["evaluate"]["chunk"],
        settings["evaluate"]["samples"],
        progress,
    )
    summary = export_summary(model_path, data_dir, mesh, points, cfg, lo, hi, len(split))
    with atomic_dir(out_dir) as tmp:
        write_mesh(mesh, tmp)
        write_ply_points(tmp / "points.ply", points, colours)
        write_json(
            tmp / "cameras.json",
            {"convention": "OpenGL camera-to-world (x right, y up, z back)", "cameras": camera_records(split)},
        )
        summary["seconds"] = round(time.perf_counter() - t0, 3)
        write_json(tmp / "export.json", summary)
    print(
        f"[{STAGE}] mesh {summary['mesh']['vertices']} vertices / {summary['mesh']['faces']} faces, "
        f"{summary['points']['count']} points, {len(split)} cameras -> {out_dir}"
    )
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_model_stage_arguments

    add_model_stage_arguments(
        parser, "the dataset it was trained on (data/<scene>)", "output folder, e.g. results/export/<scene>"
    )


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import start_model_stage

    settings = start_model_stage(args, STAGE)
    export_scene(args.model, args.data, args.out, settings, progress=not args.no_progress)
