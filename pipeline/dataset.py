"""The one loader of Lego-style datasets (NeRF-synthetic, and what to_transforms writes).

A dataset folder holds ``transforms_{train,val,test}.json``. Each JSON has either
``camera_angle_x`` (horizontal field of view; the Lego form) or ``fl_x, fl_y, cx, cy, w, h``
(the nerfstudio / instant-ngp form; frames may override them), and ``frames`` with a relative
``file_path`` (with or without extension) and a 4×4 OpenGL camera-to-world ``transform_matrix``.
Optional top-level ``near``, ``far`` and ``aabb`` (written for captures) bound the scene.

A folder with just one ``transforms.json`` (what nerfstudio's ``ns-process-data`` and
instant-ngp's ``colmap2nerf.py`` write) loads too:

* Splits: nerfstudio's ``train_filenames`` / ``val_filenames`` / ``test_filenames`` lists when
  the JSON has them; otherwise the frames are sorted by ``file_path`` (as nerfstudio does) and
  every ``TEST_EVERY``-th (8th, from the first) is a test view, the rest train. That is
  nerfstudio's ``interval`` eval mode and the usual "LLFF hold 8"; nerfstudio's default
  ``fraction`` mode (90 % train) picks nearly the same share. ``val`` holds the test views.
* Cameras: per-frame intrinsics override the top-level ones; ``camera_model`` PINHOLE /
  SIMPLE_PINHOLE (or none, with zero distortion) load as they are; OPENCV, SIMPLE_RADIAL and
  RADIAL frames (``k1, k2, k3, p1, p2``) are undistorted on loading to a pinhole camera of
  the same size whose K (OpenCV's optimal one, alpha 0) has no pixel outside the frame; fisheye and
  other models are refused with a message. ``applied_transform``,
  ``applied_scale``, ``ply_file_path`` and instant-ngp's ``aabb_scale``/``scale``/``offset``
  describe the JSON's world for those tools and do not change the poses read here.
* Bounds: such a capture is not scaled like Lego (nerfstudio keeps COLMAP's arbitrary scale).
  When the JSON has none of ``near``/``far``/``aabb``, all its cameras (every split together,
  so train and test stay in one world) are normalised as ``to_transforms`` does: centred on
  the point nearest all optical axes (or their mean position), mean camera up rotated to +z,
  scaled to a mean distance of ``SCENE_RADIUS`` (4, like Lego's cameras). The scene box is then
  the cube of half-side ``SCENE_RADIUS / 2`` around the centre, and near/far bound every ray
  through it: near = nearest camera distance - half-diagonal (at least 2 % of the radius),
  far = farthest camera distance + half-diagonal.

Unbounded or not (``Split.unbounded``, read by the fast model's ``unbounded: auto``): a dataset
with RGBA images is bounded (its background is known); otherwise the JSON's ``unbounded`` key
says (``to_transforms`` writes ``true`` for captures: background in every pixel), and without
one a single-file dataset the loader had to normalise is unbounded, anything else bounded.
"""

from __future__ import annotations

import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import torch

from pipeline import PipelineError
from pipeline.cameras import focal_from_fov, intrinsics_matrix

STAGE = "load dataset"
# Lego (Blender) scenes fit in this box; used when a dataset gives no aabb.
DEFAULT_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
IMAGE_READERS = min(4, os.cpu_count() or 1)  # threads decoding a split's images (see load_split)
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
SINGLE_JSON = "transforms.json"  # nerfstudio / instant-ngp: one file for all frames
TEST_EVERY = 8  # ... of which every 8th (sorted by file_path) is a test view
SCENE_RADIUS = 4.0  # ... normalised to this mean camera distance when unbounded
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
# Brown-Conrady models: k1, k2 (k3) radial, p1, p2 tangential; undistorted on loading.
UNDISTORTED_MODELS = ("OPENCV", "SIMPLE_RADIAL", "RADIAL")
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclass
class Split:
    """One split of a dataset, ready for rays.

    Attributes:
        images: (N, H, W, 3) float32 in [0, 1], RGBA already composited onto the background.
        c2w: (N, 4, 4) float32 camera-to-world, OpenGL convention.
        K: (N, 3, 3) float32 intrinsics at the loaded resolution.
        names: N file paths as written in the JSON.
        near, far: ray bounds.
        aabb: (2, 3) scene box, min and max corner.
        unbounded: the images show background everywhere, beyond any box (see the module
            docstring): a model should cover all of space.
        depth_points: (P, 4) float32 ``[image index, u, v, depth]`` of the sparse points the
            frames observe (their ``sparse_depth``, u, v at the loaded resolution), or None.
    """

    images: torch.Tensor
    c2w: torch.Tensor
    K: torch.Tensor
    names: list[str]
    near: float
    far: float
    aabb: torch.Tensor
    unbounded: bool = False
    depth_points: torch.Tensor | None = None

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def __len__(self) -> int:
        return int(self.images.shape[0])


def read_transforms(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise PipelineError(
            STAGE,
            f"{path} does not exist: is this a Lego-style dataset folder "
            "(transforms_train.json, transforms_test.json, ...)?",
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(STAGE, f"{path} is not valid JSON: {exc}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise PipelineError(STAGE, f"{path} has no 'frames' list: not a transforms JSON")
    return meta


def resolve_image(root: Path, file_path, json_path: Path, index: int) -> Path:
    """The image a frame's ``file_path`` names; refused if it is absolute or leaves the dataset
    folder, directly or through a symbolic link."""
    if not isinstance(file_path, str) or not file_path.strip() or "\x00" in file_path:
        raise PipelineError(STAGE, f"{json_path}: frame {index} has no usable file_path ({file_path!r})")
    outside = PipelineError(
        STAGE,
        f"{json_path}: frame {index} file_path {file_path!r} points outside "
        f"the dataset folder {root}; refused (paths must be relative and inside it)",
    )
    if Path(file_path).is_absolute():
        raise outside
    root = root.resolve()
    for candidate in [file_path] + [file_path + ext for ext in IMAGE_EXTENSIONS]:
        try:
            real = (root / candidate).resolve()
        except (OSError, RuntimeError):  # e.g. a symlink loop
            continue
        if not real.is_relative_to(root):
            raise outside
        if real.is_file():
            return real
    raise PipelineError(
        STAGE,
        f"{json_path}: frame {index}: image {file_path!r} not found "
        f"under {root} (tried with extensions {', '.join(IMAGE_EXTENSIONS[:3])})",
    )


def load_image(path: Path, background: str) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]; an alpha channel is composited onto the background."""
    return read_image(path, background)[0]


def read_image(path: Path, background: str) -> tuple[np.ndarray, bool]:
    """:func:`load_image`, and whether the file had an alpha channel."""
    try:
        img = iio.imread(path)
    except Exception as exc:  # imageio raises many types for broken files
        raise PipelineError(STAGE, f"cannot read image {path}: {exc}") from None
    if np.issubdtype(img.dtype, np.floating):  # e.g. a float TIFF: already in [0, 1]
        img = img.astype(np.float32)
        if not np.all(np.isfinite(img)):
            raise PipelineError(STAGE, f"image {path} holds NaN or infinite values")
    else:
        img = img.astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 255.0)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    has_alpha = img.shape[-1] == 4
    if has_alpha:
        bg = 1.0 if background == "white" else 0.0
        rgb, alpha = img[..., :3], img[..., 3:]
        img = rgb * alpha + bg * (1.0 - alpha)
    return np.ascontiguousarray(img[..., :3]), has_alpha


def _number(value, what: str, where: str, low: float = 0.0, high: float = math.inf) -> float:
    """``value`` as a float in (low, high), or a PipelineError saying which key of which frame."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or not low < value < high
    ):
        raise PipelineError(STAGE, f"{where}: {what} must be a number in ({low:g}, {high:g}), got {value!r}")
    return float(value)


def frame_intrinsics(meta: dict, frame: dict, width: int, height: int, where: str = "") -> np.ndarray:
    """K of one frame at the stored image size, from per-frame keys, fl_x/…, or camera_angle_x."""

    def get(key):
        return frame.get(key, meta.get(key))

    if get("fl_x") is not None:
        fx = _number(get("fl_x"), "fl_x", where)
    elif get("camera_angle_x") is not None:
        fx = focal_from_fov(width, _number(get("camera_angle_x"), "camera_angle_x", where, 0.0, math.pi))
    else:
        raise PipelineError(STAGE, f"{where}: the JSON has neither fl_x nor camera_angle_x")
    if get("fl_y") is not None:
        fy = _number(get("fl_y"), "fl_y", where)
    elif get("camera_angle_y") is not None:
        fy = focal_from_fov(height, _number(get("camera_angle_y"), "camera_angle_y", where, 0.0, math.pi))
    else:
        fy = fx
    # Intrinsics written for another resolution (w, h keys) scale to the image actually stored.
    sx = width / _number(get("w"), "w", where) if get("w") is not None else 1.0
    sy = height / _number(get("h"), "h", where) if get("h") is not None else 1.0
    cx = _number(get("cx"), "cx", where, -math.inf) * sx if get("cx") is not None else width / 2.0
    cy = _number(get("cy"), "cy", where, -math.inf) * sy if get("cy") is not None else height / 2.0
    return intrinsics_matrix(fx * sx, fy * sy, cx, cy)


def check_pose(matrix, json_path: Path, index: int) -> np.ndarray:
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape == (3, 4):
        m = np.vstack([m, [0, 0, 0, 1]])
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise PipelineError(STAGE, f"{json_path}: frame {index}: transform_matrix must be a finite 4×4 matrix")
    rot = m[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
        raise PipelineError(
            STAGE,
            f"{json_path}: frame {index}: transform_matrix is not a rigid "
            "camera-to-world transform (its rotation is not orthonormal)",
        )
    return m


def dataset_json(root: str | Path, split: str) -> Path:
    """The JSON a split is read from: ``transforms_{split}.json``, else ``transforms.json``."""
    root = Path(root)
    per_split = root / f"transforms_{split}.json"
    if not per_split.exists() and (root / SINGLE_JSON).exists():
        return root / SINGLE_JSON
    return per_split


def _norm_path(file_path) -> str:
    return os.path.normpath(str(file_path)).replace("\\", "/") if isinstance(file_path, str) else ""


def _single_split(meta: dict, json_path: Path, split: str) -> list[int]:
    """Indices (into ``meta["frames"]``, sorted by file_path) of one split of a single-file dataset."""
    frames = meta["frames"]
    order = sorted(
        range(len(frames)),
        key=lambda i: _norm_path(frames[i].get("file_path") if isinstance(frames[i], dict) else None),
    )
    lists = {s: meta.get(f"{s}_filenames") for s in ("train", "val", "test")}
    if any(v is not None for v in lists.values()):
        wanted = lists[split] if lists[split] is not None else (lists["test"] if split == "val" else None)
        if not isinstance(wanted, list):
            raise PipelineError(
                STAGE,
                f"{json_path} lists files for some splits (train_filenames, ...) but "
                f"has no {split}_filenames list: add it, or remove all the lists",
            )
        names = {_norm_path(x) for x in wanted}
        picked = [i for i in order if _norm_path(frames[i].get("file_path")) in names]
        if len(picked) != len(names):
            found = {_norm_path(frames[i].get("file_path")) for i in picked}
            missing = sorted(names - found)
            raise PipelineError(
                STAGE,
                f"{json_path}: {split}_filenames names {len(missing)} files that are not "
                f"frames of the JSON (e.g. {missing[0]!r})",
            )
        return picked
    if split in ("val", "test"):
        return [i for k, i in enumerate(order) if k % TEST_EVERY == 0]
    return [i for k, i in enumerate(order) if k % TEST_EVERY != 0]


def _frame_poses(meta: dict, json_path: Path, indices) -> np.ndarray:
    poses = []
    for i in indices:
        frame = meta["frames"][i]
        if not isinstance(frame, dict) or "transform_matrix" not in frame:
            raise PipelineError(STAGE, f"{json_path}: frame {i} lacks transform_matrix")
        poses.append(check_pose(frame["transform_matrix"], json_path, i))
    return np.stack(poses)


def _derived_bounds(c2w_all: np.ndarray) -> dict:
    """Normalisation and bounds of a capture whose JSON gives none (see the module docstring)."""
    from pipeline.geometry import normalization

    if len(c2w_all) < 2:
        raise PipelineError(
            STAGE,
            "a single camera cannot bound a scene: the dataset needs near, far and aabb in its JSON, or more frames",
        )
    norm = normalization(c2w_all, "focus", SCENE_RADIUS)
    dist = np.linalg.norm(c2w_all[:, :3, 3] - norm["center"], axis=1) * norm["scale"]
    half = SCENE_RADIUS / 2.0
    reach = half * math.sqrt(3.0)  # centre to a corner of the box
    return {
        "transform": norm["transform"],
        "scale": norm["scale"],
        "near": max(float(dist.min()) - reach, 0.02 * SCENE_RADIUS),
        "far": float(dist.max()) + reach,
        "aabb": np.array([[-half] * 3, [half] * 3], dtype=np.float32),
        "center_method": norm["center_method"],
    }


@dataclass
class SplitCameras:
    """What a split's JSON says, before any image is read: frames, poses and bounds.

    ``near``/``far``/``aabb`` are None where neither the JSON nor a derivation gives them.
    ``normalization`` is set when the loader normalised an unbounded single-file dataset.
    """

    json_path: Path
    meta: dict
    frames: list[dict]
    indices: list[int]
    c2w: np.ndarray
    near: float | None
    far: float | None
    aabb: np.ndarray | None
    normalization: dict | None = None


def read_split(root: str | Path, split: str) -> SplitCameras:
    """Frames, OpenGL c2w poses and bounds of one split (images are not read)."""
    from pipeline.geometry import apply_to_poses

    root = Path(root)
    json_path = dataset_json(root, split)
    meta = read_transforms(json_path)
    single = json_path.name == SINGLE_JSON
    indices = _single_split(meta, json_path, split) if single else list(range(len(meta["frames"])))
    if not indices:
        raise PipelineError(
            STAGE,
            f"{json_path}: the {split} split has no frames "
            f"({len(meta['frames'])} frames in all; every {TEST_EVERY}th is a test view)",
        )
    c2w = _frame_poses(meta, json_path, indices)
    near = _number(meta["near"], "near", str(json_path), -math.inf) if "near" in meta else None
    far = _number(meta["far"], "far", str(json_path), -math.inf) if "far" in meta else None
    aabb = None
    if "aabb" in meta:
        try:
            aabb = np.asarray(meta["aabb"], dtype=np.float32)
        except (TypeError, ValueError):
            aabb = np.zeros(0)
        if aabb.shape != (2, 3) or not np.all(np.isfinite(aabb)) or not np.all(aabb[0] < aabb[1]):
            raise PipelineError(
                STAGE, f"{json_path}: aabb must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max"
            )
    normalization = None
    if single and near is None and far is None and aabb is None:
        normalization = _derived_bounds(_frame_poses(meta, json_path, range(len(meta["frames"]))))
        c2w = apply_to_poses(normalization["transform"], normalization["scale"], c2w)
        near, far, aabb = normalization["near"], normalization["far"], normalization["aabb"]
    frames = [meta["frames"][i] for i in indices]
    return SplitCameras(json_path, meta, frames, indices, c2w, near, far, aabb, normalization)


def camera_model(meta: dict, frame: dict, where: str) -> tuple[str, np.ndarray | None]:
    """The frame's camera model and, when its images need undistorting, OpenCV's
    distortion coefficients ``[k1, k2, p1, p2, k3]``; refuses models it cannot undistort."""

    def get(key):
        return frame.get(key, meta.get(key))

    coeffs = {}
    for key in DISTORTION_KEYS:
        value = get(key)
        coeffs[key] = 0.0 if value is None else _number(value, key, where, -math.inf)
    model = get("camera_model")
    distorted = any(v != 0.0 for v in coeffs.values())
    if model is None:
        # instant-ngp's colmap2nerf writes k1, k2, p1, p2 without a model: OpenCV's.
        model = "OPENCV" if distorted else "PINHOLE"
    if not isinstance(model, str):
        raise PipelineError(STAGE, f"{where}: camera_model must be a string, got {model!r}")
    if model in PINHOLE_MODELS or (model in UNDISTORTED_MODELS and not distorted):
        if distorted:
            raise PipelineError(
                STAGE,
                f"{where}: camera_model {model} has no distortion, yet the JSON gives "
                f"{', '.join(k for k, v in coeffs.items() if v)}; fix the JSON",
            )
        return model, None
    if model in UNDISTORTED_MODELS:
        if coeffs["k4"] != 0.0:
            raise PipelineError(
                STAGE, f"{where}: k4 is not part of camera_model {model}; undistort the images first or fix the JSON"
            )
        return model, np.array([coeffs["k1"], coeffs["k2"], coeffs["p1"], coeffs["p2"], coeffs["k3"]])
    raise PipelineError(
        STAGE,
        f"{where}: camera_model {model} is not supported: this loader undistorts "
        f"{', '.join(UNDISTORTED_MODELS)} and reads {', '.join(PINHOLE_MODELS)}. "
        "Undistort the images to a pinhole camera first (COLMAP image_undistorter, or "
        "ns-process-data with a perspective camera type) and set camera_model PINHOLE",
    )


def undistort(img: np.ndarray, K: np.ndarray, coeffs: np.ndarray, cache: dict) -> tuple[np.ndarray, np.ndarray]:
    """``img`` (H, W, C) seen through K and OpenCV distortion ``coeffs`` -> (the pinhole image,
    its K). The pinhole camera keeps the size and takes the K that OpenCV's
    ``getOptimalNewCameraMatrix`` gives with alpha 0: every pixel of it sees what the frame
    saw, so no border pixel is invented (the same K would reach beyond the frame wherever the
    lens distorts outwards)."""
    h, w = img.shape[:2]
    key = (h, w, K.tobytes(), coeffs.tobytes())
    if key not in cache:
        # OpenCV puts pixel centres at integers, COLMAP/nerfstudio K at +0.5: shift by half a pixel.
        K_cv = K.copy()
        K_cv[0, 2] -= 0.5
        K_cv[1, 2] -= 0.5
        new_cv, _ = cv2.getOptimalNewCameraMatrix(K_cv, coeffs, (w, h), 0.0, (w, h))
        maps = cv2.initUndistortRectifyMap(K_cv, coeffs, None, new_cv, (w, h), cv2.CV_32FC1)
        new = new_cv.copy()
        new[0, 2] += 0.5
        new[1, 2] += 0.5
        cache[key] = (maps, new)
    (map_x, map_y), new = cache[key]
    flat = cv2.remap(img, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE).clip(0.0, 1.0)
    return flat, new.copy()


def load_split(
    root: str | Path, split: str, downscale: int = 1, background: str = "white", near: float = 2.0, far: float = 6.0
) -> Split:
    """Load ``root/transforms_{split}.json`` (or the split of ``root/transforms.json``) and its images.

    Args:
        downscale: load images at 1/downscale of their size (area interpolation), K scaled too.
        background: ``white`` or ``black``, for compositing RGBA images.
        near, far: used when the JSON carries no ``near``/``far`` (and the loader derives none).
    """
    root = Path(root)
    cams = read_split(root, split)
    json_path, meta = cams.json_path, cams.meta
    paths = [resolve_image(root, frame.get("file_path"), json_path, i) for i, frame in zip(cams.indices, cams.frames)]
    images, Ks, names, depth_points = None, [], [], []
    size = None
    maps: dict = {}
    any_alpha = False
    # Decoded IMAGE_READERS at a time (PNG decoding and numpy's arithmetic release the GIL: Lego's
    # 200 test images 2.5 -> 1.35-1.8 s), each taken in order and copied into one array, so the split
    # never lies in memory twice (a list, then its stack).
    with ThreadPoolExecutor(min(IMAGE_READERS, len(paths))) as pool:
        read = pool.map(read_image, paths, [background] * len(paths))
        for n, (i, frame, path, (img, has_alpha)) in enumerate(zip(cams.indices, cams.frames, paths, read)):
            where = f"{json_path}: frame {i}"
            _, coeffs = camera_model(meta, frame, where)
            any_alpha |= has_alpha
            if size is None:
                size = img.shape[:2]
            elif img.shape[:2] != size:
                raise PipelineError(
                    STAGE,
                    f"{json_path}: frame {i} ({path.name}) is {img.shape[1]}×{img.shape[0]}, "
                    f"the first frame {size[1]}×{size[0]}: all images must share one size",
                )
            K = frame_intrinsics(meta, frame, img.shape[1], img.shape[0], where)
            if coeffs is not None:
                img, K = undistort(img, K, coeffs, maps)
            if downscale > 1:
                h, w = img.shape[0] // downscale, img.shape[1] // downscale
                K = K.copy()
                K[0] *= w / img.shape[1]
                K[1] *= h / img.shape[0]
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            depth_points.append(frame_depth_points(frame, n, img.shape[1] / size[1], coeffs, where))
            if images is None:
                images = np.empty((len(paths), *img.shape), np.float32)
            images[n] = img
            Ks.append(K)
            names.append(frame["file_path"])
    near = cams.near if cams.near is not None else float(near)
    far = cams.far if cams.far is not None else float(far)
    if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
        raise PipelineError(STAGE, f"{json_path}: near/far must satisfy 0 <= near < far, got {near}, {far}")
    aabb = cams.aabb if cams.aabb is not None else np.asarray(DEFAULT_AABB, dtype=np.float32)
    return Split(
        images=torch.from_numpy(images),
        c2w=torch.from_numpy(cams.c2w.astype(np.float32)),
        K=torch.from_numpy(np.stack(Ks).astype(np.float32)),
        names=names,
        near=near,
        far=far,
        aabb=torch.from_numpy(np.asarray(aabb, dtype=np.float32)),
        unbounded=is_unbounded(meta, json_path, any_alpha, cams.normalization is not None),
        depth_points=torch.from_numpy(np.concatenate(depth_points)) if any(len(d) for d in depth_points) else None,
    )


def frame_depth_points(frame: dict, index: int, scale: float, coeffs, where: str) -> np.ndarray:
    """(P, 4) float32 ``[index, u, v, depth]`` from the frame's ``sparse_depth`` rows ``[u, v,
    depth, error]`` (written by the to_transforms stage), u and v scaled to the loaded size.
    Empty where the frame has none, or where its image is undistorted on loading (its pixels move)."""
    rows = frame.get("sparse_depth")
    if not rows or coeffs is not None:
        return np.zeros((0, 4), np.float32)
    try:
        arr = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros((0, 0))
    if arr.ndim != 2 or arr.shape[1] < 3 or not np.all(np.isfinite(arr[:, :3])) or np.any(arr[:, 2] <= 0):
        raise PipelineError(STAGE, f"{where}: sparse_depth must be rows of [u, v, depth, error] with depth > 0")
    out = np.empty((len(arr), 4), np.float32)
    out[:, 0] = index
    out[:, 1:3] = arr[:, :2] * scale
    out[:, 3] = arr[:, 2]
    return out


def is_unbounded(meta: dict, json_path: Path, has_alpha: bool, normalised: bool) -> bool:
    """Whether a split's scene is unbounded (see the module docstring): never with RGBA images;
    else the JSON's ``unbounded`` key; else whether the loader normalised the cameras."""
    flag = meta.get("unbounded")
    if flag is not None and not isinstance(flag, bool):
        raise PipelineError(STAGE, f"{json_path}: unbounded must be true or false, got {flag!r}")
    if has_alpha:
        return False
    return normalised if flag is None else flag
