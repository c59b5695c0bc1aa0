"""Stage ``to_transforms``: COLMAP sparse model -> Lego-style ``transforms_{train,val,test}.json``.

COLMAP's world-to-camera poses (OpenCV axes) become camera-to-world matrices (OpenGL axes,
as in the Lego JSON) through :mod:`pipeline.cameras`. The world is then normalised like the
Blender scenes: centred (on the point nearest all optical axes, or the mean camera), rotated
so that the mean camera up-vector is +z, and scaled so the cameras lie at ``transforms.radius``
from the centre on average. The applied similarity is stored, so it can be undone::

    "normalization": {"transform": T (4×4), "scale": s, ...}
    x_normalised = T @ [x_colmap, 1],  T = [[s R, -s R c], [0, 1]]

A camera-to-world pose maps as ``c2w_n = T @ c2w`` with its rotation columns divided by s.
``near``/``far`` come from the depths of the sparse points in the cameras that see them,
``aabb`` from the spread of the normalised points (both robust percentiles, padded);
``unbounded: true`` says the images show background beyond that box (see :mod:`pipeline.dataset`).

Splits: every ``transforms.test_every``-th registered frame (name order, from the first) is a
test view, the rest train; ``val`` holds the same views as ``test`` (too few frames to spare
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
import json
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
from pipeline.io import write_json_files, write_ply_points

STAGE = "to_transforms"
SPLITS = ("train", "val", "test")
NERFSTUDIO_PLY = "sparse_pc.ply"  # the name ns-process-data gives it


# ----------------------------------------------------------------------------- geometry

def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |dst - (s R src + t)|² for point sets (N, 3) (Umeyama 1991).

    >>> R = np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> src = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> s, R2, t = umeyama(src, 2 * src @ R.T + [1, 2, 3])
    >>> round(s, 6), np.allclose(R2, R), np.allclose(t, [1, 2, 3])
    (2.0, True, True)
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0  # a reflection is not a rotation
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (xs ** 2).sum(1).mean()) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3×3) taking direction ``a`` onto direction ``b``."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two 3×3 rotations."""
    cos = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def nearest_point_to_axes(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares point nearest to the lines ``origins + t dirs`` (N, 3); also the
    conditioning of the 3×3 system (its smallest over largest eigenvalue; ~0 when the
    axes are parallel, as in a forward-facing capture)."""
    d = np.asarray(dirs, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]   # projectors onto each line's normal plane
    A = P.sum(0)
    b = (P @ np.asarray(origins, float)[:, :, None]).sum(0)[:, 0]
    eig = np.linalg.eigvalsh(A)
    return np.linalg.lstsq(A, b, rcond=None)[0], float(eig[0] / eig[-1])  # lstsq: parallel axes are singular


def normalization(c2w: np.ndarray, center: str = "focus", radius: float = 4.0,
                  points: np.ndarray | None = None) -> dict:
    """The similarity that normalises a set of OpenGL c2w poses (N, 4, 4).

    Returns ``{"transform": T (4×4), "scale": s, "rotation": R, "center": c, "center_method"}``
    with ``x_n = s R (x - c)``. ``center``: ``focus`` (nearest point to all optical axes,
    falling back when the axes are nearly parallel or it lies far outside the cameras: to the
    median of the sparse ``points`` (P, 3) when given, else to ``poses``) or ``poses`` (mean
    camera position). A camera path that looks ahead, not inwards (a drone's arc, a walk down a
    street), sees a scene far larger than its own spread: centred on the points, the scale puts
    the cameras at ``radius`` from the scene rather than the scene at ten times that.
    """
    origins = c2w[:, :3, 3]
    forward = -c2w[:, :3, 2]        # OpenGL cameras look down -z
    method = center
    c = origins.mean(0)
    if center == "focus":
        focus, cond = nearest_point_to_axes(origins, forward)
        spread = np.linalg.norm(origins - c, axis=1).max() + 1e-12
        if cond > 1e-3 and np.linalg.norm(focus - c) < 3.0 * spread:
            c = focus
        elif points is not None and len(points):
            c = np.median(points, axis=0)
            method = "points (focus ill-posed)"
        else:
            method = "poses (focus ill-posed)"
    up = c2w[:, :3, 1].mean(0)      # OpenGL camera up is +y
    R = rotation_between(up, [0.0, 0.0, 1.0])
    dist = np.linalg.norm(origins - c, axis=1).mean()
    if not dist > 0:
        raise PipelineError(STAGE, "all cameras sit at one point: the model cannot be scaled")
    s = radius / dist
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = -s * R @ c
    return {"transform": T, "scale": float(s), "rotation": R, "center": c, "center_method": method}


def apply_to_poses(T: np.ndarray, scale: float, c2w: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) through the similarity T (scale ``scale``): rotations stay orthonormal."""
    out = np.einsum("ij,njk->nik", T, c2w)
    out[:, :3, :3] /= scale
    return out


def undo_on_poses(T: np.ndarray, scale: float, c2w_n: np.ndarray) -> np.ndarray:
    """The inverse of :func:`apply_to_poses`: normalised poses back to COLMAP's world."""
    out = np.einsum("ij,njk->nik", np.linalg.inv(T), c2w_n)
    out[:, :3, :3] *= scale
    return out


# ----------------------------------------------------------------------------- the stage

def _split_of(k: int, test_every: int) -> str:
    return "test" if k % test_every == 0 else "train"


# Per frame, at most this many of its sparse points go into the JSON as depth samples (those
# with the lowest reprojection error): enough to supervise depth (train.depth_weight), few
# enough that a 150-frame capture's JSON stays around a megabyte.
MAX_DEPTH_POINTS = 400
MAX_DEPTH_POINT_ERROR = 2.0   # px: a point seen worse than this is left out


def observations(rec, im, T: np.ndarray, xyz: dict) -> tuple[np.ndarray, np.ndarray]:
    """The sparse points frame ``im`` observes: their normalised positions (M, 3) (``T`` the
    similarity, ``xyz`` point id -> COLMAP position) and reprojection errors in px (M,)."""
    ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
    if not ids:
        return np.zeros((0, 3)), np.zeros(0)
    pts = np.array([xyz[i] for i in ids]) @ T[:3, :3].T + T[:3, 3]
    return pts, np.array([rec.points3D[i].error for i in ids], dtype=np.float64)


def camera_depths(pts: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Depth (M,) of points (M, 3) along the optical axis of an OpenGL camera c2w (OpenCV z = −z_gl)."""
    return -(pts - c2w[:3, 3]) @ c2w[:3, 2]


def sparse_depth(pts: np.ndarray, errors: np.ndarray, depth: np.ndarray, c2w: np.ndarray, K: np.ndarray,
                 w: int, h: int) -> list[list[float]]:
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
    return [[round(float(a), 2), round(float(b), 2), round(float(c), 4), round(float(e), 3)]
            for (a, b), c, e in zip(uv[ok], depth[keep][ok], errors[keep][ok])]


def colmap_to_transforms(colmap_dir: str | Path, undistorted_dir: str | Path, out_dir: str | Path,
                         settings: dict) -> dict[str, dict]:
    """Write ``out_dir/transforms_{train,val,test}.json`` from the sfm stage's outputs.

    ``file_path`` entries are relative to ``out_dir`` (the dataset root). ``settings`` is
    the ``transforms`` config section. Returns the three JSON objects.
    """
    import pycolmap

    colmap_dir, undistorted_dir, out_dir = Path(colmap_dir), Path(undistorted_dir), Path(out_dir)
    sfm_json = colmap_dir / "sfm.json"
    model_dir = colmap_dir / "sparse" / "0"
    if not sfm_json.is_file() or not (model_dir / "images.bin").is_file():
        raise PipelineError(STAGE, f"{colmap_dir} holds no finished COLMAP model (sfm.json, sparse/0/*.bin): "
                                   "run the sfm stage first")
    sfm = json.loads(sfm_json.read_text())
    rec = pycolmap.Reconstruction(str(model_dir))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if len(images) < 2:
        raise PipelineError(STAGE, f"the model in {model_dir} has {len(images)} registered frames: nothing to "
                                   "train on")
    missing = [im.name for im in images if not (undistorted_dir / im.name).is_file()]
    if missing:
        raise PipelineError(STAGE, f"{len(missing)} undistorted frames are missing from {undistorted_dir} "
                                   f"(e.g. {missing[0]}): rerun the sfm stage")

    c2w = np.stack([w2c_opencv_to_c2w_opengl(im.cam_from_world().matrix()) for im in images])
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    points = np.array(list(xyz.values())).reshape(-1, 3)
    norm = normalization(c2w, settings["center"], settings["radius"], points)
    T, s = norm["transform"], norm["scale"]
    c2w_n = apply_to_poses(T, s, c2w)

    # Every observation of a sparse point in the normalised cameras: its depths bound the rays
    # (near, far), the best of them supervise depth (sparse_depth).
    seen = [observations(rec, im, T, xyz) for im in images]
    frame_depths = [camera_depths(pts, pose) for (pts, _), pose in zip(seen, c2w_n)]
    depths = np.concatenate(frame_depths) if frame_depths else np.zeros(0)
    depths = depths[depths > 0]
    if len(depths) < 10 or len(xyz) < 10:
        raise PipelineError(STAGE, f"the model in {model_dir} has too few 3D points ({len(xyz)}) to bound the "
                                   "scene: rerun sfm with more frames")
    lo, hi = np.percentile(depths, settings["depth_percentiles"])
    pad = settings["depth_padding"]
    near = max(float(lo) * (1.0 - pad), 1e-3 * settings["radius"])
    far = float(hi) * (1.0 + pad)

    points_n = points @ T[:3, :3].T + T[:3, 3]
    pmin, pmax = np.percentile(points_n, settings["aabb_percentiles"], axis=0)
    grow = settings["aabb_padding"] * (pmax - pmin)
    aabb = [(pmin - grow).tolist(), (pmax + grow).tolist()]

    cam = sfm["undistorted_camera"]
    w, h = cam["w"], cam["h"]
    rel = Path(os.path.relpath(undistorted_dir.resolve(), out_dir.resolve()))
    common = {
        "camera_angle_x": fov_from_focal(w, cam["fl_x"]),
        "camera_angle_y": fov_from_focal(h, cam["fl_y"]),
        "fl_x": cam["fl_x"], "fl_y": cam["fl_y"], "cx": cam["cx"], "cy": cam["cy"], "w": w, "h": h,
        "camera_model": "PINHOLE", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "near": near, "far": far, "aabb": aabb,
        # A capture shows background in every pixel, beyond any box: the fast model then covers
        # all of space (tensorf.unbounded: auto); near/far/aabb bound the sparse points only.
        "unbounded": True,
        "normalization": {
            "transform": T.tolist(), "scale": s,
            "center_colmap": norm["center"].tolist(), "center_method": norm["center_method"],
            "radius": settings["radius"],
            "note": "x_normalised = transform @ [x_colmap, 1]; c2w_normalised = transform @ c2w_colmap "
                    "with its rotation columns divided by scale (c2w_colmap: OpenGL axes)",
        },
        "source": {"colmap": str(colmap_dir), "registered": len(images), "total": sfm.get("total"),
                   "dropped": sfm.get("dropped", [])},
    }
    out = {name: {**common, "split": name, "frames": []} for name in SPLITS}
    K = intrinsics_matrix(cam["fl_x"], cam["fl_y"], cam["cx"], cam["cy"])
    for k, (im, pose, (pts, errors), depth) in enumerate(zip(images, c2w_n, seen, frame_depths)):
        frame = {"file_path": (rel / im.name).as_posix(), "transform_matrix": pose.tolist(),
                 "colmap_image_id": int(im.image_id),
                 "sparse_depth": sparse_depth(pts, errors, depth, pose, K, w, h)}
        split = _split_of(k, settings["test_every"])
        out[split]["frames"].append(frame)
        if split == "test":
            out["val"]["frames"].append(frame)
    colours = np.array([p.color for p in rec.points3D.values()], np.uint8).reshape(-1, 3)
    write_ply_points(out_dir / NERFSTUDIO_PLY, points_n, colours)
    # One unit, train last: later stages look for transforms_train.json.
    write_json_files([(out_dir / "transforms.json", nerfstudio_transforms(common, out)),
                      *[(out_dir / f"transforms_{name}.json", out[name]) for name in ("val", "test", "train")]])
    print(f"[{STAGE}] {len(out['train']['frames'])} train / {len(out['test']['frames'])} test views, "
          f"near {near:.3f}, far {far:.3f}, scale {s:.4f} -> {out_dir}/transforms_*.json")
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
        "frames": [{"file_path": path, "transform_matrix": f["transform_matrix"],
                    "colmap_im_id": f["colmap_image_id"]} for path, f in sorted(frames.items())],
        **{f"{name}_filenames": [f["file_path"] for f in splits[name]["frames"]] for name in SPLITS},
        "applied_transform": np.eye(4)[:3].tolist(),
        "ply_file_path": NERFSTUDIO_PLY,
        "normalization": common["normalization"],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    parser.add_argument("--colmap", required=True, help="the sfm stage's folder, e.g. data/<scene>/colmap")
    parser.add_argument("--undistorted", required=True,
                        help="the undistorted frames, e.g. data/<scene>/images_undistorted")
    parser.add_argument("--out", required=True, help="dataset folder for transforms_*.json, e.g. data/<scene>")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    settings = settings_from_args(args)["transforms"]
    colmap_to_transforms(args.colmap, args.undistorted, args.out, settings)
