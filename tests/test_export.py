"""export: a field of known shape and colour -> mesh (PLY, GLB), dense points, cameras, each
read back with a reader of its own (plyfile; the GLB's container parsed here from the glTF 2.0
specification) and checked against the shape."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from model_fixtures import BOX, COLOUR, HALF, box_field, box_scene
from plyfile import PlyData

from pipeline import PipelineError
from pipeline.export import export_scene, surface_mesh
from tests.capture_fixtures import default_settings


@pytest.fixture
def scene(tmp_path) -> tuple[Path, Path]:
    """The box field as a checkpoint, and a dataset of 6 cameras around it (blank images: the
    export reads only the cameras)."""
    return box_scene(tmp_path)


def box_distance(x: np.ndarray) -> np.ndarray:
    """Distance of points (N, 3) to the box's surface."""
    q = np.abs(x) - HALF
    outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
    return np.where(outside > 0, outside, -q.max(-1))


def settings(**export) -> dict:
    s = default_settings()
    s["export"].update({"resolution": 48, "density_threshold": 1.0, "point_stride": 2, **export})
    return s


def read_glb(path: Path) -> tuple[dict, bytes]:
    """(the glTF JSON, the binary chunk) of a GLB file (glTF 2.0 spec, "GLB File Format")."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    json_len, json_type = struct.unpack_from("<I4s", data, 12)
    assert json_type == b"JSON"
    meta = json.loads(data[20 : 20 + json_len])
    bin_len, bin_type = struct.unpack_from("<I4s", data, 20 + json_len)
    assert bin_type == b"BIN\0"
    return meta, data[28 + json_len : 28 + json_len + bin_len]


def test_the_mesh_of_a_box_field_is_the_box_in_its_colour(scene, tmp_path):
    model_path, data = scene
    summary = export_scene(model_path, data, tmp_path / "export", settings(), progress=False)
    out = tmp_path / "export"
    assert sorted(p.name for p in out.iterdir()) == [
        "cameras.json",
        "export.json",
        "mesh.glb",
        "mesh.ply",
        "points.ply",
    ]
    ply = PlyData.read(str(out / "mesh.ply"))
    v = ply["vertex"]
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(float)
    assert len(xyz) == summary["mesh"]["vertices"] > 100 and ply["face"].count == summary["mesh"]["faces"]
    step = 2.0 / 48
    assert np.allclose(xyz.min(0), -HALF, atol=1.5 * step) and np.allclose(xyz.max(0), HALF, atol=1.5 * step)
    assert np.abs(box_distance(xyz)).max() < 1.5 * step  # every vertex on the box's surface
    rgb = np.stack([v["red"], v["green"], v["blue"]], -1).astype(int)
    assert np.abs(rgb - np.array(COLOUR) * 255).max() <= 1  # the field's colour, in RGB order
    normals = np.stack([v["nx"], v["ny"], v["nz"]], -1)
    face = np.argmax(np.abs(xyz) / HALF, -1)  # the face a vertex is nearest to
    outward = np.sign(xyz[np.arange(len(xyz)), face]) * normals[np.arange(len(xyz)), face]
    assert (outward > 0.5).mean() > 0.9  # normals point out of the box
    faces = np.stack(ply["face"]["vertex_indices"])
    a, b, c = xyz[faces[:, 0]], xyz[faces[:, 1]], xyz[faces[:, 2]]
    winding = np.einsum("ij,ij->i", np.cross(b - a, c - a), (a + b + c) / 3)
    assert (winding > 0).mean() > 0.9  # counter-clockwise seen from outside

    meta, blob = read_glb(out / "mesh.glb")
    primitive = meta["meshes"][0]["primitives"][0]
    position = meta["accessors"][primitive["attributes"]["POSITION"]]
    assert position["count"] == len(xyz) and position["type"] == "VEC3"
    assert np.allclose(position["min"], xyz.min(0), atol=1e-5) and np.allclose(position["max"], xyz.max(0), atol=1e-5)
    assert meta["accessors"][primitive["indices"]]["count"] == 3 * summary["mesh"]["faces"]
    # glTF's COLOR_0 is linear light: the box's sRGB colour, linearised.
    colour = meta["accessors"][primitive["attributes"]["COLOR_0"]]
    view = meta["bufferViews"][colour["bufferView"]]
    assert colour["componentType"] == 5121 and colour["normalized"]  # UNSIGNED_BYTE, [0, 1]
    width = {"VEC3": 3, "VEC4": 4}[colour["type"]]
    start = view.get("byteOffset", 0) + colour.get("byteOffset", 0)
    stride = view.get("byteStride", width)
    values = np.frombuffer(blob[start : start + stride * colour["count"]], np.uint8).reshape(-1, stride)[:, :3]
    linear = (np.array(COLOUR) + 0.055) / 1.055
    linear = np.where(np.array(COLOUR) <= 0.04045, np.array(COLOUR) / 12.92, linear**2.4) * 255
    assert np.abs(values.astype(float) - linear).max() <= 1.5


def test_dense_points_lie_on_the_box_and_cameras_are_the_training_ones(scene, tmp_path):
    model_path, data = scene
    summary = export_scene(model_path, data, tmp_path / "export", settings(), progress=False)
    v = PlyData.read(str(tmp_path / "export" / "points.ply"))["vertex"]
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(float)
    assert len(xyz) == summary["points"]["count"] > 50
    # expected depth of a ray into a σ = 10 box: ~0.1 past the face (1/σ), never through it
    d = box_distance(xyz)
    assert np.median(d) < 0.12 and d.max() < 0.35 and (np.abs(xyz) <= HALF + 0.02).all()
    rgb = np.stack([v["red"], v["green"], v["blue"]], -1).astype(int)
    assert np.abs(np.median(rgb, 0) - np.array(COLOUR) * 255).max() <= 3
    cams = json.loads((tmp_path / "export" / "cameras.json").read_text())["cameras"]
    truth = json.loads((data / "transforms_train.json").read_text())["frames"]
    assert np.allclose([c["camera_to_world"] for c in cams], [f["transform_matrix"] for f in truth], atol=1e-6)


def test_a_field_with_no_surface_in_the_box_is_refused_with_the_key_to_change(scene, tmp_path):
    model_path, data = scene
    model = box_field()
    with pytest.raises(PipelineError, match=r"\[export\].*never crosses.*export.density_threshold"):
        surface_mesh(model, np.array(BOX[0]), np.array(BOX[1]), 32, 1e6)
    assert not (tmp_path / "export").exists()


def test_the_command_line_stage(scene, tmp_path, subprocess_env):
    model_path, data = scene
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "export",
        "--model",
        str(model_path),
        "--data",
        str(data),
        "--out",
        str(tmp_path / "cli"),
        "--set",
        "export.resolution=32",
        "--set",
        "export.density_threshold=1.0",
    ]
    done = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "[export] mesh" in done.stdout and (tmp_path / "cli" / "mesh.glb").is_file()
