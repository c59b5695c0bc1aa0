"""The one loader of Lego-style datasets (NeRF-synthetic, and what to_transforms writes).

A dataset folder holds ``transforms_{train,val,test}.json``. Each JSON has either
``camera_angle_x`` (horizontal field of view; the Lego form) or ``fl_x, fl_y, cx, cy, w, h``
(the nerfstudio / instant-ngp form; frames may override them), and ``frames`` with a relative
``file_path`` (with or without extension) and a 4×4 OpenGL camera-to-world ``transform_matrix``.
Optional top-level ``near``, ``far`` and ``aabb`` (written for captures) bound the scene.
"""

from __future__ import annotations

import json
import math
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
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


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
    """

    images: torch.Tensor
    c2w: torch.Tensor
    K: torch.Tensor
    names: list[str]
    near: float
    far: float
    aabb: torch.Tensor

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
        raise PipelineError(STAGE, f"{path} does not exist: is this a Lego-style dataset folder "
                                   "(transforms_train.json, transforms_test.json, ...)?") from None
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
    outside = PipelineError(STAGE, f"{json_path}: frame {index} file_path {file_path!r} points outside "
                                   f"the dataset folder {root}; refused (paths must be relative and inside it)")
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
    raise PipelineError(STAGE, f"{json_path}: frame {index}: image {file_path!r} not found "
                               f"under {root} (tried with extensions {', '.join(IMAGE_EXTENSIONS[:3])})")


def load_image(path: Path, background: str) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]; an alpha channel is composited onto the background."""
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
    if img.shape[-1] == 4:
        bg = 1.0 if background == "white" else 0.0
        rgb, alpha = img[..., :3], img[..., 3:]
        img = rgb * alpha + bg * (1.0 - alpha)
    return np.ascontiguousarray(img[..., :3])


def _number(value, what: str, where: str, low: float = 0.0, high: float = math.inf) -> float:
    """``value`` as a float in (low, high), or a PipelineError saying which key of which frame."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not low < value < high:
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
        raise PipelineError(STAGE, f"{json_path}: frame {index}: transform_matrix is not a rigid "
                                   "camera-to-world transform (its rotation is not orthonormal)")
    return m


def load_split(root: str | Path, split: str, downscale: int = 1, background: str = "white",
               near: float = 2.0, far: float = 6.0) -> Split:
    """Load ``root/transforms_{split}.json`` and its images.

    Args:
        downscale: load images at 1/downscale of their size (area interpolation), K scaled too.
        background: ``white`` or ``black``, for compositing RGBA images.
        near, far: used when the JSON carries no ``near``/``far``.
    """
    root = Path(root)
    json_path = root / f"transforms_{split}.json"
    meta = read_transforms(json_path)
    images, poses, Ks, names = [], [], [], []
    size = None
    for i, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict) or "transform_matrix" not in frame:
            raise PipelineError(STAGE, f"{json_path}: frame {i} lacks transform_matrix")
        path = resolve_image(root, frame.get("file_path"), json_path, i)
        img = load_image(path, background)
        if size is None:
            size = img.shape[:2]
        elif img.shape[:2] != size:
            raise PipelineError(STAGE, f"{json_path}: frame {i} ({path.name}) is {img.shape[1]}×{img.shape[0]}, "
                                       f"the first frame {size[1]}×{size[0]}: all images must share one size")
        K = frame_intrinsics(meta, frame, img.shape[1], img.shape[0], f"{json_path}: frame {i}")
        if downscale > 1:
            h, w = img.shape[0] // downscale, img.shape[1] // downscale
            K = K.copy()
            K[0] *= w / img.shape[1]
            K[1] *= h / img.shape[0]
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        images.append(img)
        poses.append(check_pose(frame["transform_matrix"], json_path, i))
        Ks.append(K)
        names.append(frame["file_path"])
    near = _number(meta["near"], "near", str(json_path), -math.inf) if "near" in meta else float(near)
    far = _number(meta["far"], "far", str(json_path), -math.inf) if "far" in meta else float(far)
    if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
        raise PipelineError(STAGE, f"{json_path}: near/far must satisfy 0 <= near < far, got {near}, {far}")
    try:
        aabb = np.asarray(meta.get("aabb", DEFAULT_AABB), dtype=np.float32)
    except (TypeError, ValueError):
        aabb = np.zeros(0)
    if aabb.shape != (2, 3) or not np.all(np.isfinite(aabb)) or not np.all(aabb[0] < aabb[1]):
        raise PipelineError(STAGE, f"{json_path}: aabb must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] "
                                   "with min < max")
    return Split(
        images=torch.from_numpy(np.stack(images)),
        c2w=torch.from_numpy(np.stack(poses).astype(np.float32)),
        K=torch.from_numpy(np.stack(Ks).astype(np.float32)),
        names=names, near=near, far=far, aabb=torch.from_numpy(aabb),
    )
