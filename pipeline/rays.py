"""Camera rays in the OpenGL convention of the Lego data (camera looks down −z, +y up)."""

from __future__ import annotations

import torch


def pixel_directions(u: torch.Tensor, v: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame directions (…, 3) through pixel coordinates ``u`` (right) and ``v`` (down).

    Pixel (0, 0) is the top-left corner of the image; the centre of pixel (i, j) is (j+0.5, i+0.5),
    as in COLMAP. The z component is −1, so a ray parameter t is depth along the optical axis.
    """
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    return torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], dim=-1)


def rays_from_pixels(u: torch.Tensor, v: torch.Tensor, K: torch.Tensor, c2w: torch.Tensor):
    """World rays through pixel coordinates.

    Args:
        u, v: (R,) pixel coordinates (use index + 0.5 for pixel centres).
        K: (3, 3) or (R, 3, 3) intrinsics (one per ray).
        c2w: (4, 4) or (R, 4, 4) camera-to-world, OpenGL convention.

    Returns:
        origins (R, 3) and directions (R, 3), directions with unit depth (not unit length).
    """
    dirs_cam = pixel_directions(u, v, K)  # (R, 3)
    rot = c2w[..., :3, :3]
    dirs = (rot @ dirs_cam[..., None])[..., 0] if rot.dim() == 3 else dirs_cam @ rot.T
    origins = c2w[..., :3, 3].expand(dirs.shape)
    return origins, dirs


def get_rays(H: int, W: int, K: torch.Tensor, c2w: torch.Tensor):
    """Origins and directions of all H×W rays of a camera.

    Args:
        H, W: image size in pixels.
        K: (3, 3) intrinsics.
        c2w: (4, 4) camera-to-world (OpenGL: the camera looks down its −z axis).

    Returns:
        origins (H, W, 3), all the camera centre; directions (H, W, 3) with unit depth.

    >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
    >>> o, d = get_rays(2, 2, K, torch.eye(4))
    >>> d[0, 0].tolist(), o[1, 1].tolist()
    ([-0.25, 0.25, -1.0], [0.0, 0.0, 0.0])
    """
    K = K.to(torch.float32)
    c2w = c2w.to(torch.float32)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float32, device=c2w.device) + 0.5,
        torch.arange(W, dtype=torch.float32, device=c2w.device) + 0.5,
        indexing="ij",
    )
    origins, dirs = rays_from_pixels(u.reshape(-1), v.reshape(-1), K, c2w)
    return origins.reshape(H, W, 3), dirs.reshape(H, W, 3)
