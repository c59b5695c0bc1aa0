"""Scene contraction for unbounded captures, and the sample spacing that follows it.

A phone capture has background in every pixel: the table, the room, the window. As in
Mip-NeRF 360 (Barron et al. 2022) and nerfstudio's nerfacto, space is mapped into a bounded
cube so that one grid holds all of it:

* an *inner box* (for a capture: the cameras and the sparse points, see
  :func:`inner_box`) is normalised to the cube [−1, 1]³ (``x_n = (x − centre) / half``);
* :func:`contract` keeps that cube as it is and squashes the rest of space into the shell
  1 < ‖y‖∞ < 2 (L∞, as nerfacto: the shell is a cube too, so an axis-aligned grid and
  occupancy mask cover it without waste; ``ord=2`` gives Mip-NeRF 360's ball).

Samples along a ray (:class:`RaySteps`, :func:`lin_disp_steps`) follow the contraction:
evenly spaced in t while the ray is inside the inner box, then evenly spaced in
u = 1 / (1 + a·(t − t_lin)), a disparity measured from where the ray leaves the box along its
fastest axis, a = ‖d_n‖∞. For a ray through the centre that is exactly an even spacing in the
contracted coordinate, so the samples stay about one grid voxel apart all the way to the far
end instead of crowding near the camera or thinning out at the horizon, and a ray takes at
most 1/Δu samples outside the box.

Every bin counts as one step of optical length, in the shell too (density is per contracted
length there, as the grid sees it, not per world length): a bin at the horizon spans
thousands of world units, and with world lengths the faint density of an untrained field
would already make the far shell an opaque fog at the start, a "sky box" that explains the
training images without any geometry (measured: Lego trained this way stalled at 11 dB).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

# Outer radius of the contracted space in normalised units: ‖contract(x)‖ < 2 for every x.
OUTER = 2.0


def contract(x: torch.Tensor, ord: float = math.inf) -> torch.Tensor:
    """f(x) = x for ‖x‖ ≤ 1, (2 − 1/‖x‖) · x/‖x‖ outside: all of space into the ball of radius 2.

    Args:
        x: (..., 3) points in normalised coordinates (the inner box is [−1, 1]³).
        ord: the norm, ``math.inf`` (nerfacto, default) or 2 (Mip-NeRF 360).

    Returns:
        (..., 3) contracted points, ‖y‖ < 2.

    >>> contract(torch.tensor([[0.5, -0.2, 0.1], [4.0, 2.0, 0.0]]))
    tensor([[ 0.5000, -0.2000,  0.1000],
            [ 1.7500,  0.8750,  0.0000]])
    """
    # Clamping the norm at 1 makes one formula of both branches: (2 − 1/1)·x/1 = x inside,
    # and nothing divides by a zero norm.
    m = _norm(x, ord).clamp(min=1.0)
    return (2.0 - 1.0 / m) * (x / m)


def _norm(x: torch.Tensor, ord: float) -> torch.Tensor:
    # The max of |x_i| directly: linalg.vector_norm(ord=inf) is several times slower on a CPU.
    return (
        x.abs().amax(dim=-1, keepdim=True)
        if ord == math.inf
        else torch.linalg.vector_norm(x, ord=ord, dim=-1, keepdim=True)
    )


def uncontract(y: torch.Tensor, ord: float = math.inf) -> torch.Tensor:
    """The inverse of :func:`contract` for ‖y‖ < 2: y inside the unit ball, y/‖y‖ / (2 − ‖y‖) outside.

    >>> uncontract(torch.tensor([[1.75, 0.875, 0.0]]))
    tensor([[4., 2., 0.]])
    """
    m = _norm(y, ord).clamp(min=1.0)
    return y / m / (2.0 - m)


def inner_box(camera_centres: np.ndarray, aabb: np.ndarray, padding: float = 0.1) -> np.ndarray:
    """The inner box of an unbounded scene: the bounding box of the cameras and the scene box
    ``aabb`` (for a capture, its sparse points), grown by ``padding`` × its size on every side.
    The cameras lie inside, so every ray starts in the uncontracted region (held-out cameras
    near the training ones too, thanks to the padding).

    Args:
        camera_centres: (N, 3); aabb: (2, 3).

    Returns:
        (2, 3) min and max corner.

    >>> inner_box(np.array([[-4.0, 0.0, 1.0], [4.0, 0.0, 3.0]]), np.array([[-1.0, -1, -1], [1, 1, 1]]), 0.0)
    array([[-4., -1., -1.],
           [ 4.,  1.,  3.]])
    """
    lo = np.minimum(camera_centres.min(0), aabb[0])
    hi = np.maximum(camera_centres.max(0), aabb[1])
    grow = padding * (hi - lo)
    return np.stack([lo - grow, hi + grow])


@dataclass
class RaySteps:
    """Where the samples of R rays lie (every field (R,)): bins k = 0 … n − 1 along each ray.

    Bins k < ``n_lin`` have edges t0 + k · ``step_t`` (even in t). Beyond, when ``du`` is set,
    bin edges are even in u = 1 / (1 + ``rate`` · (t − t_lin)), t_lin = t0 + n_lin · step_t:
    u falls by ``du`` per bin from 1 to ``u_far`` (the ray's far end). A sample at fractional
    index k + offset (offset in [0, 1)) lies at :meth:`t_at`.
    """

    t0: torch.Tensor
    step_t: torch.Tensor
    n_lin: torch.Tensor
    n: torch.Tensor
    rate: torch.Tensor | None = None
    du: torch.Tensor | None = None
    u_far: torch.Tensor | None = None

    @property
    def outer(self) -> bool:
        """True when some bins lie beyond the inner box (disparity spacing)."""
        return self.du is not None

    def rows(self, idx: torch.Tensor) -> "RaySteps":
        """The plan of the rays ``idx`` only."""
        pick = lambda v: None if v is None else v.index_select(0, idx)  # noqa: E731
        return RaySteps(*(pick(getattr(self, f)) for f in ("t0", "step_t", "n_lin", "n", "rate", "du", "u_far")))

    def t_at(self, kf: torch.Tensor) -> torch.Tensor:
        """Ray parameter at fractional bin index ``kf`` ((R,) or (R, K), one row per ray)."""
        col = lambda v: v if kf.dim() == 1 else v[:, None]  # noqa: E731
        t = col(self.t0) + kf * col(self.step_t)  # the even part
        if not self.outer:
            return t
        n_lin = col(self.n_lin)
        u = (1.0 - (kf - n_lin) * col(self.du)).clamp(min=col(self.u_far))
        t_out = torch.addcmul(col(self.t0), n_lin, col(self.step_t)) + (1.0 / u - 1.0) / col(self.rate)
        return torch.where(kf <= n_lin, t, t_out)


def even_steps(t0: torch.Tensor, t1: torch.Tensor, step_t: torch.Tensor) -> RaySteps:
    """Bins of ``step_t`` from t0 to t1 (R,): the bounded scene's plan (no ray when t1 ≤ t0)."""
    n = torch.ceil((t1 - t0) / step_t).clamp(min=0)
    return RaySteps(t0, step_t, n, n)


def lin_disp_steps(
    t0: torch.Tensor, far: torch.Tensor, step_t: torch.Tensor, origins_n: torch.Tensor, dirs_n: torch.Tensor
) -> RaySteps:
    """The unbounded scene's plan: even bins of ``step_t`` from t0 until the ray crosses the
    inner box's face across its fastest axis, then bins even in disparity up to ``far``.

    Args:
        t0, far, step_t: (R,).
        origins_n, dirs_n: (R, 3) rays in normalised coordinates (the inner box is [−1, 1]³).

    Along the fastest axis i (|d_i| = ‖d_n‖∞ = a) the ray's coordinate is o_i + t·d_i; it
    leaves [−1, 1] at t_lin, and from there its magnitude is w = 1 + a·(t − t_lin), a lower
    bound of ‖x‖∞ that becomes exact far out. Bins even in u = 1/w keep the contracted
    distance 2 − 1/‖x‖∞ moving at most du per bin, and du = step_t · a continues the even
    part's spacing. Before t_lin the ray is inside the box, or in the shell beside a face
    it runs along, where the contraction stretches nothing: even steps are right there.
    """
    rate, axis = dirs_n.abs().max(dim=-1)
    rate = rate.clamp(min=1e-9)
    d_i = dirs_n.gather(1, axis[:, None])[:, 0]
    o_i = origins_n.gather(1, axis[:, None])[:, 0]
    t_face = (torch.sign(d_i) - o_i) / torch.where(d_i == 0, torch.full_like(d_i, 1e-9), d_i)
    n_lin = torch.ceil((torch.minimum(t_face, far) - t0) / step_t).clamp(min=0)
    du = step_t * rate
    t_lin = t0 + n_lin * step_t
    u_far = 1.0 / (1.0 + rate * (far - t_lin).clamp(min=0.0))
    n_out = torch.ceil((1.0 - u_far) / du).clamp(min=0)
    return RaySteps(t0, step_t, n_lin, n_lin + n_out, rate, du, u_far)
