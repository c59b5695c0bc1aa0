"""Pure geometry of camera sets (numpy only): similarity fits, rotations, the point the
cameras look at, and the normalising similarity of :mod:`pipeline.transforms`.

Poses are OpenGL camera-to-world matrices (N, 4, 4) as everywhere in the pipeline (see
:mod:`pipeline.cameras`); points are (N, 3). The to_transforms stage and the dataset loader
(which normalises a single-file capture the same way) share these.
"""

from __future__ import annotations

import numpy as np

from pipeline import PipelineError

# normalization() fails as the to_transforms stage did before it moved here (the dataset
# loader's derived bounds raise the same message).
STAGE = "to_transforms"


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
    s = float(np.trace(np.diag(S) @ D) / (xs**2).sum(1).mean()) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def camera_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) taking cameras ``src`` (N, 4, 4 camera-to-world) onto ``dst``.

    R is the rotation nearest Σ R_dst R_srcᵀ (the cameras' orientations agree best), then s and
    t minimise Σ |c_dst − (s R c_src + t)|² over the camera centres. Unlike :func:`umeyama` on
    the centres alone, this stays well posed when the centres lie near a line (a straight
    forward path), where the turn about that line is otherwise free.

    >>> R = np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> src = np.stack([np.eye(4)] * 3); src[:, 0, 3] = [0.0, 1.0, 2.0]  # on a line
    >>> dst = src.copy(); dst[:, :3, :3] = R; dst[:, :3, 3] = 2 * src[:, :3, 3] @ R.T + [1, 2, 3]
    >>> s, R2, t = camera_similarity(src, dst)
    >>> round(s, 6), np.allclose(R2, R), np.allclose(t, [1, 2, 3])
    (2.0, True, True)
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", dst[:, :3, :3], src[:, :3, :3]))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    cs, cd = src[:, :3, 3], dst[:, :3, 3]
    xs, xd = cs - cs.mean(0), cd - cd.mean(0)
    s = float(np.sum((xs @ R.T) * xd) / max(float(np.sum(xs**2)), 1e-12))
    return s, R, cd.mean(0) - s * R @ cs.mean(0)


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
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projectors onto each line's normal plane
    A = P.sum(0)
    b = (P @ np.asarray(origins, float)[:, :, None]).sum(0)[:, 0]
    eig = np.linalg.eigvalsh(A)
    return np.linalg.lstsq(A, b, rcond=None)[0], float(eig[0] / eig[-1])  # lstsq: parallel axes are singular


def normalization(
    c2w: np.ndarray, center: str = "focus", radius: float = 4.0, points: np.ndarray | None = None
) -> dict:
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
    forward = -c2w[:, :3, 2]  # OpenGL cameras look down -z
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
    up = c2w[:, :3, 1].mean(0)  # OpenGL camera up is +y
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


def camera_depths(pts: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Depth (M,) of points (M, 3) along the optical axis of an OpenGL camera c2w (OpenCV z = −z_gl)."""
    return -(pts - c2w[:3, 3]) @ c2w[:3, 2]
