"""A fast radiance field: TensoRF's vector–matrix factorised grids (Chen et al. 2022) with an
occupancy mask, early ray termination and coarse-to-fine growth, rendered by the shared
compositing code of :mod:`pipeline.render`.

Why this design on a CPU (measured on the 2-core machine, see the issue-4 report): the
8×256 MLP of :mod:`pipeline.models.nerf` costs ~2 s per 65,536 samples forward+backward;
one bilinear ``grid_sample`` lookup in a 16-channel plane costs ~0.01 s, and its forward
alone ~0.002 s. So the field is a sum of products of planes and lines (``VMGrid``), and the
expensive backward pass only runs on the samples that can matter:

1. rays are clipped to the scene box (``aabb``), which shrinks to the occupied region;
2. candidate samples every ``step`` (``step_ratio`` voxels) are dropped where the occupancy
   mask (a bool buffer, rebuilt at ``mask_steps``) says the space is empty;
3. a gradient-free first pass (``march``) evaluates density on the survivors segment by
   segment and stops each ray once its transmittance falls below ``early_stop``;
4. only those samples get density with gradients, and only samples whose weight exceeds
   ``weight_threshold`` get a colour (appearance grid + a small MLP).

Samples per ray follow from the step (``step_ratio`` × mean voxel side of the current grid)
and the ray's length inside the box; the ``num_samples`` argument of ``forward`` is unused.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.encoding import encoded_size, positional_encoding
from pipeline.models.base import RadianceModel
from pipeline.render import composite, compositing_weights, transmittance

# Plane i spans axes PLANE_AXES[i]; its line runs along LINE_AXES[i] (the remaining axis).
PLANE_AXES = ((0, 1), (0, 2), (1, 2))
# Coarse step of the empty-space skip, in mask points (see TensoRF.skip_empty).
SKIP = 4
LINE_AXES = (2, 1, 0)


def resolution_for(voxels: int, aabb: torch.Tensor) -> list[int]:
    """Grid points per axis so that about ``voxels`` cubic voxels fill ``aabb`` (2, 3).

    >>> resolution_for(1000, torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 4.0]]))
    [5, 10, 20]
    """
    size = aabb[1] - aabb[0]
    side = (float(size.prod()) / voxels) ** (1.0 / 3.0)
    return [max(2, int(round(float(s) / side))) for s in size]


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


def packed_to_padded(ray: torch.Tensor, num_rays: int):
    """Row and column of each packed sample in an (R, M) padded layout.

    Args:
        ray: (P,) ray index of each sample, sorted (samples of a ray contiguous, in order).
        num_rays: R.

    Returns:
        col: (P,) position of each sample within its ray; M: the longest ray's sample count.

    >>> packed_to_padded(torch.tensor([0, 0, 2, 2, 2]), 3)
    (tensor([0, 1, 0, 1, 2]), 3)
    """
    counts = torch.bincount(ray, minlength=num_rays)
    first = torch.cumsum(counts, 0) - counts
    col = torch.arange(ray.shape[0], device=ray.device) - first[ray]
    return col, int(counts.max()) if ray.numel() else 0


def dilate_mask(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """(X, Y, Z) bool -> the same, True within Chebyshev distance ``radius`` of a True point
    (one max-pool per axis: separable, so cost grows with radius, not radius³).

    >>> dilate_mask(torch.tensor([[[False, False, True, False]]]), 1).int().tolist()
    [[[0, 1, 1, 1]]]
    """
    x = mask[None, None].float()
    for axis in range(3):
        kernel = [1, 1, 1]
        kernel[axis] = 2 * radius + 1
        pad = [0, 0, 0]
        pad[axis] = radius
        x = F.max_pool3d(x, kernel, stride=1, padding=pad)
    return x[0, 0] > 0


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
        """(P, 3) points in [−1, 1] -> three (r_i, P) plane·line products, one per pair."""
        out = []
        for i, (a, b) in enumerate(PLANE_AXES):
            coords = x[:, (a, b)].reshape(1, -1, 1, 2)
            along = x[:, LINE_AXES[i]]
            # A line is a (r, L, 1) image read at (0, x_l): grid_sample does the linear interpolation.
            line_coords = torch.stack([torch.zeros_like(along), along], dim=-1).reshape(1, -1, 1, 2)
            p = F.grid_sample(self.planes[i], coords, mode="bilinear", align_corners=True)
            q = F.grid_sample(self.lines[i], line_coords, mode="bilinear", align_corners=True)
            out.append((p * q).reshape(self.ranks[i], -1))
        return out

    def summed(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 3) -> (P,): the sum of all components (a scalar field, e.g. density)."""
        return sum(prod.sum(0) for prod in self.products(x))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 3) -> (P, Σ r_i): every component separately (input of a linear basis)."""
        return torch.cat(self.products(x), dim=0).T

    @torch.no_grad()
    def resample(self, resolution: list[int], lo: list[int] | None = None,
                 hi: list[int] | None = None) -> None:
        """Crop to grid points ``lo[k]:hi[k]`` per axis (optional), then interpolate to
        ``resolution``. The factors become new Parameters (a leaf whose shape changed in place
        would clash with autograd's cached metadata); see :meth:`TensoRF.after_step`."""
        for i, (a, b) in enumerate(PLANE_AXES):
            line = LINE_AXES[i]
            plane, vec = self.planes[i].data, self.lines[i].data
            if lo is not None:
                plane = plane[:, :, lo[b]:hi[b], lo[a]:hi[a]]
                vec = vec[:, :, lo[line]:hi[line], :]
            plane = F.interpolate(plane, size=(resolution[b], resolution[a]), mode="bilinear",
                                  align_corners=True)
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
        return (torch.einsum("ryx,rz->zyx", p0, l0) + torch.einsum("rzx,ry->zyx", p1, l1)
                + torch.einsum("rzy,rx->zyx", p2, l2))

    def l1(self) -> torch.Tensor:
        """Mean absolute value of the factors (TensoRF's sparsity prior on density)."""
        return sum(p.abs().mean() + q.abs().mean() for p, q in zip(self.planes, self.lines))


class AppearanceMLP(nn.Module):
    """Colour from appearance features and view direction (TensoRF's "MLP_Fea" decoder).

    c = sigmoid(MLP([f, γ(f), d, γ(d)])), two hidden ReLU layers of ``width``.
    """

    def __init__(self, feat_dim: int, feat_pe: int, view_pe: int, width: int):
        super().__init__()
        self.feat_pe, self.view_pe = feat_pe, view_pe
        in_dim = encoded_size(feat_dim, feat_pe) + encoded_size(3, view_pe)
        self.net = nn.Sequential(nn.Linear(in_dim, width), nn.ReLU(inplace=True),
                                 nn.Linear(width, width), nn.ReLU(inplace=True),
                                 nn.Linear(width, 3))
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feat: torch.Tensor, viewdir: torch.Tensor) -> torch.Tensor:
        """(P, feat_dim) features and (P, 3) unit directions -> (P, 3) colours in [0, 1]."""
        x = torch.cat([positional_encoding(feat, self.feat_pe), positional_encoding(viewdir, self.view_pe)], -1)
        return torch.sigmoid(self.net(x))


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
    return torch.stack([torch.full_like(x, c0), -c1 * y, c1 * z, -c1 * x, c2 * x * y, -c2 * y * z,
                        c3 * (2 * z * z - x * x - y * y), -c2 * x * z, c4 * (x * x - y * y)], dim=-1)


class AppearanceSH(nn.Module):
    """Colour from 27 features read as 9 SH coefficients per channel (TensoRF's "SH" decoder,
    no network): c = sigmoid(Σ_m k_{c,m} Y_m(d))."""

    def forward(self, feat: torch.Tensor, viewdir: torch.Tensor) -> torch.Tensor:
        """(P, 27) features and (P, 3) unit directions -> (P, 3) colours in [0, 1]."""
        coeffs = feat.reshape(-1, 3, 9)
        return torch.sigmoid(torch.einsum("pcm,pm->pc", coeffs, sh_basis(viewdir)))


class TensoRF(RadianceModel):
    """The fast model (``model: tensorf``). All constructor arguments are plain values, and
    the ones that change during training (``aabb``, ``resolution``, ``mask_*``) describe the
    current state, so ``cls(**spec())`` rebuilds a grown model for ``load_state_dict``.

    Args:
        aabb: [[x, y, z] min, [x, y, z] max] of the current (possibly shrunk) scene box.
        resolution: current grid points per axis.
        mask_aabb, mask_resolution: box and size of the occupancy buffer; [1, 1, 1] means no
            mask yet (all space occupied).
        final_voxels, upsample_steps, mask_steps, shrink: the training schedule (see config).
        The rest are the hyper-parameters of ``workflow/config.yaml``'s ``tensorf`` section.
    """

    name = "tensorf"

    def __init__(self, aabb: list, resolution: list[int], *, mask_aabb: list | None = None,
                 mask_resolution: list[int] | None = None, density_rank: int = 16,
                 app_rank: int = 48, app_dim: int = 27, feat_pe: int = 2, view_pe: int = 2,
                 mlp_width: int = 128, decoder: str = "mlp", density_shift: float = -10.0, density_scale: float = 25.0,
                 step_ratio: float = 0.5, early_stop: float = 1e-3, weight_threshold: float = 1e-4,
                 mask_threshold: float = 1e-4, init_voxels: int = 128 ** 3,
                 final_voxels: int = 200 ** 3, upsample_steps: list[int] | None = None,
                 mask_steps: list[int] | None = None, shrink: bool = True,
                 grid_lr: float = 0.02, network_lr: float = 1e-3, l1_weight: float = 8e-5,
                 l1_weight_masked: float = 4e-5, march_block: int = 128):
        super().__init__()
        mask_resolution = list(mask_resolution or [1, 1, 1])
        mask_aabb = mask_aabb or aabb
        self._spec = dict(
            aabb=[[float(v) for v in row] for row in aabb], resolution=[int(v) for v in resolution],
            mask_aabb=[[float(v) for v in row] for row in mask_aabb], mask_resolution=mask_resolution,
            density_rank=density_rank, app_rank=app_rank, app_dim=app_dim, feat_pe=feat_pe,
            view_pe=view_pe, mlp_width=mlp_width, decoder=decoder, density_shift=density_shift,
            density_scale=density_scale, step_ratio=step_ratio, early_stop=early_stop,
            weight_threshold=weight_threshold, mask_threshold=mask_threshold,
            init_voxels=init_voxels, final_voxels=final_voxels,
            upsample_steps=list(upsample_steps or []), mask_steps=list(mask_steps or []),
            shrink=shrink, grid_lr=grid_lr, network_lr=network_lr, l1_weight=l1_weight,
            l1_weight_masked=l1_weight_masked, march_block=march_block)
        self.density = VMGrid([density_rank] * 3, resolution)
        self.appearance = VMGrid([app_rank] * 3, resolution)
        self.basis = nn.Linear(3 * app_rank, app_dim, bias=False)
        if decoder == "sh":
            if app_dim != 27:
                raise ValueError(f"decoder 'sh' reads 27 features (3 colours × 9 SH coefficients), not app_dim {app_dim}")
            self.decoder = AppearanceSH()
        else:
            self.decoder = AppearanceMLP(app_dim, feat_pe, view_pe, mlp_width)
        self.register_buffer("aabb", torch.tensor(self._spec["aabb"]), persistent=False)
        self.register_buffer("mask_aabb", torch.tensor(self._spec["mask_aabb"]), persistent=False)
        self.register_buffer("occupancy", torch.ones(mask_resolution, dtype=torch.bool))

    # --- construction and checkpoints ------------------------------------------------------
    @classmethod
    def from_settings(cls, settings: dict, aabb: torch.Tensor) -> "TensoRF":
        cfg = dict(settings["tensorf"])
        box = aabb.reshape(2, 3).float()
        return cls(aabb=box.tolist(), resolution=resolution_for(cfg["init_voxels"], box), **cfg)

    def spec(self) -> dict:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in self._spec.items()}

    def param_groups(self, lr: float) -> list[dict]:
        """Grids at ``grid_lr``, basis and MLP at ``network_lr``: the trainer's schedule multiplies
        each group's ``lr_scale`` by its decaying rate, so express both relative to ``lr``."""
        grids = self.grid_parameters()
        nets = list(self.basis.parameters()) + list(self.decoder.parameters())
        return [{"params": grids, "lr": self._spec["grid_lr"], "lr_scale": self._spec["grid_lr"] / lr},
                {"params": nets, "lr": self._spec["network_lr"], "lr_scale": self._spec["network_lr"] / lr}]

    def sampling(self, num_samples: int) -> dict:
        """Steps of a fixed length through the occupied grid, not ``num_samples`` per ray."""
        return {"samples_per_ray": None, "step_size": self.step_size(),
                "grid_resolution": list(self._spec["resolution"]), "early_stop": self._spec["early_stop"]}

    @property
    def has_mask(self) -> bool:
        return self.occupancy.numel() > 1

    # --- geometry ----------------------------------------------------------------------------
    def step_size(self) -> float:
        """World distance between samples: ``step_ratio`` × mean voxel side of the current grid."""
        size = self.aabb[1] - self.aabb[0]
        units = size / (torch.tensor(self._spec["resolution"], device=size.device) - 1)
        return float(units.mean()) * self._spec["step_ratio"]

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """World points (P, 3) -> grid coordinates in [−1, 1] (outside the box: beyond)."""
        return (x - self.aabb[0]) * (2.0 / (self.aabb[1] - self.aabb[0])) - 1.0

    def mask_frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, scale): world point x lies at mask grid coordinates (x − lo) · scale (3,)."""
        top = torch.tensor(self.occupancy.shape, device=self.mask_aabb.device, dtype=torch.float32) - 1
        return self.mask_aabb[0], top / (self.mask_aabb[1] - self.mask_aabb[0])

    def padded_mask(self, dilate: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """The occupancy (dilated by ``dilate`` points, Chebyshev) with one empty point of
        padding on every side, flattened, and its strides (3,): a point a rounding error
        outside the mask reads "empty", unclamped. Cached until the mask changes."""
        key = (self.occupancy.data_ptr(), self.occupancy._version, self.occupancy.shape, dilate)
        cache = getattr(self, "_padded", {})
        if key not in cache:
            occ = dilate_mask(self.occupancy, dilate) if dilate else self.occupancy
            padded = F.pad(occ, (1, 1, 1, 1, 1, 1))
            n = padded.shape
            strides = torch.tensor([n[1] * n[2], n[2], 1], dtype=torch.float64 if padded.numel() >= (1 << 24)
                                   else torch.float32, device=padded.device)
            cache = {k: v for k, v in cache.items() if k[:3] == key[:3]}  # drop stale masks
            cache[key] = (padded.reshape(-1), strides)
            self._padded = cache
        return cache[key]

    def lookup(self, g: torch.Tensor, clamp: bool = True, dilate: int = 0) -> torch.Tensor:
        """(..., 3) mask grid coordinates -> (...) bool occupancy of the nearest mask point
        (the mask is defined at grid points, align_corners style). ``clamp``: points outside
        read the nearest edge; without, they must lie within one point of the mask."""
        flat_mask, strides = self.padded_mask(dilate)
        if clamp:
            top = torch.tensor(self.occupancy.shape, device=g.device, dtype=g.dtype) - 1
            g = torch.minimum(g.clamp(min=0.0), top)
        # +1: the padding. A float flat index is exact below 2^24 points (else float64 strides).
        flat = torch.matmul((g + 1.0).round_().to(strides.dtype), strides)
        return flat_mask[flat.long()]

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) world points inside the box -> (...) bool: in an occupied mask cell."""
        if not self.has_mask:
            return torch.ones(x.shape[:-1], dtype=torch.bool, device=x.device)
        lo, scale = self.mask_frame()
        return self.lookup((x - lo) * scale)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 3) world points -> (P,) density per world unit: softplus(f + shift) · scale."""
        return self.sigma_norm(self.normalize(x))

    def sigma_norm(self, xn: torch.Tensor) -> torch.Tensor:
        """:meth:`sigma` of points already in grid coordinates ([−1, 1] over the box)."""
        if not self.training and not torch.is_grad_enabled():
            # Rendering a fixed model: one trilinear read of the summed density volume instead
            # of six factor reads (same values; ~6x less work per sample, measured).
            vol = self.density_volume()
            f = F.grid_sample(vol, xn.reshape(1, -1, 1, 1, 3), mode="bilinear", align_corners=True).reshape(-1)
        else:
            f = self.density.summed(xn)
        return F.softplus(f + self._spec["density_shift"]) * self._spec["density_scale"]

    def density_volume(self) -> torch.Tensor:
        """(1, 1, Z, Y, X) summed density features at the grid points, cached until the density
        factors change (they change every training step: only used in eval mode)."""
        key = tuple((p.data_ptr(), p._version) for p in self.density.parameters())
        cache = getattr(self, "_volume", None)
        if cache is None or cache[0] != key:
            cache = (key, self.density.dense()[None, None].contiguous())
            self._volume = cache
        return cache[1]

    def rgb(self, x: torch.Tensor, viewdir: torch.Tensor) -> torch.Tensor:
        """(P, 3) world points and unit view directions -> (P, 3) colours."""
        return self.rgb_norm(self.normalize(x), viewdir)

    def rgb_norm(self, xn: torch.Tensor, viewdir: torch.Tensor) -> torch.Tensor:
        """:meth:`rgb` of points already in grid coordinates."""
        return self.decoder(self.basis(self.appearance.features(xn)), viewdir)

    def keep_rays(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """(R,) bool: rays that cross the current box; the others render the background only
        and give no gradient, so the trainer need not draw them."""
        t_in, t_out = ray_box(origins, dirs, self.aabb)
        return t_out > torch.clamp(t_in, min=0.0)

    # --- rendering ---------------------------------------------------------------------------
    @torch.no_grad()
    def march(self, origins, dirs, t0, t1, step_t, offset, rays_norm=None):
        """Gradient-free pass: which samples can contribute to each ray.

        Samples sit at t_k = t0 + (k + offset)·step_t, k = 0, 1, …, while t_k < t1. A sample is
        kept if it lies in occupied space and the transmittance in front of it exceeds
        ``early_stop``; rays are processed ``march_block`` samples at a time and retired once
        their transmittance (T_start of the next block = T_start · exp(−Σ σδ)) is below it.

        Args:
            origins, dirs: (R, 3); t0, t1, step_t, offset: (R,).
            rays_norm: (R, 6) origins and directions in grid coordinates (computed if None).

        Returns:
            ray (P,), k (P,) and sigma (P,) of the kept samples, sorted by ray then k.
        """
        device, R = origins.device, origins.shape[0]
        eps, block = self._spec["early_stop"], self._spec["march_block"]
        step_world = self.step_size()
        n_steps = torch.ceil((t1 - t0) / step_t).clamp(min=0)
        # Per-ray state in one (R, 11) table, gathered once per segment for the live rays:
        # t0 + offset·step, step, t1, steps, transmittance, origin and direction in mask units.
        if self.has_mask:
            lo, scale = self.mask_frame()
            o_grid, d_grid = (origins - lo) * scale, dirs * scale  # samples lie inside the mask's box
        else:
            o_grid = d_grid = torch.zeros_like(origins)
        first = torch.zeros_like(n_steps)
        if self.has_mask:
            first, n_steps = self.skip_empty(o_grid, d_grid, t0, t1, step_t, offset, n_steps)
        # March k = first + j, j = 0, 1, …: count j, the samples left after the empty prefix.
        n_left = (n_steps - first).clamp(min=0)
        total = int(n_left.max()) if n_left.numel() else 0
        alive = torch.nonzero(n_left > 0).squeeze(1)
        state = torch.cat([(t0 + (first + offset) * step_t)[:, None], step_t[:, None], t1[:, None],
                           n_left[:, None], torch.ones(R, 1, device=device), o_grid, d_grid], dim=1)
        if rays_norm is None:
            rays_norm = self.rays_in_grid(origins, dirs)
        # Results go into dense (R, total) arrays, so that nonzero() returns them sorted.
        keep_all = torch.zeros(R, total, dtype=torch.bool, device=device)
        sigma_all = torch.zeros(R, total, device=device)
        for start in range(0, total, block):
            if alive.numel() == 0:
                break
            stop = min(start + block, total)
            live = state[alive]  # (A, 11)
            k = torch.arange(start, stop, device=device, dtype=t0.dtype)
            t = torch.addcmul(live[:, :1], k, live[:, 1:2])  # (A, K)
            valid = t < live[:, 2:3]
            if self.has_mask:
                # Clipped at t1 (the box's exit, inside the mask's box): no lookup falls outside.
                t_in_box = torch.minimum(t, live[:, 2:3])
                g = torch.addcmul(live[:, None, 5:8], t_in_box[..., None], live[:, None, 8:11])
                valid &= self.lookup(g, clamp=False)
            r_idx, k_idx = torch.nonzero(valid, as_tuple=True)
            sigma = torch.zeros(t.shape, device=device)
            if r_idx.numel():
                ray = rays_norm[alive[r_idx]]
                sigma[r_idx, k_idx] = self.sigma_norm(torch.addcmul(ray[:, :3], t[r_idx, k_idx, None], ray[:, 3:]))
            deltas = torch.full_like(sigma, step_world)
            t_start = live[:, 4:5]
            keep_all[alive, start:stop] = valid & (t_start * transmittance(sigma, deltas) > eps)
            sigma_all[alive, start:stop] = sigma
            t_end = t_start[:, 0] * torch.exp(-(sigma * deltas).sum(-1))
            state[alive, 4] = t_end
            alive = alive[(t_end > eps) & (live[:, 3] > stop)]
        ray, j = torch.nonzero(keep_all, as_tuple=True)
        return ray, first.long()[ray] + j, sigma_all[ray, j]

    @torch.no_grad()
    def skip_empty(self, o_grid, d_grid, t0, t1, step_t, offset, n_steps):
        """Empty-space skipping: the first and last fine sample worth marching, per ray.

        Coarse samples every c = SKIP mask points along the ray read the mask dilated by c: an
        occupied fine sample lies within c/2 (+1 for rounding) ≤ c points of its nearest coarse
        sample, so every one is seen, and the march can start one coarse step before the first
        occupied coarse sample and stop one after the last.

        Args:
            o_grid, d_grid: (R, 3) rays in mask units; t0, t1, step_t, offset, n_steps: (R,).

        Returns:
            first (R,): index k of the first fine sample to march; n_steps (R,): one past the
            last (0 for a ray that meets nothing).
        """
        some = torch.nonzero(n_steps > 0).squeeze(1)  # rays that cross the box at all
        first = torch.zeros_like(n_steps)
        n_out = torch.zeros_like(n_steps)
        o_grid, d_grid, t0, t1, step_t, offset = (v[some] for v in (o_grid, d_grid, t0, t1, step_t, offset))
        n_steps = n_steps[some]
        dt = SKIP / d_grid.norm(dim=-1).clamp(min=1e-9)  # (R,) coarse spacing in t
        n_coarse = int(torch.ceil(((t1 - t0) / dt).clamp(min=0)).max()) + 1 if t0.numel() else 1
        j = torch.arange(n_coarse, device=t0.device, dtype=t0.dtype)
        tc = torch.minimum(torch.addcmul(t0[:, None], j, dt[:, None]), t1[:, None])  # (R, C)
        g = torch.addcmul(o_grid[:, None], tc[..., None], d_grid[:, None])
        occ = self.lookup(g, clamp=False, dilate=SKIP)
        hit = occ.any(dim=1)
        j_first = torch.argmax(occ.to(torch.uint8), dim=1).to(t0.dtype)
        j_last = (n_coarse - 1) - torch.argmax(occ.flip(1).to(torch.uint8), dim=1).to(t0.dtype)
        t_from = t0 + (j_first - 1.0) * dt
        t_to = t0 + (j_last + 1.0) * dt
        last = torch.ceil((t_to - t0) / step_t - offset) + 1
        n_steps = torch.where(hit, torch.minimum(n_steps, last), torch.zeros_like(n_steps))
        first[some] = torch.minimum(torch.floor((t_from - t0) / step_t - offset).clamp(min=0), n_steps)
        n_out[some] = n_steps
        return first, n_out

    def rays_in_grid(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """(R, 3) world rays -> (R, 6) origins and directions in grid coordinates, where a
        sample o + t·d of the world lies at o' + t·d' ([−1, 1] over the box)."""
        return torch.cat([self.normalize(origins), dirs * (2.0 / (self.aabb[1] - self.aabb[0]))], dim=1)

    def forward(self, origins, dirs, near, far, *, num_samples=None, perturb=False, background=None):
        """Render rays (see :class:`RadianceModel`); ``num_samples`` is unused (step-based).

        Returns the usual ``rgb`` (R, 3), ``depth`` (R,), ``acc`` (R,). Sets ``last_counts``:
        (density samples, coloured samples, rays) of this batch, for logs.
        """
        R, device = origins.shape[0], origins.device
        t_in, t_out = ray_box(origins, dirs, self.aabb)
        t0, t1 = torch.maximum(t_in, near), torch.minimum(t_out, far)
        norm = dirs.norm(dim=-1)
        step_world = self.step_size()
        step_t = step_world / norm
        offset = torch.rand(R, device=device) if perturb else torch.full((R,), 0.5, device=device)
        rays_norm = self.rays_in_grid(origins, dirs)
        ray, k, sigma_nograd = self.march(origins, dirs, t0, t1, step_t, offset, rays_norm)

        col, M = packed_to_padded(ray, R)
        M = max(M, 1)
        t = t0[ray] + (k + offset[ray]) * step_t[ray]
        r = rays_norm[ray]
        xn = torch.addcmul(r[:, :3], t[:, None], r[:, 3:])  # samples in grid coordinates
        sigma = self.sigma_norm(xn) if torch.is_grad_enabled() else sigma_nograd

        # Padded (R, M) layout for the shared compositing functions: a padding slot has σ = 0,
        # so it neither absorbs nor shows colour; each kept sample stands for one step of length δ.
        sigma_pad = torch.zeros(R, M, device=device).index_put((ray, col), sigma)
        deltas = torch.full((R, M), step_world, device=device)
        t_pad = torch.zeros(R, M, device=device).index_put((ray, col), t)
        weights = compositing_weights(sigma_pad, deltas)

        # Colour only where the weight can be seen; elsewhere it would be multiplied by ~0.
        show = weights.detach()[ray, col] > self._spec["weight_threshold"]
        rgb = torch.zeros(R, M, 3, device=device)
        if show.any():
            shown = ray[show]
            viewdir = dirs[shown] / norm[shown, None]
            rgb = rgb.index_put((shown, col[show]), self.rgb_norm(xn[show], viewdir))
        out = composite(weights, rgb, t_pad, background)
        # Work done for this batch, for logs and benchmarks (not part of the model's state).
        self.last_counts = (int(ray.shape[0]), int(show.sum()), R)
        return out

    # --- training ----------------------------------------------------------------------------
    def loss(self, out: dict[str, torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """MSE + λ · L1(density factors); λ drops to ``l1_weight_masked`` once a mask exists."""
        mse = torch.mean((out["rgb"] - target) ** 2)
        weight = self._spec["l1_weight_masked"] if self.has_mask else self._spec["l1_weight"]
        return mse + weight * self.density.l1() if weight > 0 else mse

    def after_step(self, step: int, optimizer: torch.optim.Optimizer) -> bool:
        """Grow the grids and rebuild the mask on schedule (``step`` is 0-based: step + 1 done).

        Returns True when the box changed, so the trainer re-filters its rays (``keep_rays``).
        """
        done = step + 1
        changed = False
        old = self.grid_parameters()
        if done in self._spec["mask_steps"]:
            changed = self.update_mask(shrink=self._spec["shrink"])
        if done in self._spec["upsample_steps"]:
            i = self._spec["upsample_steps"].index(done)
            n = len(self._spec["upsample_steps"])
            voxels = self._spec["init_voxels"] * (self._spec["final_voxels"] / self._spec["init_voxels"]) ** ((i + 1) / n)
            self.regrid(resolution_for(int(voxels), self.aabb))
        new = self.grid_parameters()
        if any(a is not b for a, b in zip(old, new)):
            # The grids are new tensors: point the optimizer at them, with fresh Adam moments
            # (the old ones no longer match their shapes; TensoRF restarts them too).
            swap = {id(a): b for a, b in zip(old, new)}
            for group in optimizer.param_groups:
                group["params"] = [swap.get(id(q), q) for q in group["params"]]
            for q in old:
                optimizer.state.pop(q, None)
        return changed

    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.density.parameters()) + list(self.appearance.parameters())

    @torch.no_grad()
    def regrid(self, resolution: list[int], lo: list[int] | None = None, hi: list[int] | None = None) -> None:
        """Resample both grids to ``resolution`` (optionally after cropping to points lo:hi)."""
        self.density.resample(resolution, lo, hi)
        self.appearance.resample(resolution, lo, hi)
        self._spec["resolution"] = [int(v) for v in resolution]

    @torch.no_grad()
    def update_mask(self, shrink: bool = False, chunk: int = 1 << 18) -> bool:
        """Rebuild the occupancy buffer at the grid points of the current box.

        A point is occupied if α = 1 − exp(−σ · step) > min(``mask_threshold``, mean α) (the
        mean caps the threshold while the field is still faint, as in nerfacc's occupancy grid),
        or if any of its 26 neighbours is (a 3×3×3 dilation, so trilinear support near a surface
        is never cut). With ``shrink``, the box (and the grids, cropped at grid points) shrinks to
        the occupied points' bounding box. Returns True if the box changed.
        """
        device = self.aabb.device
        res = self._spec["resolution"]
        lo, hi = self.aabb[0], self.aabb[1]
        axes = [torch.linspace(float(lo[d]), float(hi[d]), res[d], device=device) for d in range(3)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        step = self.step_size()
        alpha = torch.cat([1.0 - torch.exp(-self.sigma(grid[i:i + chunk]) * step)
                           for i in range(0, grid.shape[0], chunk)]).reshape(res)
        occ = alpha > min(self._spec["mask_threshold"], float(alpha.mean()))
        occ = dilate_mask(occ, 1)
        if not occ.any():
            return False  # nothing learnt yet: keep the old mask rather than empty the scene
        self.occupancy = occ
        self.mask_aabb = self.aabb.clone()
        self._spec["mask_aabb"] = self.aabb.tolist()
        self._spec["mask_resolution"] = list(occ.shape)
        if not shrink:
            return False
        idx = torch.nonzero(occ)
        first = idx.amin(0).tolist()
        last = idx.amax(0).tolist()
        if first == [0, 0, 0] and last == [r - 1 for r in res]:
            return False
        units = (hi - lo) / (torch.tensor(res, device=device) - 1)
        new_lo = lo + torch.tensor(first, device=device) * units
        new_hi = lo + torch.tensor(last, device=device) * units
        # Crop at grid points (values unchanged), keeping the same voxel size.
        new_res = [b - a + 1 for a, b in zip(first, last)]
        self.regrid(new_res, first, [b + 1 for b in last])
        self.aabb = torch.stack([new_lo, new_hi])
        self._spec["aabb"] = self.aabb.tolist()
        return True
