"""Camera conventions and intrinsics.

Two conventions meet in this project:

* OpenCV / COLMAP camera: +x right, +y down, +z forward (pycolmap gives world-to-camera).
* OpenGL / Blender camera (Lego JSON, nerfstudio, instant-ngp): +x right, +y up, +z back.

Every pose inside the pipeline is a 4×4 camera-to-world matrix in the OpenGL convention,
as in the Lego transforms JSON. Conversions happen only here.
"""

from __future__ import annotations

import math

import numpy as np

# Flips the camera's y and z axes: OpenCV camera frame <-> OpenGL camera frame.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def focal_from_fov(size_px: float, fov_rad: float) -> float:
    """Focal length in pixels from a field of view across ``size_px`` pixels.

    >>> round(focal_from_fov(800, 0.6911112070083618), 1)
    1111.1
    """
    return 0.5 * size_px / math.tan(0.5 * fov_rad)


def fov_from_focal(size_px: float, focal_px: float) -> float:
    """Field of view (radians) across ``size_px`` pixels for a focal length in pixels."""
    return 2.0 * math.atan(0.5 * size_px / focal_px)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3×3 pinhole matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def c2w_opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world (…, 4, 4): OpenCV camera axes -> OpenGL camera axes (negate columns 1, 2)."""
    return np.asarray(c2w, dtype=np.float64) @ _FLIP_YZ


def c2w_opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world (…, 4, 4): OpenGL camera axes -> OpenCV camera axes (its own inverse)."""
    return np.asarray(c2w, dtype=np.float64) @ _FLIP_YZ


def w2c_opencv_to_c2w_opengl(w2c: np.ndarray) -> np.ndarray:
    """COLMAP world-to-camera (3×4 or 4×4, OpenCV) -> camera-to-world 4×4 (OpenGL)."""
    w2c = np.asarray(w2c, dtype=np.float64)
    if w2c.shape == (3, 4):
        w2c = np.vstack([w2c, [0.0, 0.0, 0.0, 1.0]])
    return c2w_opencv_to_opengl(np.linalg.inv(w2c))


def project(points: np.ndarray, c2w_gl: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of world points (N, 3) seen by an OpenGL c2w camera with K.

    Pixel (0, 0) is the top-left corner of the top-left pixel; its centre is (0.5, 0.5).
    """
    w2c_cv = np.linalg.inv(c2w_opengl_to_opencv(c2w_gl))
    cam = points @ w2c_cv[:3, :3].T + w2c_cv[:3, 3]
    uv = cam @ np.asarray(K).T
    return uv[:, :2] / uv[:, 2:3]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL camera-to-world (4, 4) at ``eye`` looking at ``target`` (camera −z towards it)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-8:  # looking straight along up: any right vector will do
        right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, back, eye
    return c2w


def orbit_poses(num: int, radius: float, elevation_deg: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(num, 4, 4) OpenGL cameras evenly around the +z axis through ``center``, looking at it."""
    center = np.asarray(center, dtype=np.float64)
    elev = np.deg2rad(elevation_deg)
    poses = []
    for az in np.linspace(0.0, 2.0 * np.pi, num, endpoint=False):
        eye = center + radius * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        poses.append(look_at(eye, center))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))
