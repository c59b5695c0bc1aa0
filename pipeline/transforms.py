"""Stage ``to_transforms``: COLMAP sparse model -> Lego-style ``transforms_{train,val,test}.json``.

COLMAP's world-to-camera poses (OpenCV axes) become camera-to-world matrices (OpenGL axes,
as in the Lego JSON) through :mod:`pipeline.cameras`. The world is then normalised like the
Blender scenes: centred (on the point nearest all optical axes, or the mean camera), rotated
so that the mean camera up-vector is +z, and scaled so the cameras lie at ``transforms.radius``
from the centre on average. The applied similarity is stored, so it can be undone::

    "normalization": {"transform": T (4×4), "scale": s, ...}
    x_normalised = T @ [x_colmap, 1],  T = [[s R, -s R c], [0, 1]]

A camera-to-world pose maps as ``c2w_n = T @ c2w`` with its rotation columns divided by s
(the similarity and its helpers: :mod:`pipeline.geometry`).
``near``/``far`` come from the depths of the sparse points in the cameras that see them,
``aabb`` from the spread of the normalised points (both robust percentiles, padded);
``unbounded: true`` says the images show background beyond that box (see :mod:`pipeline.dataset`).

Splits: every ``transforms.test_every``-th frame of the capture (name order, from the first,
counted over all frames sfm was given) is a test view if it registered, the rest train
(:func:`split_of_frames`); ``val`` holds the same views as ``test`` (too few frames to spare
for a third split; val only steers nothing here).

Intrinsics are those of the undistorted pinhole frames written by ``sfm`` (``sfm.json``):
``camera_angle_x/y``, ``fl_x, fl_y, cx, cy, w, h``, ``camera_model: PINHOLE`` and zero
distortion, so the JSON also loads in nerfstudio and instant-ngp.

The same dataset in nerfstudio's own layout (``ns-train nerfacto --data data/<scene>``): one
``transforms.json`` with every registered frame, the same splits as ``train_filenames`` /
``val_filenames`` / ``test_filenames``, ``applied_transform`` (identity: poses and points are
both in the normalised world) and ``ply_file_path: sparse_pc.ply``, the sparse points in that
world with their colours (splatfacto starts from them).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from pipeline import PipelineError
from pipeline.cameras import (
    fov_from_focal,
    intrinsics_matrix,
    project,
    w2c_opencv_to_c2w_opengl,
)
from pipeline.geometry import apply_to_poses, camera_depths, normalization
from pipeline.io import write_json_files, write_ply_points
from pipeline.records import SfmRecord

STAGE = "to_transforms"
SPLITS = ("train", "val", "test")
NERFSTUDIO_PLY = "sparse_pc.ply"  # the name ns-process-data gives it


# ----------------------------------------------------------------------------- the stage


def split_of_frames(frames: list[str], registered: list[str], test_every: int) -> dict[str, str]:
    """``{name: "train" | "test"}`` for the ``registered`` frames: every ``test_every``-th of
    all the capture's ``frames`` (name order, from the first) is a test view if it registered.

    Counted over all frames, not the registered ones, so that a frame more or less registered
    does not move the test set (the kitchen's 25 photos: 00, 08, 16, 24 whether photo 01
    registers or not; counted over the registered ones, 00, 09, 17 without it). If none of
    those registered, the first registered frame is the test view.

    >>> split_of_frames(["a", "b", "c", "d"], ["a", "c", "d"], 2)
    {'a': 'test', 'c': 'test', 'd': 'train'}
    >>> split_of_frames(["a", "b", "c"], ["b", "c"], 2)
    {'b': 'train', 'c': 'test'}
    """
    position = {name: i for i, name in enumerate(sorted(set(frames) | set(registered)))}
    split = {name: "test" if position[name] % test_every == 0 else "train" for name in registered}
    if registered and "test" not in split.values():
        split[min(registered)] = "test"
    return split


# Per frame, at most this many of its sparse points go into the JSON as depth samples (those
# with the lowest reprojection error): enough to supervise depth (train.depth_weight), few
# enough that a 150-frame capture's JSON stays around a megabyte.
MAX_DEPTH_POINTS = 400
MAX_DEPTH_POINT_ERROR = 2.0  # px: a point seen worse than this is left out


def observations(rec, im, T: np.ndarray, xyz: dict) -> tuple[np.ndarray, np.ndarray]:
    """The sparse points frame ``im`` observes: their normalised positions (M, 3) (``T`` the
    similarity, ``xyz`` point id -> COLMAP position) and reprojection errors in px (M,)."""
    ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
    if not ids:
        return np.zeros((0, 3)), np.zeros(0)
    pts = np.array([xyz[i] for i in ids]) @ T[:3, :3].T + T[:3, 3]
    return pts, np.array([rec.points3D[i].error for i in ids], dtype=np.float64)


def sparse_depth(
    pts: np.ndarray, errors: np.ndarray, depth: np.ndarray, c2w: np.ndarray, K: np.ndarray, w: int, h: int
) -> list[list[float]]:
    """A frame's observed sparse points (:func:`observations`, their ``depth`` in the frame) as
    ``[u, v, depth, error]`` rows: where each lies in the undistorted pinhole frame (K, w × h;
    pixel corners at 0, as :func:`project`), its depth and its reprojection error in px. The
    MAX_DEPTH_POINTS best seen within MAX_DEPTH_POINT_ERROR px, best first."""
    good = np.nonzero(errors <= MAX_DEPTH_POINT_ERROR)[0]
    keep = good[np.argsort(errors[good], kind="stable")][:MAX_DEPTH_POINTS]
    if not len(keep):
        return []
    uv = project(pts[keep], c2w, K)
    ok = (depth[keep] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return [
        [round(float(a), 2), round(float(b), 2), round(float(c), 4), round(float(e), 3)]
        for (a, b), c, e in zip(uv[ok], depth[keep][ok], errors[keep][ok])
    ]


def colmap_to_transforms(
    colmap_dir: str | Path, undistorted_dir: str | Path, out_dir: str | Path, settings: dict
) -> dict[str, dict]:
    """Write ``out_dir/transforms_{train,val,test}.json`` from the sfm stage's outputs.

    ``file_path`` entries are relative to ``out_dir`` (the dataset root). ``settings`` is
    the ``transforms`` config section. Returns the three JSON objects.
    """
    colmap_dir, undistorted_dir, out_dir = Path(colmap_dir), Path(undistorted_dir), Path(out_dir)
    sfm, rec, images = _read_sfm_outputs(colmap_dir, undistorted_dir)
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    points = np.array(list(xyz.values())).reshape(-1, 3)
    norm, c2w_n = _normalised_poses(images, points, settings)
    T = norm["transform"]
    # Every observation of a sparse point in the normalised cameras: its depths bound the rays
    # (near, far), the best of them supervise depth (sparse_depth).
    seen = [observations(rec, im, T, xyz) for im in images]
    frame_depths = [camera_depths(pts, pose) for (pts, _), pose in zip(seen, c2w_n)]
    near, far = _depth_bounds(frame_depths, len(xyz), colmap_dir / "sparse" / "0", settings)
    points_n = points @ T[:3, :3].T + T[:3, 3]
    common = _common_fields(
        sfm, colmap_dir, norm, near, far, _aabb(points_n, settings), len(images), settings["radius"]
    )
    rel = Path(os.path.relpath(undistorted_dir.resolve(), out_dir.resolve()))  # file_path's folder
    frames = [entry.name for entry in sfm.images]  # every frame sfm was given, registered or not
    splits = split_of_frames(frames, [im.name for im in images], settings["test_every"])
    out = _split_frames(common, rel, images, c2w_n, seen, frame_depths, splits)
    colours = np.array([p.color for p in rec.points3D.values()], np.uint8).reshape(-1, 3)
    write_ply_points(out_dir / NERFSTUDIO_PLY, points_n, colours)
    # One unit, train last: later stages look for transforms_train.json.
    write_json_files(
        [
            (out_dir / "transforms.json", nerfstudio_transforms(common, out)),
            *[(out_dir / f"transforms_{name}.json", out[name]) for name in ("val", "test", "train")],
        ]
    )
    print(
        f"[{STAGE}] {len(out['train']['frames'])} train / {len(out['test']['frames'])} test views, "
        f"near {near:.3f}, far {far:.3f}, scale {norm['scale']:.4f} -> {out_dir}/transforms_*.json"
    )
    return out


def _read_sfm_outputs(colmap_dir: Path, undistorted_dir: Path) -> tuple[SfmRecord, object, list]:
    """sfm.json (checked), the COLMAP model, and its registered images in name order; refuses
    a model with fewer than two of them or whose undistorted frames are missing."""
    import pycolmap

    sfm_json = colmap_dir / "sfm.json"
    model_dir = colmap_dir / "sparse" / "0"
    if not sfm_json.is_file() or not (model_dir / "images.bin").is_file():
        raise PipelineError(
            STAGE, f"{colmap_dir} holds no finished COLMAP model (sfm.json, sparse/0/*.bin): run the sfm stage first"
        )
    sfm = SfmRecord.read(sfm_json, STAGE)
    rec = pycolmap.Reconstruction(str(model_dir))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if len(images) < 2:
        raise PipelineError(STAGE, f"the model in {model_dir} has {len(images)} registered frames: nothing to train on")
    missing = [im.name for im in images if not (undistorted_dir / im.name).is_file()]
    if missing:
        raise PipelineError(
            STAGE,
            f"{len(missing)} undistorted frames are missing from {undistorted_dir} "
            f"(e.g. {missing[0]}): rerun the sfm stage",
        )
    return sfm, rec, images


def _normalised_poses(images: list, points: np.ndarray, settings: dict) -> tuple[dict, np.ndarray]:
    """The normalising similarity (:func:`pipeline.geometry.normalization`) of the registered
    cameras, and their OpenGL c2w poses (N, 4, 4) in the normalised world."""
    c2w = np.stack([w2c_opencv_to_c2w_opengl(im.cam_from_world().matrix()) for im in images])
    norm = normalization(c2w, settings["center"], settings["radius"], points)
    return norm, apply_to_poses(norm["transform"], norm["scale"], c2w)


def _depth_bounds(
    frame_depths: list[np.ndarray], n_points: int, model_dir: Path, settings: dict
) -> tuple[float, float]:
    """(near, far): robust percentiles of every observed point depth, padded."""
    depths = np.concatenate(frame_depths) if frame_depths else np.zeros(0)
    depths = depths[depths > 0]
    if len(depths) < 10 or n_points < 10:
        raise PipelineError(
            STAGE,
            f"the model in {model_dir} has too few 3D points ({n_points}) to bound the "
            "scene: rerun sfm with more frames",
        )
    lo, hi = np.percentile(depths, settings["depth_percentiles"])
    pad = settings["depth_padding"]
    near = max(float(lo) * (1.0 - pad), 1e-3 * settings["radius"])
    return near, float(hi) * (1.0 + pad)


def _aabb(points_n: np.ndarray, settings: dict) -> list[list[float]]:
    """[[xmin, ymin, zmin], [xmax, ymax, zmax]]: robust percentiles of the normalised points (P, 3), padded."""
    pmin, pmax = np.percentile(points_n, settings["aabb_percentiles"], axis=0)
    grow = settings["aabb_padding"] * (pmax - pmin)
    return [(pmin - grow).tolist(), (pmax + grow).tolist()]


def _common_fields(
    sfm: SfmRecord, colmap_dir: Path, norm: dict, near: float, far: float, aabb: list, registered: int, radius: float
) -> dict:
    """What the three split JSONs share: intrinsics, bounds, the normalisation, the source."""
    cam = sfm.undistorted_camera
    w, h = cam["w"], cam["h"]
    return {
        "camera_angle_x": fov_from_focal(w, cam["fl_x"]),
        "camera_angle_y": fov_from_focal(h, cam["fl_y"]),
        "fl_x": cam["fl_x"],
        "fl_y": cam["fl_y"],
        "cx": cam["cx"],
        "cy": cam["cy"],
        "w": w,
        "h": h,
        "camera_model": "PINHOLE",
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "near": near,
        "far": far,
        "aabb": aabb,
        # A capture shows background in every pixel, beyond any box: the fast model then covers
        # all of space (tensorf.unbounded: auto); near/far/aabb bound the sparse points only.
        "unbounded": True,
        "normalization": {
            "transform": norm["transform"].tolist(),
            "scale": norm["scale"],
            "center_colmap": norm["center"].tolist(),
            "center_method": norm["center_method"],
            "radius": radius,
            "note": "x_normalised = transform @ [x_colmap, 1]; c2w_normalised = transform @ c2w_colmap "
            "with its rotation columns divided by scale (c2w_colmap: OpenGL axes)",
        },
        "source": {"colmap": str(colmap_dir), "registered": registered, "total": sfm.total, "dropped": sfm.dropped},
    }


def _split_frames(
    common: dict, rel: Path, images: list, c2w_n: np.ndarray, seen: list, frame_depths: list, splits: dict[str, str]
) -> dict[str, dict]:
    """The three split JSONs: ``common`` and each registered frame in its split (``splits``, see
    :func:`split_of_frames`; val: the test views), its image at ``rel/<name>``;
    ``seen``/``frame_depths``: per frame, its observed points with their errors
    (:func:`observations`) and depths."""
    cam = common
    K = intrinsics_matrix(cam["fl_x"], cam["fl_y"], cam["cx"], cam["cy"])
    out = {name: {**common, "split": name, "frames": []} for name in SPLITS}
    for im, pose, (pts, errors), depth in zip(images, c2w_n, seen, frame_depths):
        frame = {
            "file_path": (rel / im.name).as_posix(),
            "transform_matrix": pose.tolist(),
            "colmap_image_id": int(im.image_id),
            "sparse_depth": sparse_depth(pts, errors, depth, pose, K, cam["w"], cam["h"]),
        }
        split = splits[im.name]
        out[split]["frames"].append(frame)
        if split == "test":
            out["val"]["frames"].append(frame)
    return out


def nerfstudio_transforms(common: dict, splits: dict[str, dict]) -> dict:
    """nerfstudio's ``transforms.json`` (its ``nerfstudio-data`` parser; the layout
    ``ns-process-data`` writes) for the frames of ``splits`` (our three split JSONs): OPENCV
    intrinsics with zero distortion (the frames are undistorted), every frame once in name
    order, the splits by file name, the sparse points beside it."""
    frames = {f["file_path"]: f for split in splits.values() for f in split["frames"]}
    return {
        "camera_model": "OPENCV",
        **{k: common[k] for k in ("w", "h", "fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")},
        "frames": [
            {"file_path": path, "transform_matrix": f["transform_matrix"], "colmap_im_id": f["colmap_image_id"]}
            for path, f in sorted(frames.items())
        ],
        **{f"{name}_filenames": [f["file_path"] for f in splits[name]["frames"]] for name in SPLITS},
        "applied_transform": np.eye(4)[:3].tolist(),
        "ply_file_path": NERFSTUDIO_PLY,
        "normalization": common["normalization"],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    parser.add_argument("--colmap", required=True, help="the sfm stage's folder, e.g. data/<scene>/colmap")
    parser.add_argument(
        "--undistorted", required=True, help="the undistorted frames, e.g. data/<scene>/images_undistorted"
    )
    parser.add_argument("--out", required=True, help="dataset folder for transforms_*.json, e.g. data/<scene>")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    settings = settings_from_args(args)["transforms"]
    colmap_to_transforms(args.colmap, args.undistorted, args.out, settings)
