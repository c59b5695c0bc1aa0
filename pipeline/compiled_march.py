"""The occupancy march as one compiled loop per ray (numba): any TensoRF model with a mask, on the CPU.

:meth:`pipeline.occupancy.OccupancyGrid.sampling` marches rays in blocks of torch operators over
(rays, block) arrays of candidate samples: a Lego view is ~15,000 operators and ~9 M mask reads,
0.47 s of a 1.1 s render on one core (docs/measurements.md, "Where the march's work goes"), and
a training step's march was 30 % of the step. :func:`march` walks each ray bin by bin instead,
the same march: a sample at t0 + (k + offset) · step_t is kept if its nearest mask point is
occupied and the light before it exceeds ``early_stop``; its density is the summed density
features through the field's softplus, read as ``grid_sample`` reads them (``align_corners=True``,
zero outside): for a fixed model from its summed density volume (one trilinear read), for a model
in training from its planes and lines (the factors change every step); the ray stops once its
transmittance is below ``early_stop``. Empty space is skipped exactly, by the mask's distance
field (:func:`march_distances`): where a sample's nearest mask point lies D points (Chebyshev)
from the nearest occupied one, the nearest points of the next ⌊(D − 2) / L⌋ bins (L: how many
mask points a bin moves along its fastest axis) lie within D − 1 points of it and are empty too.
For a contracted scene the even bins are skipped so (L counted 4/3 longer: the contraction moves
a coordinate at most that much faster than the point) and the disparity bins beyond the inner
box are read one by one, as the torch march does.

The samples are the torch march's but for the rounding of a few: float64 arithmetic here, and
T as a running product instead of per-block sums (Lego: 3-7 samples of ~0.95 M a view differ,
images within 2e-3). A GPU marches with torch, the reference (``COMPILED_MARCH`` in
:mod:`pipeline.models.tensorf` switches this off on the CPU too).
Compiled on first use and cached beside this file (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from pipeline.caches import cached, tensor_key
from pipeline.kernel_threads import run_parts
from pipeline.occupancy import Samples


@njit(cache=True, nogil=True)
def _volume_read(volume, x, y, z):
    """Trilinear read of a (Z, Y, X) volume at grid coordinates x, y, z in [−1, 1], as
    ``grid_sample`` (``align_corners=True``, zero outside)."""
    Z, Y, X = volume.shape
    x, y, z = (x + 1.0) * 0.5 * (X - 1), (y + 1.0) * 0.5 * (Y - 1), (z + 1.0) * 0.5 * (Z - 1)
    x0, y0, z0 = int(math.floor(x)), int(math.floor(y)), int(math.floor(z))
    f = 0.0
    for dz in range(2):
        zz = z0 + dz
        if zz < 0 or zz >= Z:
            continue
        wz = z - z0 if dz else 1.0 - (z - z0)
        for dy in range(2):
            yy = y0 + dy
            if yy < 0 or yy >= Y:
                continue
            wy = y - y0 if dy else 1.0 - (y - y0)
            for dx in range(2):
                xx = x0 + dx
                if xx < 0 or xx >= X:
                    continue
                wx = x - x0 if dx else 1.0 - (x - x0)
                f += wz * wy * wx * volume[zz, yy, xx]
    return f


@njit(cache=True, nogil=True)
def _vm_read(plane, line, u, v, w):
    """Σ_c P_c(u, v) · L_c(w) of one plane/line pair of a :class:`pipeline.fields.vm.VMGrid`:
    ``plane`` (H, W, r) read bilinearly at (u along W, v along H), ``line`` (L, r) linearly at w,
    coordinates in [−1, 1] as ``grid_sample``'s (``align_corners=True``, zero outside)."""
    H, W, rank = plane.shape
    L = line.shape[0]
    u, v, w = (u + 1.0) * 0.5 * (W - 1), (v + 1.0) * 0.5 * (H - 1), (w + 1.0) * 0.5 * (L - 1)
    u0, v0, w0 = int(math.floor(u)), int(math.floor(v)), int(math.floor(w))
    au, av, aw = u - u0, v - v0, w - w0
    # A corner outside reads zero: its weight is 0 and its index any valid one.
    wu0 = 1.0 - au if 0 <= u0 < W else 0.0
    wu1 = au if 0 <= u0 + 1 < W else 0.0
    wv0 = 1.0 - av if 0 <= v0 < H else 0.0
    wv1 = av if 0 <= v0 + 1 < H else 0.0
    ww0 = 1.0 - aw if 0 <= w0 < L else 0.0
    ww1 = aw if 0 <= w0 + 1 < L else 0.0
    iu0, iu1 = min(max(u0, 0), W - 1), min(max(u0 + 1, 0), W - 1)
    iv0, iv1 = min(max(v0, 0), H - 1), min(max(v0 + 1, 0), H - 1)
    iw0, iw1 = min(max(w0, 0), L - 1), min(max(w0 + 1, 0), L - 1)
    w00, w01, w10, w11 = wv0 * wu0, wv0 * wu1, wv1 * wu0, wv1 * wu1
    f = 0.0
    for c in range(rank):
        p = w00 * plane[iv0, iu0, c] + w01 * plane[iv0, iu1, c] + w10 * plane[iv1, iu0, c] + w11 * plane[iv1, iu1, c]
        f += p * (ww0 * line[iw0, c] + ww1 * line[iw1, c])
    return f


@njit(cache=True, nogil=True)
def _march(mo, md, fo, fd, contracted, lo, scale, t0, step_t, n_lin, n, rate, du, u_far, t_end, offset,
           distances, size, strides, factors, volume, planes, lines, shift, softplus_scale, step_world,
           early_stop, finest, out_ray, out_k, out_sigma):  # fmt: skip
    """Fill out_* (cap,) with the kept samples of every ray, in ray then bin order; return how
    many, or -1 when they do not fit (the caller retries with more room).

    Bounded (``contracted`` False): mo, md are the rays in mask coordinates, fo, fd in grid
    coordinates. Contracted: both are the rays in normalised coordinates; a point x is at
    contract(x) in the [−2, 2]³ of the mask (frame lo, scale) and contract(x) / 2 in the grid,
    and ``finest`` is the largest of ``scale`` (mask points per unit along the finest axis).
    ``distances``: :func:`march_distances`'s bytes, read at ``strides`` of a padded mask ``size``.
    """
    count, cap = 0, out_ray.shape[0]
    g = np.empty(3)
    q = np.empty(3)
    for r in range(mo.shape[0]):
        trans = 1.0
        # Mask points a bin moves along its fastest axis, at most. The L∞ contraction moves a
        # point's coordinates at most 4/3 as far as the point moves (its Jacobian's largest row
        # sum, (4m − 3) / m² at ‖x‖∞ = m = 1.5), so a contracted ray's bins count 4/3 as long,
        # on the mask's finest axis.
        if contracted:
            per_bin = step_t[r] * max(abs(md[r, 0]), abs(md[r, 1]), abs(md[r, 2])) * finest * (4.0 / 3.0)
        else:
            per_bin = step_t[r] * max(abs(md[r, 0]), abs(md[r, 1]), abs(md[r, 2]))
        k, bins, even = 0, int(n[r]), int(n_lin[r])
        while k < bins:
            kf = k + offset[r]
            if kf <= n_lin[r]:
                t = t0[r] + kf * step_t[r]
            else:  # beyond the inner box: even in disparity (pipeline.contraction.RaySteps.t_at)
                u = max(1.0 - (kf - n_lin[r]) * du[r], u_far[r])
                t = t0[r] + n_lin[r] * step_t[r] + (1.0 / u - 1.0) / rate[r]
            if t >= t_end[r]:
                break
            if contracted:
                m = 1.0
                for a in range(3):
                    q[a] = mo[r, a] + t * md[r, a]
                    m = max(m, abs(q[a]))
                for a in range(3):
                    q[a] = (2.0 - 1.0 / m) * q[a] / m  # contract(x), L∞
                    g[a] = (q[a] - lo[a]) * scale[a]
            else:
                for a in range(3):
                    g[a] = mo[r, a] + t * md[r, a]
            # The nearest mask point, +1 for the padding; beyond the padding reads empty.
            ix, iy, iz = int(np.rint(g[0])) + 1, int(np.rint(g[1])) + 1, int(np.rint(g[2])) + 1
            if ix < 0 or iy < 0 or iz < 0 or ix >= size[0] or iy >= size[1] or iz >= size[2]:
                k += 1
                continue
            dist = distances[ix * strides[0] + iy * strides[1] + iz * strides[2]]
            if dist > 0:  # empty; so are the next ⌊(dist − 2) / per_bin⌋ even bins
                jump = int((dist - 2.0) / per_bin) if k < even and dist > 2 and per_bin > 0.0 else 0
                k = min(k + jump + 1, even) if jump > 0 else k + 1
                continue
            # The summed density features at grid coordinates in [−1, 1].
            if contracted:
                x, y, z = q[0] / 2.0, q[1] / 2.0, q[2] / 2.0
            else:
                x, y, z = fo[r, 0] + t * fd[r, 0], fo[r, 1] + t * fd[r, 1], fo[r, 2] + t * fd[r, 2]
            if factors:
                f = _vm_read(planes[0], lines[0], x, y, z) + _vm_read(planes[1], lines[1], x, z, y)
                f += _vm_read(planes[2], lines[2], y, z, x)
            else:
                f = _volume_read(volume, x, y, z)
            a = f + shift
            sigma = (a if a > 20.0 else math.log1p(math.exp(a))) * softplus_scale  # torch's softplus (threshold 20)
            if trans > early_stop:
                if count == cap:
                    return -1
                out_ray[count], out_k[count], out_sigma[count] = r, k, sigma
                count += 1
            trans *= math.exp(-sigma * step_world)
            if trans <= early_stop:
                break
            k += 1
    return count


def march_distances(estimator) -> tuple[np.ndarray, torch.Tensor]:
    """(P,) uint8: the padded mask's Chebyshev distance from each point to the nearest occupied
    one (0: occupied; at most 255, a bound that only shortens skips), flattened as
    :meth:`OccupancyGrid.padded_mask`, and its strides. One byte read a bin; a Lego view's
    march made 38 % fewer of them than with the mask and its dilation by SKIP. Cached on the
    estimator until its mask changes."""
    return cached(estimator, "_march_distances", tensor_key(estimator.occupancy), lambda: _distances(estimator))


def _distances(estimator) -> tuple[np.ndarray, torch.Tensor]:
    mask, strides = estimator.padded_mask(0)
    occupied = mask.reshape([n + 2 for n in estimator.occupancy.shape]).numpy()
    distances = np.empty(occupied.shape, np.uint8)
    _chessboard_distances(occupied, distances)
    return distances.reshape(-1), strides


@njit(cache=True, nogil=True)
def _chessboard_distances(occupied, out):
    """out (Z, Y, X) uint8: each point's Chebyshev distance to the nearest True of occupied
    (Z, Y, X), at most 255 (255 everywhere when nothing is occupied).

    The two raster passes of the chamfer transform with the 26 neighbours at distance 1 (as
    scipy's ``distance_transform_cdt(metric="chessboard")``, which it equals): the first takes
    each point's 13 neighbours already passed, the second the 13 others. Lego's 8.3 M points:
    0.12 s, against 0.33 s in scipy and 0.55 s to import scipy.ndimage.
    """
    Z, Y, X = occupied.shape
    d = np.full((Z + 2, Y + 2, X + 2), 255, np.uint8)  # a border of 255: no bounds checks
    for z in range(Z):
        for y in range(Y):
            for x in range(X):
                if occupied[z, y, x]:
                    d[z + 1, y + 1, x + 1] = 0
    for sign in (1, -1):
        for i in range(Z):
            z = i + 1 if sign > 0 else Z - i
            for j in range(Y):
                y = j + 1 if sign > 0 else Y - j
                for k in range(X):
                    x = k + 1 if sign > 0 else X - k
                    v = d[z, y, x]
                    if v == 0:
                        continue
                    m = d[z, y, x - sign]  # the neighbours this pass has already passed
                    for e in range(-1, 2):
                        m = min(m, d[z, y - sign, x + e])
                    for f in range(-1, 2):
                        for e in range(-1, 2):
                            m = min(m, d[z - sign, y + f, x + e])
                    if m + 1 < v:
                        d[z, y, x] = m + 1
    out[:] = d[1:-1, 1:-1, 1:-1]


def march(
    estimator,
    field,
    steps,
    offset,
    t_end,
    mask_rays,
    grid_rays,
    step_world: float,
    early_stop: float,
    *,
    factors: bool = False,
    parts: int = 1,
) -> Samples:
    """The kept samples of R rays, as :meth:`OccupancyGrid.sampling` returns them.

    Args:
        estimator: the model's :class:`pipeline.occupancy.OccupancyGrid` (it must have a mask).
        field: its :class:`pipeline.fields.vm.TensoRFField`.
        steps: the rays' bins (:class:`pipeline.contraction.RaySteps`); offset, t_end: (R,).
        mask_rays: (R, 6) the rays as the estimator's march takes them (bounded: already in mask
            coordinates, :meth:`OccupancyGrid.mask_rays`; contracted: normalised coordinates);
        grid_rays: (R, 6) the model's rays in grid (bounded) or normalised coordinates.
        factors: read the density from the grid's planes and lines (a model in training, whose
            factors change every step) instead of its summed density volume (a fixed model's,
            built once and cached: one trilinear read a sample instead of six factor reads).
        parts: march the rays in this many contiguous parts on as many threads (the kernel
            releases the GIL); the samples are the same for any number.
    """
    distances, strides = march_distances(estimator)
    size = np.array([s + 2 for s in estimator.occupancy.shape], dtype=np.int64)
    contracted = bool(estimator.contracted)
    lo, scale = estimator.frame() if contracted else (torch.zeros(3), torch.ones(3))
    R = steps.t0.shape[0]

    def cpu(v: torch.Tensor | None) -> np.ndarray:
        if v is None:  # a bounded plan has no disparity part
            return np.zeros(R, np.float32)
        return v.detach().contiguous().numpy()

    unused = np.zeros((1, 1, 1), np.float32)
    if factors:
        grid = field.density
        # (H, W, r) and (L, r): a sample's r components of one corner lie side by side in memory.
        planes = tuple(cpu(p[0].permute(1, 2, 0)) for p in grid.planes)
        lines = tuple(cpu(q[0, :, :, 0].T) for q in grid.lines)
        volume = unused
    else:
        planes, lines = (unused,) * 3, (unused[0],) * 3
        volume = cpu(field.density_volume()[0, 0])
    rays = [cpu(mask_rays[:, :3]), cpu(mask_rays[:, 3:]), cpu(grid_rays[:, :3]), cpu(grid_rays[:, 3:])]
    frame = (contracted, cpu(lo).astype(np.float64), cpu(scale).astype(np.float64))
    plan = [cpu(v) for v in (steps.t0, steps.step_t, steps.n_lin, steps.n, steps.rate, steps.du, steps.u_far)]
    plan += [cpu(t_end), cpu(offset)]
    shared = (
        distances, size, strides.to(torch.int64).numpy(), factors, volume, planes, lines,
        float(field.density_shift), float(field.density_scale), float(step_world), float(early_stop),
        float(scale.max()),
    )  # fmt: skip

    def run(first: int, last: int) -> tuple[np.ndarray, ...]:
        """The kept samples of rays first … last − 1 (their ray indices counted from 0)."""
        part = [v[first:last] for v in rays], [v[first:last] for v in plan]
        cap = 16 * (last - first) + 1024
        while True:
            ray, k, sigma = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32)
            count = _march(*part[0], *frame, *part[1], *shared, ray, k, sigma)
            if count >= 0:
                return ray[:count] + first, k[:count], sigma[:count]
            cap *= 4

    bounds = np.linspace(0, R, max(1, min(parts, R // 256)) + 1).astype(int)
    found = run_parts(run, list(zip(bounds[:-1], bounds[1:])), len(bounds) - 1)
    ray, k, sigma = (torch.from_numpy(np.concatenate(v)) for v in zip(*found))
    t = steps.rows(ray).t_at(k + offset.index_select(0, ray))  # as the torch march computes it
    return Samples(ray, k, t, torch.full_like(t, step_world), sigma)
