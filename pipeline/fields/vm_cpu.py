"""The plane·line products of a :class:`pipeline.fields.vm.VMGrid` on the CPU as compiled loops
(numba), forward and backward: what :meth:`VMGrid.products` reads with ``grid_sample`` there.

A training step of the fast model read its grids with ``grid_sample`` and spent more time in
``grid_sampler_2d_backward`` than in anything else (71 of 243 ms on Lego, bench/bench_profile.py):
on a CPU it scatters each point's gradient into every channel of the plane, channel after
channel a plane apart in memory, and the split that keeps both cores busy (``GRID_READ_SPLIT``)
makes autograd zero and sum a plane-sized gradient per batch item. Here each point's four plane
corners and two line points are found once (:func:`_corners`), then the loops run channel by
channel (:func:`_forward`, :func:`_backward`): one channel of a plane (~180 kB for Lego's
282×159) stays in cache while every point reads or adds to it, and the channels are split
between threads, so no two threads add to the same gradient and the sums come in one order
for any thread count.

The values are ``grid_sample``'s (bilinear, ``align_corners=True``, zero outside) to rounding:
the corner weights are computed in float64 here. Points are never differentiated (their
gradient is not computed): :meth:`VMGrid.products` reads points that need one with ``grid_sample``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from pipeline.kernel_threads import run_parts

__all__ = ["plane_line_products"]


@njit(cache=True, nogil=True)
def _corners(x, a, b, c, H, W, L, idx, w, lidx, lw):
    """For points x (P, 3) in [−1, 1]: the flat indices idx (P, 4) into an (H, W) plane read at
    (x_a along W, x_b along H) and their bilinear weights w (P, 4), the indices lidx (P, 2)
    into a line of L points read at x_c and their weights lw (P, 2); a corner outside weighs 0
    (its index: 0)."""
    for p in range(x.shape[0]):
        u = (x[p, a] + 1.0) * 0.5 * (W - 1)
        v = (x[p, b] + 1.0) * 0.5 * (H - 1)
        s = (x[p, c] + 1.0) * 0.5 * (L - 1)
        u0, v0, s0 = int(math.floor(u)), int(math.floor(v)), int(math.floor(s))
        fu, fv, fs = u - u0, v - v0, s - s0
        k = 0
        for dv in range(2):
            vv = v0 + dv
            wv = fv if dv else 1.0 - fv
            for du in range(2):
                uu = u0 + du
                wu = fu if du else 1.0 - fu
                if 0 <= vv < H and 0 <= uu < W:
                    idx[p, k], w[p, k] = vv * W + uu, wv * wu
                else:
                    idx[p, k], w[p, k] = 0, 0.0
                k += 1
        for ds in range(2):
            ss = s0 + ds
            if 0 <= ss < L:
                lidx[p, ds], lw[p, ds] = ss, fs if ds else 1.0 - fs
            else:
                lidx[p, ds], lw[p, ds] = 0, 0.0


@njit(cache=True, nogil=True)
def _forward(plane, line, idx, w, lidx, lw, first, last, out):
    """out[c, p] = plane_c(point p) · line_c(point p) for channels first … last − 1; plane
    (r, H·W), line (r, L), out (r, P)."""
    for c in range(first, last):
        pc, lc = plane[c], line[c]
        for p in range(idx.shape[0]):
            pv = w[p, 0] * pc[idx[p, 0]] + w[p, 1] * pc[idx[p, 1]] + w[p, 2] * pc[idx[p, 2]] + w[p, 3] * pc[idx[p, 3]]
            out[c, p] = pv * (lw[p, 0] * lc[lidx[p, 0]] + lw[p, 1] * lc[lidx[p, 1]])


@njit(cache=True, nogil=True)
def _backward(plane, line, idx, w, lidx, lw, grad, first, last, grad_plane, grad_line):
    """Add d(Σ grad · out)/d(plane, line) of channels first … last − 1 into grad_plane (r, H·W)
    and grad_line (r, L), points in order."""
    for c in range(first, last):
        pc, lc, gp, gl = plane[c], line[c], grad_plane[c], grad_line[c]
        for p in range(idx.shape[0]):
            g = grad[c, p]
            pv = w[p, 0] * pc[idx[p, 0]] + w[p, 1] * pc[idx[p, 1]] + w[p, 2] * pc[idx[p, 2]] + w[p, 3] * pc[idx[p, 3]]
            lv = lw[p, 0] * lc[lidx[p, 0]] + lw[p, 1] * lc[lidx[p, 1]]
            for k in range(4):
                gp[idx[p, k]] += w[p, k] * g * lv
            gl[lidx[p, 0]] += lw[p, 0] * g * pv
            gl[lidx[p, 1]] += lw[p, 1] * g * pv


def _by_channels(kernel, ranks: list[int], args_of) -> None:
    """Run ``kernel(*args_of(i), first, last, ...)`` over the channels of every pair i, the
    channels split between torch's threads (the kernels release the GIL)."""
    jobs = []
    threads = max(1, torch.get_num_threads())
    for i, r in enumerate(ranks):
        bounds = np.linspace(0, r, min(threads, r) + 1).astype(int)
        jobs += [(i, int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    run_parts(lambda i, a, b: kernel(*args_of(i, a, b)), jobs, threads)


class _PlaneLineProducts(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, pairs, *factors):
        n = len(pairs)
        planes, lines = factors[:n], factors[n:]
        xs = x.detach().to(torch.float64).contiguous().numpy()
        geometry = []
        for (a, b, c), plane, line in zip(pairs, planes, lines):
            P = xs.shape[0]
            g = (np.empty((P, 4), np.int32), np.empty((P, 4), np.float32), np.empty((P, 2), np.int32),
                 np.empty((P, 2), np.float32))  # fmt: skip
            _corners(xs, a, b, c, plane.shape[2], plane.shape[3], line.shape[2], *g)
            geometry.append(g)
        flat_planes = [p.detach().contiguous().reshape(p.shape[1], -1).numpy() for p in planes]
        flat_lines = [q.detach().contiguous().reshape(q.shape[1], -1).numpy() for q in lines]
        outs = [torch.empty(p.shape[1], x.shape[0]) for p in planes]
        out_np = [o.numpy() for o in outs]
        _by_channels(
            _forward,
            [p.shape[1] for p in planes],
            lambda i, a, b: (flat_planes[i], flat_lines[i], *geometry[i], a, b, out_np[i]),
        )
        ctx.geometry = geometry
        ctx.save_for_backward(*factors)
        return tuple(outs)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        factors = ctx.saved_tensors
        n = len(grads)
        planes, lines = factors[:n], factors[n:]
        grad_planes = [torch.zeros_like(p) for p in planes]
        grad_lines = [torch.zeros_like(q) for q in lines]
        todo = [i for i, g in enumerate(grads) if g is not None]  # pairs whose products were used

        args = []  # per pair in todo: factors, geometry, output gradient, factor gradients
        for i in todo:
            p, q = planes[i].detach().contiguous(), lines[i].detach().contiguous()
            flat = (p.reshape(p.shape[1], -1).numpy(), q.reshape(q.shape[1], -1).numpy())
            into = (grad_planes[i].view(p.shape[1], -1).numpy(), grad_lines[i].view(q.shape[1], -1).numpy())
            args.append((flat, ctx.geometry[i], grads[i].contiguous().numpy(), into))
        _by_channels(
            _backward,
            [planes[i].shape[1] for i in todo],
            lambda j, a, b: (*args[j][0], *args[j][1], args[j][2], a, b, *args[j][3]),
        )
        return (None, None, *grad_planes, *grad_lines)


def plane_line_products(
    x: torch.Tensor, pairs: tuple[tuple[int, int, int], ...], planes: list[torch.Tensor], lines: list[torch.Tensor]
) -> list[torch.Tensor]:
    """(P, 3) points in [−1, 1] -> one (r_i, P) product per pair i: plane_i (1, r_i, H, W) read
    at (x_a along W, x_b along H) times line_i (1, r_i, L, 1) read at x_c, pairs[i] = (a, b, c);
    differentiable in the planes and lines (float32, on the CPU)."""
    return list(_PlaneLineProducts.apply(x, pairs, *planes, *lines))
