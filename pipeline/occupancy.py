"""The occupancy estimator: which samples along a ray can matter, found without gradients.

One small object in the style of nerfacc's ``OccGridEstimator`` (Li et al. 2023), for one grid
level:

* a bool **mask** over a box of *grid space* (:class:`OccupancyGrid`): world coordinates for a
  bounded scene; for an unbounded one (``contracted=True``) the contracted cube [−2, 2]³ of
  :mod:`pipeline.contraction`, so the background is masked like the foreground;
* an **update schedule**: :meth:`OccupancyGrid.update_every_n_steps` rebuilds the mask from
  the field's opacity at the grid points, at listed steps or every n steps;
* **ray–box** clipping (:func:`ray_box`), **coarse skipping** of empty space
  (:meth:`OccupancyGrid.skip_empty`) and the **march** itself (:meth:`OccupancyGrid.sampling`):
  candidate samples (a :class:`pipeline.contraction.RaySteps` plan) are dropped where the
  mask is empty, the density ``sigma_fn`` is evaluated on the survivors segment by segment,
  and each ray stops once its transmittance is below ``early_stop_eps``.

The model then evaluates its field with gradients on the returned samples only and composites
them with :mod:`pipeline.render`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function  # phase labels for bench/bench_render.py --profile

from pipeline.caches import cached, tensor_key
from pipeline.contraction import RaySteps, contract
from pipeline.render import ray_positions, transmittance

# Coarse step of the empty-space skip, in mask points (see OccupancyGrid.skip_empty).
SKIP = 4


def ray_box(origins: torch.Tensor, dirs: torch.Tensor, aabb: torch.Tensor):
    """Slab test: entry and exit parameters of rays o + t·d through the box ``aabb`` (2, 3).

    Args:
        origins, dirs: (R, 3).

    Returns:
        t_in, t_out: (R,); a ray misses the box where t_out <= t_in.

    >>> ray_box(torch.tensor([[0.0, 0.0, 5.0]]), torch.tensor([[0.0, 0.0, -1.0]]),
    ...         torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    (tensor([4.]), tensor([6.]))
    """
    # A zero direction component would divide by zero; a tiny one gives ±inf-like slabs instead.
    safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    inv = 1.0 / safe
    t_a = (aabb[0] - origins) * inv
    t_b = (aabb[1] - origins) * inv
    t_in = torch.minimum(t_a, t_b).amax(dim=-1)
    t_out = torch.maximum(t_a, t_b).amin(dim=-1)
    return t_in, t_out


def dilate_mask(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """(X, Y, Z) bool -> the same, True within Chebyshev distance ``radius`` of a True point.

    Separable: along each axis in turn, the OR of the mask shifted by −radius … radius (in bool,
    in place: a 130×200×110 mask dilated by 4 took 7 ms, against 252 ms as three float
    max-pools, the same result).

    >>> dilate_mask(torch.tensor([[[False, False, True, False]]]), 1).int().tolist()
    [[[0, 1, 1, 1]]]
    """
    out = mask.clone()
    for axis in range(mask.dim()):
        before = out.clone()  # the mask dilated along the axes done so far
        n = mask.shape[axis]
        for k in range(1, min(radius, n - 1) + 1):
            out.narrow(axis, k, n - k).logical_or_(before.narrow(axis, 0, n - k))
            out.narrow(axis, 0, n - k).logical_or_(before.narrow(axis, k, n - k))
    return out


@dataclass
class Samples:
    """The samples a march kept, packed (P of them), sorted by ray then bin.

    Attributes:
        ray: (P,) ray index; k: (P,) bin index along the ray; t: (P,) ray parameter of the
        sample; delta: (P,) optical length of its bin; sigma: (P,) density found by the march
        (without gradients).
    """

    ray: torch.Tensor
    k: torch.Tensor
    t: torch.Tensor
    delta: torch.Tensor
    sigma: torch.Tensor


class OccupancyGrid(nn.Module):
    """A bool occupancy mask over ``box`` of grid space, and the march that uses it.

    Args:
        box: [[x, y, z] min, [x, y, z] max] of grid space that the mask covers (world units;
            with ``contracted``, contracted normalised units, normally [−2, 2]³).
        resolution: mask points per axis; None or [1, 1, 1]: no mask yet (all space occupied).
        contracted: rays given to :meth:`sampling` are in normalised coordinates and each
            sample is contracted (:func:`pipeline.contraction.contract`) before its lookup.
        steps, every: the update schedule (``steps``: 1-based step numbers after which to
            update; ``every``: also every that many steps; 0: never).

    The mask is defined at grid points (align_corners style): point (i, j, l) sits at
    box[0] + (i, j, l) · (box[1] − box[0]) / (resolution − 1).
    """

    def __init__(
        self,
        box,
        resolution: list[int] | None = None,
        *,
        contracted: bool = False,
        steps: list[int] | None = None,
        every: int = 0,
    ):
        super().__init__()
        self.contracted = contracted
        self.steps, self.every = list(steps or []), int(every)
        self.register_buffer("occupancy", torch.ones(list(resolution or [1, 1, 1]), dtype=torch.bool))
        self.register_buffer("box", torch.as_tensor(box, dtype=torch.float32).reshape(2, 3).clone(), persistent=False)

    @property
    def has_mask(self) -> bool:
        return self.occupancy.numel() > 1

    # --- the mask ----------------------------------------------------------------------------
    def frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, scale): grid-space point x lies at mask coordinates (x − lo) · scale (3,)."""
        top = torch.tensor(self.occupancy.shape, device=self.box.device, dtype=torch.float32) - 1
        return self.box[0], top / (self.box[1] - self.box[0])

    def grid_points(self) -> torch.Tensor:
        """(X, Y, Z, 3) grid-space positions of the mask points."""
        axes = [
            torch.linspace(
                float(self.box[0, d]), float(self.box[1, d]), self.occupancy.shape[d], device=self.box.device
            )
            for d in range(3)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)

    def padded_mask(self, dilate: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """The occupancy (dilated by ``dilate`` points, Chebyshev) with one empty point of
        padding on every side, flattened, and its strides (3,): a point a rounding error
        outside the mask reads "empty", unclamped. Cached until the mask changes."""
        return cached(self, f"_padded_{dilate}", tensor_key(self.occupancy), lambda: self._pad(dilate))

    def _pad(self, dilate: int) -> tuple[torch.Tensor, torch.Tensor]:
        occ = dilate_mask(self.occupancy, dilate) if dilate else self.occupancy
        padded = F.pad(occ, (1, 1, 1, 1, 1, 1))
        n = padded.shape
        strides = torch.tensor(
            [n[1] * n[2], n[2], 1],
            dtype=torch.float64 if padded.numel() >= (1 << 24) else torch.float32,
            device=padded.device,
        )
        return padded.reshape(-1), strides

    def lookup(self, g: torch.Tensor, clamp: bool = True, dilate: int = 0) -> torch.Tensor:
        """(..., 3) mask coordinates -> (...) bool occupancy of the nearest mask point.
        ``clamp``: points outside read the nearest edge; without, they must lie within one
        point of the mask (the padding reads empty)."""
        flat_mask, strides = self.padded_mask(dilate)
        if clamp:
            top = torch.tensor(self.occupancy.shape, device=g.device, dtype=g.dtype) - 1
            g = torch.minimum(g.clamp(min=0.0), top)
        # +1: the padding. A float flat index is exact below 2^24 points (else float64 strides).
        flat = torch.matmul((g + 1.0).round_().to(strides.dtype), strides).long()
        return flat_mask.index_select(0, flat.reshape(-1)).reshape(flat.shape)

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) grid-space points -> (...) bool: in an occupied mask cell (True without a mask)."""
        if not self.has_mask:
            return torch.ones(x.shape[:-1], dtype=torch.bool, device=x.device)
        lo, scale = self.frame()
        return self.lookup((x - lo) * scale)

    # --- the update schedule -----------------------------------------------------------------
    def due(self, step: int) -> bool:
        """Whether the schedule updates the mask after 0-based ``step`` (step + 1 done)."""
        done = step + 1
        return done in self.steps or (self.every > 0 and done % self.every == 0)

    @torch.no_grad()
    def update(self, alpha: torch.Tensor, threshold: float, box=None) -> bool:
        """Rebuild the mask from ``alpha`` (X, Y, Z), the opacity of one step at each point of a
        grid over ``box`` (default: the current box).

        A point is occupied if α > min(``threshold``, mean α) (the mean caps the threshold
        while the field is still faint, as in nerfacc's occupancy grid), or if any of its 26
        neighbours is (a 3×3×3 dilation, so trilinear support near a surface is never cut).
        Returns False, keeping the old mask, when nothing would be occupied (nothing learnt yet).
        """
        occ = dilate_mask(alpha > min(threshold, float(alpha.mean())), 1)
        if not occ.any():
            return False
        self.occupancy = occ
        if box is not None:
            self.box = torch.as_tensor(box, dtype=torch.float32, device=self.box.device).reshape(2, 3).clone()
        return True

    def update_every_n_steps(
        self,
        step: int,
        occ_eval_fn: Callable[[torch.Tensor], torch.Tensor],
        threshold: float,
        resolution: list[int] | None = None,
    ) -> bool:
        """nerfacc's entry point: when the schedule says so (:meth:`due`), evaluate
        ``occ_eval_fn`` ((P, 3) grid-space points -> (P,) opacity of one step) at every point of
        a ``resolution`` grid over the box (default: the current mask's) and :meth:`update`.
        Returns True when the mask was rebuilt."""
        if not self.due(step):
            return False
        if resolution is not None:
            self.occupancy = torch.ones(list(resolution), dtype=torch.bool, device=self.box.device)
        points = self.grid_points()
        with torch.no_grad():
            alpha = torch.cat([occ_eval_fn(chunk) for chunk in points.reshape(-1, 3).split(1 << 18)])
        return self.update(alpha.reshape(points.shape[:3]), threshold)

    # --- marching ----------------------------------------------------------------------------
    def mask_rays(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """(R, 3) rays in the coordinates :meth:`sampling` takes -> (R, 6) origins and directions
        in mask coordinates: o' + t·d' is the sample's mask position wherever no contraction
        applies (everywhere for a bounded scene, inside the inner box for an unbounded one)."""
        lo, scale = self.frame()
        return torch.cat([(origins - lo) * scale, dirs * scale], dim=1)

    def to_mask(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) points in the coordinates of :meth:`sampling`'s rays -> mask coordinates."""
        lo, scale = self.frame()
        return ((contract(x) if self.contracted else x) - lo) * scale

    @torch.no_grad()
    def sampling(
        self,
        rays_o: torch.Tensor,
        rays_d: torch.Tensor,
        steps: RaySteps,
        offset: torch.Tensor,
        sigma_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        step_world: float,
        t_end: torch.Tensor,
        early_stop_eps: float,
        block: int = 32,
    ) -> Samples:
        """The gradient-free march: which samples can contribute to each ray.

        The sample of bin k sits at t_k = ``steps.t_at(k + offset)``, k = 0 … n − 1, t_k < t_end.
        It is kept if it lies in occupied space and the transmittance in front of it exceeds
        ``early_stop_eps``; rays are processed ``block`` samples at a time and retired once
        their transmittance (T_start of the next block = T_start · exp(−Σ σδ)) is below it.

        Args:
            rays_o, rays_d: (R, 3) rays in grid space (bounded) or normalised coordinates
                (``contracted``).
            steps: the bins of each ray; offset: (R,) where in its bin each sample lies, [0, 1).
            sigma_fn: (ray (P,), t (P,)) -> (P,) density.
            step_world: the optical length δ of every bin (see :mod:`pipeline.contraction`:
                beyond the inner box too); t_end: (R,) no sample at or beyond.

        Returns:
            the kept :class:`Samples`, sorted by ray then k.
        """
        # Long: one loop of one algorithm (blockwise march with early stop); its state (alive rays,
        # transmittance, the dense result arrays) would have to travel through any split.
        device, R = rays_o.device, rays_o.shape[0]
        n = steps.n
        first = torch.zeros_like(n)
        g_rays = self.mask_rays(rays_o, rays_d) if self.has_mask else None
        if self.has_mask:
            with record_function("occupancy.skip_empty"):
                first, n = self.skip_empty(g_rays, rays_o, rays_d, steps, offset, t_end)
        # March k = first + j, j = 0, 1, …: count j, the samples left after the empty prefix.
        n_left = (n - first).clamp(min=0)
        total = int(n_left.max()) if n_left.numel() else 0
        alive = torch.nonzero(n_left > 0).squeeze(1)
        trans = torch.ones(R, device=device)
        # Results go into dense (R, total) arrays, so that nonzero() returns them sorted.
        keep_all = torch.zeros(R, total, dtype=torch.bool, device=device)
        sigma_all = torch.zeros(R, total, device=device)
        # Rows are picked with index_select throughout: advanced indexing (aten::index) took ~17 %
        # of a capture's render, several times index_select's time for the same gather.
        for start in range(0, total, block):
            if alive.numel() == 0:
                break
            stop = min(start + block, total)

            def live(v: torch.Tensor, alive=alive) -> torch.Tensor:
                return v.index_select(0, alive)

            sub = steps.rows(alive)  # (A,) plans of the live rays
            k = live(first)[:, None] + torch.arange(start, stop, device=device, dtype=first.dtype)  # (A, K)
            t = sub.t_at(k + live(offset)[:, None])
            valid = (k < live(n)[:, None]) & (t < live(t_end)[:, None])
            if self.has_mask:
                with record_function("occupancy.lookup"):
                    valid &= self.lookup(
                        self.sample_mask_coords(live(g_rays), live(rays_o), live(rays_d), t, live(t_end)), clamp=False
                    )
            flat = torch.nonzero(valid.reshape(-1)).squeeze(1)  # valid samples, row-major (A·K)
            sigma = torch.zeros(t.shape, device=device)
            if flat.numel():
                r_idx = torch.div(flat, t.shape[1], rounding_mode="floor")
                with record_function("occupancy.sigma"):
                    values = sigma_fn(alive.index_select(0, r_idx), t.reshape(-1).index_select(0, flat))
                sigma.view(-1).index_copy_(0, flat, values)
            deltas = torch.full_like(sigma, step_world)
            t_first = live(trans)[:, None]  # transmittance in front of this block
            kept = valid & (t_first * transmittance(sigma, deltas) > early_stop_eps)
            keep_all[:, start:stop].index_copy_(0, alive, kept)
            sigma_all[:, start:stop].index_copy_(0, alive, sigma)
            t_after = t_first[:, 0] * torch.exp(-(sigma * deltas).sum(-1))
            trans.index_copy_(0, alive, t_after)
            alive = alive[(t_after > early_stop_eps) & (live(n_left) > stop)]
        ray, j = torch.nonzero(keep_all, as_tuple=True)
        k = first.long().index_select(0, ray) + j
        sub = steps.rows(ray)
        t = sub.t_at(k + offset.index_select(0, ray))
        sigma = sigma_all.reshape(-1).index_select(0, ray * total + j)
        return Samples(ray, k, t, torch.full_like(t, step_world), sigma)

    def sample_mask_coords(self, g_rays, rays_o, rays_d, t, t_end) -> torch.Tensor:
        """(A, K, 3) mask coordinates of the candidate samples at t (A, K) of A rays (their
        :meth:`mask_rays` ``g_rays``, the rays themselves, and their ends ``t_end``)."""
        if not self.contracted:
            # Clipped at the ray's end (inside the mask's box): no lookup falls outside.
            t_in = torch.minimum(t, t_end[:, None])
            return torch.addcmul(g_rays[:, None, :3], t_in[..., None], g_rays[:, None, 3:])
        x = torch.addcmul(rays_o[:, None], t[..., None], rays_d[:, None])
        return self.to_mask(x)  # contracted: always inside [−2, 2]³

    @torch.no_grad()
    def skip_empty(
        self,
        g_rays: torch.Tensor,
        rays_o: torch.Tensor,
        rays_d: torch.Tensor,
        steps: RaySteps,
        offset: torch.Tensor,
        t_end: torch.Tensor,
    ):
        """Empty-space skipping over each ray's evenly spaced bins: the first bin worth marching
        and one past the last.

        Coarse samples every c = SKIP mask points along the ray read the mask dilated by c: an
        occupied fine sample lies within c/2 (+1 for rounding) ≤ c points of its nearest coarse
        sample, so every one is seen, and the march can start one coarse step before the first
        occupied coarse sample and stop one after the last. Bins beyond the even part (the
        contracted shell of an unbounded scene) are not skipped, only masked sample by sample:
        a ray that meets nothing inside the box starts marching where the shell begins. (Coarse
        samples are contracted like fine ones where they lie outside the inner box; the
        contraction brings no two points further apart, so the argument holds there too.)

        Args:
            g_rays: (R, 6) rays in mask coordinates (:meth:`mask_rays`); rays_o, rays_d, steps,
                offset: as in :meth:`sampling`; t_end: (R,).

        Returns:
            first (R,): the first bin to march; n (R,): one past the last (first ≥ n: none).
        """
        t_lin = torch.minimum(steps.t0 + steps.n_lin * steps.step_t, t_end)
        n_lin = steps.n_lin
        some = torch.nonzero(n_lin > 0).squeeze(1)  # rays with an even part at all
        first = torch.zeros_like(steps.n) if steps.outer else torch.zeros_like(n_lin)
        n_out = steps.n.clone() if steps.outer else torch.zeros_like(n_lin)
        t0, t1, step_t, off = (v.index_select(0, some) for v in (steps.t0, t_lin, steps.step_t, offset))
        n_some = n_lin.index_select(0, some)
        g_rays, rays_o, rays_d, t_end = (v.index_select(0, some) for v in (g_rays, rays_o, rays_d, t_end))
        dt = SKIP / g_rays[:, 3:].norm(dim=-1).clamp(min=1e-9)  # (R,) coarse spacing in t
        n_coarse = int(torch.ceil(((t1 - t0) / dt).clamp(min=0)).max()) + 1 if t0.numel() else 1
        j = torch.arange(n_coarse, device=t0.device, dtype=t0.dtype)
        tc = torch.minimum(torch.addcmul(t0[:, None], j, dt[:, None]), t1[:, None])  # (R, C)
        g = self.sample_mask_coords(g_rays, rays_o, rays_d, tc, t_end)
        occ = self.lookup(g, clamp=False, dilate=SKIP)
        hit = occ.any(dim=1)
        j_first = torch.argmax(occ.to(torch.uint8), dim=1).to(t0.dtype)
        j_last = (n_coarse - 1) - torch.argmax(occ.flip(1).to(torch.uint8), dim=1).to(t0.dtype)
        t_from = t0 + (j_first - 1.0) * dt
        t_to = t0 + (j_last + 1.0) * dt
        lin_first = torch.floor((t_from - t0) / step_t - off).clamp(min=0)
        if steps.outer:
            # The shell is marched whatever the box holds; a ray that meets nothing in the box
            # starts there.
            first[some] = torch.where(hit, torch.minimum(lin_first, n_some), n_some)
            return first, n_out
        last = torch.ceil((t_to - t0) / step_t - off) + 1
        n_some = torch.where(hit, torch.minimum(n_some, last), torch.zeros_like(n_some))
        first[some] = torch.minimum(lin_first, n_some)
        n_out[some] = n_some
        return first, n_out


def packed_to_padded(ray: torch.Tensor):
    """Row and column of each packed sample in an (R, M) padded layout.

    Args:
        ray: (P,) ray index of each sample, sorted (samples of a ray contiguous, in order).

    Returns:
        col: (P,) position of each sample within its ray; M: the longest ray's sample count.

    >>> packed_to_padded(torch.tensor([0, 0, 2, 2, 2]))
    (tensor([0, 1, 0, 1, 2]), 3)
    """
    col = ray_positions(ray)
    return col, int(col.max()) + 1 if ray.numel() else 0


def padded(values: torch.Tensor, ray: torch.Tensor, col: torch.Tensor, num_rays: int, width: int) -> torch.Tensor:
    """Packed per-sample ``values`` (P, ...) placed at (``ray``, ``col``) of a zero (R, M, ...)
    array (see :func:`packed_to_padded`); padding slots stay 0 (σ = 0 neither absorbs nor shows).

    >>> padded(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0, 0, 2]), torch.tensor([0, 1, 0]), 3, 2)
    tensor([[1., 2.],
            [0., 0.],
            [3., 0.]])
    """
    out = torch.zeros(num_rays, width, *values.shape[1:], device=values.device, dtype=values.dtype)
    return out.index_put((ray, col), values)


def padded_samples(ray: torch.Tensor, num_rays: int, *values: torch.Tensor) -> list[torch.Tensor]:
    """Packed samples' ``values`` (each (P, ...)) in one (R, M, ...) layout, M ≥ 1 (a batch that
    kept nothing still has a column): what the losses on a ray's samples take.

    >>> padded_samples(torch.tensor([0, 0, 2]), 3, torch.tensor([1.0, 2.0, 3.0]))
    [tensor([[1., 2.],
            [0., 0.],
            [3., 0.]])]
    """
    col, M = packed_to_padded(ray)
    return [padded(v, ray, col, num_rays, max(M, 1)) for v in values]
