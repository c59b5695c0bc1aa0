"""A fixed field's values stored at some of its grid's points and read trilinearly.

For rendering a trained model. TensoRF's appearance features are sums of plane·line products
(bilinear times linear), and its linear basis keeps them so: inside each grid cell they are
trilinear. Their values at the cell's eight corners, interpolated trilinearly, are therefore the
same features to rounding, read as one weighted sum of eight rows (``embedding_bag``) instead of
three plane reads, three line reads and a matrix product (a Lego view's colour features: 2.5x
less time on one core, see docs/measurements.md).

Only the points a render can ask for are stored (the caller says which: for TensoRF, the
corners of cells where the density is high enough for a sample to get a colour); a point with a
corner not stored, or outside the grid, is reported missing and read the slow way by the caller,
so what is stored decides the speed, never the values.

On the CPU the read is one compiled loop (numba, :func:`_read`): a point's eight corners found
and summed in one pass, where the torch read makes a dozen passes over (P, 8) index and weight
arrays (a Lego chunk of 27,650 coloured samples: 10.4 ms in torch, see docs/measurements.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit

__all__ = ["BakedGrid"]

# The compiled read on the CPU (False: the torch read everywhere, as on a GPU).
COMPILED_READ = True


@njit(cache=True, nogil=True)
def _read(xn, top, rows, table, values, missing):
    """:meth:`BakedGrid.read` of points xn (P, 3) into values (P, C) and missing (P,): the same
    cell choice and the same sum of the eight corners' rows, in the same order."""
    X, Y = int(top[0]) + 1, int(top[1]) + 1
    C, last = table.shape[1], rows.shape[0] - 1
    one, half = np.float32(1.0), np.float32(0.5)
    row = np.empty(8, np.int64)  # a point's corners: their table rows and weights (z, y, x bits)
    weight = np.empty(8, np.float32)
    for p in range(xn.shape[0]):
        ux = (xn[p, 0] + one) * (half * top[0])
        uy = (xn[p, 1] + one) * (half * top[1])
        uz = (xn[p, 2] + one) * (half * top[2])
        lost = not (0.0 <= ux <= top[0] and 0.0 <= uy <= top[1] and 0.0 <= uz <= top[2])
        # The cell's low corner (the last cell for a point on the far face) and the offsets in it.
        x0 = min(max(math.floor(ux), 0.0), max(top[0] - one, 0.0))
        y0 = min(max(math.floor(uy), 0.0), max(top[1] - one, 0.0))
        z0 = min(max(math.floor(uz), 0.0), max(top[2] - one, 0.0))
        fx, fy, fz = ux - np.float32(x0), uy - np.float32(y0), uz - np.float32(z0)
        base = (int(z0) * Y + int(y0)) * X + int(x0)
        k = 0
        for dz in range(2):
            wz = fz if dz else one - fz
            for dy in range(2):
                wy = fy if dy else one - fy
                for dx in range(2):
                    row[k] = rows[min(max(base + (dz * Y + dy) * X + dx, 0), last)]
                    weight[k] = wz * wy * (fx if dx else one - fx)
                    if row[k] < 0:
                        lost, row[k], weight[k] = True, 0, 0.0
                    k += 1
        # Unrolled over the corners, held in locals: so the loop over the channels compiles to
        # vector code (a loop over k inside it, or the corners read from the arrays there, ran
        # 2-3x slower); the corners are summed in order.
        r0, r1, r2, r3, r4, r5, r6, r7 = row
        w0, w1, w2, w3, w4, w5, w6, w7 = weight
        for c in range(C):
            values[p, c] = (
                w0 * table[r0, c] + w1 * table[r1, c] + w2 * table[r2, c] + w3 * table[r3, c]
                + w4 * table[r4, c] + w5 * table[r5, c] + w6 * table[r6, c] + w7 * table[r7, c]
            )  # fmt: skip
        missing[p] = lost


class BakedGrid:
    """Values (C per point) of a field at the ``keep`` points of a grid over [−1, 1]³.

    Args:
        keep: (Z, Y, X) bool, the grid points to store (x fastest, as ``VMGrid.dense``).
        values_at: (P, 3) grid points, int64 indices (x, y, z) -> (P, C) the values there.
        chunk: points per ``values_at`` call while baking.
    """

    def __init__(self, keep: torch.Tensor, values_at: Callable[[torch.Tensor], torch.Tensor], chunk: int = 1 << 16):
        Z, Y, X = keep.shape
        if min(keep.shape) < 2:
            raise ValueError(f"a baked grid needs at least 2 points per axis, not {tuple(keep.shape)}")
        device = keep.device
        self.shape = (X, Y, Z)
        self.top = torch.tensor([X - 1, Y - 1, Z - 1], dtype=torch.float32, device=device)
        flat = torch.nonzero(keep.reshape(-1)).squeeze(1)  # (N,) kept points, x fastest
        # (N, C), filled chunk by chunk so that baking adds little beyond the table to peak memory;
        # with nothing kept, one row that every read reports missing.
        self.table = torch.zeros(1, 1, device=device)
        for i in range(0, flat.numel(), chunk):
            part = flat[i : i + chunk]
            ijk = torch.stack([part % X, (part // X) % Y, part // (X * Y)], dim=1)
            values = values_at(ijk)
            if i == 0:
                self.table = values.new_empty(flat.numel(), values.shape[1])
            self.table[i : i + part.numel()] = values
        # Row of each grid point in the table, −1 where not stored.
        self.rows = torch.full((keep.numel(),), -1, dtype=torch.int32, device=device)
        self.rows[flat] = torch.arange(flat.numel(), dtype=torch.int32, device=device)
        # Flat offsets of a cell's 8 corners, in the order of :meth:`read`'s weights (z, y, x bits).
        self.offsets = torch.tensor(
            [(dz * Y + dy) * X + dx for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], device=device
        )

    def read(self, xn: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(P, 3) grid coordinates -> (P, C) trilinear values (as ``grid_sample`` with
        ``align_corners=True``) and (P,) bool ``missing``: points whose values are not valid here
        (a corner not stored, or outside the grid)."""
        if COMPILED_READ and xn.device.type == "cpu":
            values = self.table.new_empty(xn.shape[0], self.table.shape[1])
            missing = torch.empty(xn.shape[0], dtype=torch.bool)
            points = xn.detach().to(torch.float32).contiguous().numpy()
            _read(points, self.top.numpy(), self.rows.numpy(), self.table.numpy(), values.numpy(), missing.numpy())
            return values, missing
        X, Y, _ = self.shape
        P = xn.shape[0]
        u = (xn + 1.0) * (0.5 * self.top)  # (P, 3) in grid points
        inside = ((u >= 0) & (u <= self.top)).all(dim=1)
        i0 = torch.minimum(u.floor(), (self.top - 1).clamp(min=0)).clamp(min=0)  # the cell's low corner
        f = u - i0  # (P, 3) in [0, 1] for points inside
        i0 = i0.long()
        base = (i0[:, 2] * Y + i0[:, 1]) * X + i0[:, 0]
        corners = (base[:, None] + self.offsets).clamp_(0, self.rows.numel() - 1)  # (P, 8)
        rows = self.rows.index_select(0, corners.reshape(-1)).reshape(P, 8)
        g = torch.stack([1.0 - f, f], dim=1)  # (P, 2, 3): weight of the low / high corner per axis
        weights = (g[:, :, None, None, 2] * g[:, None, :, None, 1] * g[:, None, None, :, 0]).reshape(P, 8)
        missing = ~inside | (rows < 0).any(dim=1)
        values = F.embedding_bag(rows.clamp(min=0), self.table, per_sample_weights=weights, mode="sum")
        return values, missing
