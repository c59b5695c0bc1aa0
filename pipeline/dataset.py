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


def resolve_image(root: Path, file_path: str, json_path: Path, index: int) -> Path:
    """The image a frame's ``file_path`` names, refused if it leaves the dataset folder."""
    if not isinstance(file_path, str) or not file_path:
        raise PipelineError(STAGE, f"{json_path}: frame {index} has no file_path")
    root = root.resolve()
    base = (root / file_path)
    candidates = [base] + [base.with_name(base.name + ext) for ext in IMAGE_EXTENSIONS]
    for cand in candidates:
        if cand.is_file():
            real = cand.resolve()
            if not real.is_relative_to(root):
                raise PipelineError(STAGE, f"{json_path}: frame {index} file_path {file_path!r} "
                                           f"points outside the dataset folder {root}; refused")
            return real
    raise PipelineError(STAGE, f"{json_path}: frame {index}: image {file_path!r} not found "
                               f"under {root} (tried with extensions {', '.join(IMAGE_EXTENSIONS[:3])})")


def load_image(path: Path, background: str) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]; an alpha channel is composited onto the background."""
    try:
        img = iio.imread(path)
    except Exception as exc:  # imageio raises many types for broken files
        raise PipelineError(STAGE, f"cannot read image {path}: {exc}") from None
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.shape[-1] == 4:
        bg = 1.0 if background == "white" else 0.0
        rgb, alpha = img[..., :3], img[..., 3:]
        img = rgb * alpha + bg * (1.0 - alpha)
    return np.ascontiguousarray(img[..., :3])


def frame_intrinsics(meta: dict, frame: dict, width: int, height: int) -> np.ndarray:
    """K of one frame at the stored image size, from per-frame keys, fl_x/…, or camera_angle_x."""
    def get(key):
        return frame.get(key, meta.get(key))

    fx, fy = get("fl_x"), get("fl_y")
    if fx is None:
        if get("camera_angle_x") is None:
            raise PipelineError(STAGE, "the JSON has neither fl_x nor camera_angle_x")
        fx = focal_from_fov(width, float(get("camera_angle_x")))
    if fy is None:
        fy = focal_from_fov(height, float(get("camera_angle_y"))) if get("camera_angle_y") is not None else fx
    # Intrinsics written for another resolution (w, h keys) scale to the image actually stored.
    w_ref, h_ref = get("w"), get("h")
    sx = width / float(w_ref) if w_ref else 1.0
    sy = height / float(h_ref) if h_ref else 1.0
    cx = float(get("cx")) * sx if get("cx") is not None else width / 2.0
    cy = float(get("cy")) * sy if get("cy") is not None else height / 2.0
    return intrinsics_matrix(float(fx) * sx, float(fy) * sy, cx, cy)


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
        K = frame_intrinsics(meta, frame, img.shape[1], img.shape[0])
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
    near = float(meta.get("near", near))
    far = float(meta.get("far", far))
    if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
        raise PipelineError(STAGE, f"{json_path}: near/far must satisfy 0 <= near < far, got {near}, {far}")
    aabb = np.asarray(meta.get("aabb", DEFAULT_AABB), dtype=np.float32)
    return Split(
        images=torch.from_numpy(np.stack(images)),
        c2w=torch.from_numpy(np.stack(poses).astype(np.float32)),
        K=torch.from_numpy(np.stack(Ks).astype(np.float32)),
        names=names, near=near, far=far, aabb=torch.from_numpy(aabb),
    )
