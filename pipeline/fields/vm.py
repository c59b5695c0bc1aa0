"""TensoRF's field: what is at a point of grid space, from factorised feature grids.

* :class:`VMGrid`: the vector–matrix decomposition of a feature volume (Chen et al. 2022): a
  sum of products of planes and lines, read with ``grid_sample`` (:func:`grid_read`);
* the colour decoders: :class:`AppearanceMLP` (TensoRF's "MLP_Fea", with optional per-image
  appearance codes) and :class:`AppearanceSH` (spherical harmonics, no network);
* :class:`TensoRFField`: a density grid, an appearance grid with its linear basis and
  decoder, and the per-image codes — density and colour at grid points, nothing about rays.

Points are in *grid coordinates*, [−1, 1]³ over the grid (the model maps world points there,
through the scene contraction for an unbounded scene; see :mod:`pipeline.models.tensorf`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.caches import cached, tensor_key
from pipeline.encoding import encoded_size, positional_encoding
from pipeline.fields.baked import BakedGrid
from pipeline.occupancy import dilate_mask

# Plane i spans axes PLANE_AXES[i]; its line runs along LINE_AXES[i] (the remaining axis).
PLANE_AXES = ((0, 1), (0, 2), (1, 2))
LINE_AXES = (2, 1, 0)
GRID_READ_SPLIT = 4  # batch items per grid read (see grid_read)
# VMGrid.products on the CPU as pipeline.fields.vm_cpu's compiled loops (False: grid_sample, the
# reference, which a GPU runs).
COMPILED_READS = True
# Most memory the baked appearance features of a render may take (TensoRFField.baked_colour):
# Lego's default grid keeps 2.7 M of its 7.7 M points, 292 MB of features and a 31 MB index.
BAKED_LIMIT_BYTES = 1 << 30

__all__ = [
    "GRID_READ_SPLIT",
    "AppearanceMLP",
    "AppearanceSH",
    "TensoRFField",
    "VMGrid",
    "grid_read",
    "resolution_for",
    "sh_basis",
]


def grid_read(image: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Bilinear (trilinear) reads of a (1, C, H, W) ((1, C, D, H, W)) grid at (P, 2) ((P, 3))
    coordinates in [−1, 1] (``align_corners=True``): (C, P).

    A CPU runs ``grid_sample`` (forward and backward) on one thread per batch item, so one grid
    read at P points uses one core. The points are read as ``GRID_READ_SPLIT`` batch items of
    the same grid (an expanded view); the values are the same, the backward's sums over points
    come in another grouping (a fixed one: it does not depend on the thread count). Measured on
    2 cores, a 16-channel 200² plane at 300,000 points: forward + backward 101 ms in one piece,
    54 ms in four.

    >>> grid_read(torch.arange(4.0).reshape(1, 1, 2, 2), torch.tensor([[-1.0, -1.0], [0.0, 0.0]]))
    tensor([[0.0000, 1.5000]])
    """
    P, dims = coords.shape
    n = GRID_READ_SPLIT if P >= GRID_READ_SPLIT * 256 else 1
    pad = (-P) % n
    if pad:  # padding points read something, but their outputs are dropped (no gradient)
        coords = torch.cat([coords, coords.new_zeros(pad, dims)])
    grid = coords.reshape(n, -1, *([1] * (dims - 1)), dims)
    out = F.grid_sample(image.expand(n, *image.shape[1:]), grid, mode="bilinear", align_corners=True)
    return out.reshape(n, image.shape[1], -1).transpose(0, 1).reshape(image.shape[1], -1)[:, :P]


def resolution_for(voxels: int, aabb: torch.Tensor) -> list[int]:
    """Grid points per axis so that about ``voxels`` cubic voxels fill ``aabb`` (2, 3).

    >>> resolution_for(1000, torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 4.0]]))
    [5, 10, 20]
    """
    size = aabb[1] - aabb[0]
    side = (float(size.prod()) / voxels) ** (1.0 / 3.0)
    return [max(2, int(round(float(s) / side))) for s in size]


class VMGrid(nn.Module):
    """Vector–matrix factorised feature grid over [−1, 1]³ (TensoRF's VM decomposition).

    Component c of plane/line pair i gives P_i,c(x_a, x_b) · L_i,c(x_l) (bilinear and linear
    interpolation of the grid points, ``align_corners=True``: ±1 are the outermost points).

    Args:
        ranks: components per pair (3 ints).
        resolution: grid points along x, y, z (3 ints).
        scale: standard deviation of the random initial values.
    """

    def __init__(self, ranks: list[int], resolution: list[int], scale: float = 0.1):
        super().__init__()
        self.ranks = list(ranks)
        self.planes = nn.ParameterList()
        self.lines = nn.ParameterList()
        for i, (a, b) in enumerate(PLANE_AXES):
            line = LINE_AXES[i]
            self.planes.append(nn.Parameter(scale * torch.randn(1, ranks[i], resolution[b], resolution[a])))
            self.lines.append(nn.Parameter(scale * torch.randn(1, ranks[i], resolution[line], 1)))

    def products(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(P, 3) points in [−1, 1] -> three (r_i, P) plane·line products, one per pair.

        On the CPU as :mod:`pipeline.fields.vm_cpu`'s compiled loops (``COMPILED_READS``), for
        points that need no gradient of their own; else with ``grid_sample``.
        """
        if COMPILED_READS and x.device.type == "cpu" and not x.requires_grad:
            from pipeline.fields.vm_cpu import plane_line_products  # numba: imported on first use

            pairs = tuple((a, b, LINE_AXES[i]) for i, (a, b) in enumerate(PLANE_AXES))
            return plane_line_products(x, pairs, list(self.planes), list(self.lines))
        out = []
        for i, (a, b) in enumerate(PLANE_AXES):
            along = x[:, LINE_AXES[i]]
            # A line is a (r, L, 1) image read at (0, x_l): grid_sample does the linear interpolation.
            line_coords = torch.stack([torch.zeros_like(along), along], dim=-1)
            plane_coords = torch.stack([x[:, a], x[:, b]], dim=-1)  # (several times faster than x[:, (a, b)])
            out.append(grid_read(self.planes[i], plane_coords) * grid_read(self.lines[i], line_coords))
        return out

    @torch.no_grad()
    def gridpoint_reader(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """A function from (P, 3) grid points, int64 indices (x, y, z), to their (P, Σ r_i)
        components (as :meth:`features`): the factors' stored values multiplied, nothing
        interpolated, so what :meth:`features` reads at those points to rounding. Reads the
        factors as they are now (copied into row-per-point tables once, here)."""
        planes = [p[0].flatten(1).T.contiguous() for p in self.planes]  # (H·W, r_i)
        lines = [q[0, :, :, 0].T.contiguous() for q in self.lines]  # (L, r_i)
        widths = [p.shape[3] for p in self.planes]

        def read(ijk: torch.Tensor) -> torch.Tensor:
            parts = []
            for i, (a, b) in enumerate(PLANE_AXES):
                plane = planes[i].index_select(0, ijk[:, b] * widths[i] + ijk[:, a])
                parts.append(plane * lines[i].index_select(0, ijk[:, LINE_AXES[i]]))
            return torch.cat(parts, dim=1)

        return read

    def summed(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 3) -> (P,): the sum of all components (a scalar field, e.g. density)."""
        return sum(prod.sum(0) for prod in self.products(x))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 3) -> (P, Σ r_i): every component separately (input of a linear basis)."""
        return torch.cat(self.products(x), dim=0).T

    @torch.no_grad()
    def resample(self, resolution: list[int], lo: list[int] | None = None, hi: list[int] | None = None) -> None:
        """Crop to grid points ``lo[k]:hi[k]`` per axis (optional), then interpolate to
        ``resolution``. The factors become new Parameters (a leaf whose shape changed in place
        would clash with autograd's cached metadata); see :meth:`TensoRF.after_step`."""
        for i, (a, b) in enumerate(PLANE_AXES):
            line = LINE_AXES[i]
            plane, vec = self.planes[i].data, self.lines[i].data
            if lo is not None:
                plane = plane[:, :, lo[b] : hi[b], lo[a] : hi[a]]
                vec = vec[:, :, lo[line] : hi[line], :]
            plane = F.interpolate(plane, size=(resolution[b], resolution[a]), mode="bilinear", align_corners=True)
            vec = F.interpolate(vec, size=(resolution[line], 1), mode="bilinear", align_corners=True)
            self.planes[i] = nn.Parameter(plane.contiguous())
            self.lines[i] = nn.Parameter(vec.contiguous())

    @torch.no_grad()
    def dense(self) -> torch.Tensor:
        """The summed field at every grid point: (Z, Y, X), f[z, y, x] = Σ_i Σ_c P_i,c · L_i,c.

        Each product of a bilinear plane and a linear line is trilinear inside a grid cell, so
        trilinear interpolation of this volume reproduces :meth:`summed` exactly (to rounding).
        """
        (p0, p1, p2), (l0, l1, l2) = [p[0] for p in self.planes], [q[0, :, :, 0] for q in self.lines]
        return (
            torch.einsum("ryx,rz->zyx", p0, l0)
            + torch.einsum("rzx,ry->zyx", p1, l1)
            + torch.einsum("rzy,rx->zyx", p2, l2)
        )

    def tv(self) -> torch.Tensor:
        """Total variation of the planes, TensoRF's smoothness prior for real scenes:
        Σ_planes 0.02 · (mean squared difference of neighbours along each of the two axes)."""
        total = 0.0
        for p in self.planes:
            total = total + 0.02 * (
                (p[:, :, 1:] - p[:, :, :-1]).square().mean() + (p[:, :, :, 1:] - p[:, :, :, :-1]).square().mean()
            )
        return total

    def l1(self) -> torch.Tensor:
        """Mean absolute value of the factors (TensoRF's sparsity prior on density)."""
        return sum(p.abs().mean() + q.abs().mean() for p, q in zip(self.planes, self.lines))


class AppearanceMLP(nn.Module):
    """Colour from appearance features and view direction (TensoRF's "MLP_Fea" decoder).

    c = sigmoid(MLP([f, γ(f), d, γ(d), a])), two hidden ReLU layers of ``width``; a is the
    optional per-image appearance code (``code_dim`` > 0; NeRF-W's and nerfacto's embedding).

    The direction and the code are the same for every sample of a ray, so the first layer's
    share of them (plus its bias) is computed once per ray and added to each sample's share of
    the features: the same sums as one layer over the concatenated input, without building
    that input sample by sample (with RENDER_WEIGHT_THRESHOLD, the colour stage of half a
    kitchen view went from 6.18 to 3.24 s of CPU time under torch.profiler).
    """

    def __init__(self, feat_dim: int, feat_pe: int, view_pe: int, width: int, code_dim: int = 0):
        super().__init__()
        self.feat_pe, self.view_pe = feat_pe, view_pe
        self.feat_in = encoded_size(feat_dim, feat_pe)  # columns of the first layer that see the features
        in_dim = self.feat_in + encoded_size(3, view_pe) + code_dim
        self.net = nn.Sequential(
            nn.Linear(in_dim, width),
            nn.ReLU(inplace=True),
            nn.Linear(width, width),
            nn.ReLU(inplace=True),
            nn.Linear(width, 3),
        )
        nn.init.zeros_(self.net[-1].bias)

    def forward(
        self,
        feat: torch.Tensor,
        viewdir: torch.Tensor,
        code: torch.Tensor | None = None,
        ray: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(P, feat_dim) features -> (P, 3) colours in [0, 1].

        ``viewdir`` (unit directions, 3 columns) and ``code`` (code_dim columns) have a row per
        sample, or, with ``ray`` (P,), a row per ray, sample i then taking row ``ray[i]``.
        """
        first, last = self.net[0], self.net[4]
        rendering = not torch.is_grad_enabled()
        if ray is not None and rendering:
            # Only the rays with a coloured sample get a per-ray term (a Lego chunk: 3,452 of 8,192).
            used, ray = torch.unique_consecutive(ray, return_inverse=True)
            viewdir = viewdir.index_select(0, used)
            code = code.index_select(0, used) if code is not None else None
        per_ray = [positional_encoding(viewdir, self.view_pe)] + ([code] if code is not None else [])
        ray_term = torch.addmm(first.bias, torch.cat(per_ray, -1), first.weight[:, self.feat_in :].T)
        if ray is not None:
            ray_term = ray_term.index_select(0, ray)  # (~10x faster than ray_term[ray], forward and backward)
        feature_term = (positional_encoding(feat, self.feat_pe), first.weight[:, : self.feat_in].T)
        # A render adds the features' share into ray_term's rows (its own buffer): the same sums
        # with one (P, width) buffer fewer to fill (a fresh one costs its page faults).
        hidden = ray_term.addmm_(*feature_term) if rendering else torch.addmm(ray_term, *feature_term)
        h = self.net[3](self.net[2](torch.relu_(hidden)))
        if rendering:
            # The last layer as W · hᵀ: MKL's product with 3 output columns took ~3x as long as with
            # 3 rows. Training keeps nn.Linear's (the same sums, but not always the same last bits).
            return torch.sigmoid(torch.addmm(last.bias[:, None], last.weight, h.T).T)
        return torch.sigmoid(last(h))


def sh_basis(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to degree 2 of unit directions: (P, 3) -> (P, 9).

    Y_00 = ½√(1/π); Y_1m = √(3/4π)·(−y, z, −x); Y_2m = ½√(15/π)·xy, −½√(15/π)·yz,
    ¼√(5/π)·(3z² − 1), −½√(15/π)·xz, ¼√(15/π)·(x² − y²).

    >>> [round(v, 4) for v in sh_basis(torch.tensor([[0.0, 0.0, 1.0]]))[0].tolist()]
    [0.2821, -0.0, 0.4886, -0.0, 0.0, -0.0, 0.6308, -0.0, 0.0]
    """
    x, y, z = d.unbind(-1)
    c0, c1 = 0.28209479177387814, 0.4886025119029199
    c2, c3, c4 = 1.0925484305920792, 0.31539156525252005, 0.5462742152960396
    return torch.stack(
        [
            torch.full_like(x, c0),
            -c1 * y,
            c1 * z,
            -c1 * x,
            c2 * x * y,
            -c2 * y * z,
            c3 * (2 * z * z - x * x - y * y),
            -c2 * x * z,
            c4 * (x * x - y * y),
        ],
        dim=-1,
    )


class AppearanceSH(nn.Module):
    """Colour from 27 features read as 9 SH coefficients per channel (TensoRF's "SH" decoder,
    no network): c = sigmoid(Σ_m k_{c,m} Y_m(d))."""

    def forward(
        self, feat: torch.Tensor, viewdir: torch.Tensor, code: None = None, ray: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(P, 27) features and unit directions (P, 3), or (R, 3) with ``ray`` (P,) -> (P, 3) colours in [0, 1]."""
        coeffs = feat.reshape(-1, 3, 9)
        basis = sh_basis(viewdir)
        return torch.sigmoid(torch.einsum("pcm,pm->pc", coeffs, basis if ray is None else basis.index_select(0, ray)))


class TensoRFField(nn.Module):
    """Density and colour at points in grid coordinates.

    density: σ = softplus(Σ density components + ``density_shift``) · ``density_scale`` (per
    world unit of the model's step); colour: ``decoder``(basis(appearance components), view
    direction, per-image code).

    Args:
        resolution: grid points along x, y, z of both grids.
        density_rank, app_rank: components per plane/line pair of each grid.
        app_dim: appearance features after the linear basis (the decoder's input).
        decoder: ``mlp`` (:class:`AppearanceMLP`, with ``feat_pe``, ``view_pe``, ``mlp_width``)
            or ``sh`` (:class:`AppearanceSH`: app_dim must be 27, no codes).
        num_images, appearance_dim: rows and size of the per-image appearance codes (0: none).
    """

    def __init__(
        self,
        resolution: list[int],
        *,
        density_rank: int,
        app_rank: int,
        app_dim: int,
        feat_pe: int,
        view_pe: int,
        mlp_width: int,
        decoder: str,
        density_shift: float,
        density_scale: float,
        num_images: int,
        appearance_dim: int,
    ):
        super().__init__()
        self.density_shift, self.density_scale = density_shift, density_scale
        self.density = VMGrid([density_rank] * 3, resolution)
        self.appearance = VMGrid([app_rank] * 3, resolution)
        self.basis = nn.Linear(3 * app_rank, app_dim, bias=False)
        if decoder == "sh":
            if app_dim != 27:
                raise ValueError(
                    f"decoder 'sh' reads 27 features (3 colours × 9 SH coefficients), not app_dim {app_dim}"
                )
            if appearance_dim:
                raise ValueError(
                    "decoder 'sh' has no network to take per-image appearance codes: "
                    "set tensorf.appearance_dim: 0 or decoder: mlp"
                )
            self.decoder = AppearanceSH()
        else:
            self.decoder = AppearanceMLP(app_dim, feat_pe, view_pe, mlp_width, appearance_dim)
        # Per-image codes start near zero: at first every image looks the same, as without them.
        self.codes = nn.Embedding(num_images, appearance_dim) if appearance_dim and num_images else None
        if self.codes is not None:
            nn.init.normal_(self.codes.weight, std=0.01)

    # --- density -----------------------------------------------------------------------------
    def sigma(self, xn: torch.Tensor) -> torch.Tensor:
        """(P, 3) grid coordinates -> (P,) density."""
        if not self.training and not torch.is_grad_enabled():
            # Rendering a fixed model: one trilinear read of the summed density volume instead
            # of six factor reads (same values; ~6x less work per sample, measured).
            f = grid_read(self.density_volume(), xn)[0]
        else:
            f = self.density.summed(xn)
        return self.activate(f)

    def activate(self, features: torch.Tensor) -> torch.Tensor:
        """Summed density features (any shape) -> density."""
        return F.softplus(features + self.density_shift) * self.density_scale

    def density_volume(self) -> torch.Tensor:
        """(1, 1, Z, Y, X) summed density features at the grid points, cached until the density
        factors change (they change every training step: only used in eval mode)."""
        return cached(self, "_volume", tensor_key(*self.density.parameters()), self._dense_density)

    def _dense_density(self) -> torch.Tensor:
        return self.density.dense()[None, None].contiguous()

    # --- colour ------------------------------------------------------------------------------
    def rgb(
        self, xn: torch.Tensor, viewdir: torch.Tensor, code: torch.Tensor | None = None, ray: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(P, 3) grid coordinates, unit view directions and (P, appearance_dim) codes -> (P, 3)
        colours; with ``ray`` (P,), ``viewdir`` and ``code`` have a row per ray instead (see
        :class:`AppearanceMLP`)."""
        return self.decode(self.colour_features(xn), viewdir, code, ray)

    def colour_features(self, xn: torch.Tensor, min_sigma: float | None = None) -> torch.Tensor:
        """(P, 3) grid coordinates -> (P, app_dim) appearance features, the decoder's input.

        ``min_sigma``: when rendering a fixed model, the density below which the caller colours
        no sample; the features are then read from :meth:`baked_colour` (the same values to
        rounding, several times faster), points it lacks from the grids.
        """
        if min_sigma is not None and not self.training and not torch.is_grad_enabled():
            baked = self.baked_colour(min_sigma)
            if baked is not None:
                values, missing = baked.read(xn)
                if bool(missing.any()):
                    lacking = torch.nonzero(missing).squeeze(1)
                    values.index_copy_(0, lacking, self.grid_features(xn.index_select(0, lacking)))
                return values
        return self.grid_features(xn)

    def grid_features(self, xn: torch.Tensor) -> torch.Tensor:
        """:meth:`colour_features` read from the grids and the basis (exact, with gradients)."""
        return self.basis(self.appearance.features(xn))

    def baked_colour(self, min_sigma: float) -> BakedGrid | None:
        """The appearance features at every grid point that is a corner of a cell where the
        density reaches ``min_sigma`` (a sample's density is at most its cell's largest corner
        density: trilinear, then monotone), cached until the grids change; None if they would
        take more than ``BAKED_LIMIT_BYTES`` (the grids are read instead). The values are the
        factors' own at those points (:meth:`VMGrid.gridpoint_reader`; Lego's 2.7 M points:
        0.62 s, 1.5 s read through the interpolating grid reads)."""
        params = [*self.density.parameters(), *self.appearance.parameters(), *self.basis.parameters()]
        return cached(self, "_baked", (tensor_key(*params), float(min_sigma)), lambda: self._bake_colour(min_sigma))

    def _bake_colour(self, min_sigma: float) -> BakedGrid | None:
        seen = self.activate(self.density_volume()[0, 0]) >= min_sigma * (1.0 - 1e-4)  # (Z, Y, X), margin: rounding
        keep = dilate_mask(seen, 1)
        size = int(keep.sum()) * self.basis.out_features * 4 + keep.numel() * 4  # features + row index
        if size > BAKED_LIMIT_BYTES:
            return None
        components = self.appearance.gridpoint_reader()
        return BakedGrid(keep, lambda ijk: self.basis(components(ijk)))

    def decode(
        self,
        features: torch.Tensor,
        viewdir: torch.Tensor,
        code: torch.Tensor | None = None,
        ray: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(P, app_dim) features -> (P, 3) colours (the arguments as :meth:`rgb`'s)."""
        return self.decoder(features, viewdir, code, ray)

    def codes_for(
        self, count: int, image_index: torch.Tensor | None, test_code: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """(count, appearance_dim) codes: each ray's training image's (``image_index`` (count,)),
        else ``test_code``, else the mean code; None without codes."""
        if self.codes is None:
            return None
        if image_index is not None:
            return self.codes(image_index)
        code = test_code if test_code is not None else self.codes.weight.mean(0)
        return code.expand(count, -1)

    # --- what training changes ---------------------------------------------------------------
    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.density.parameters()) + list(self.appearance.parameters())

    def network_parameters(self) -> list[nn.Parameter]:
        """The basis, the decoder and the codes (a learning rate of their own, see the model)."""
        nets = list(self.basis.parameters()) + list(self.decoder.parameters())
        return nets + (list(self.codes.parameters()) if self.codes is not None else [])

    @torch.no_grad()
    def resample(self, resolution: list[int], lo: list[int] | None = None, hi: list[int] | None = None) -> None:
        """Resample both grids to ``resolution`` (optionally after cropping to points lo:hi)."""
        self.density.resample(resolution, lo, hi)
        self.appearance.resample(resolution, lo, hi)

    def tv(self) -> torch.Tensor:
        """Total variation of both grids' planes."""
        return self.density.tv() + self.appearance.tv()

    def l1(self) -> torch.Tensor:
        """L1 of the density factors (sparsity)."""
        return self.density.l1()
