"""The classic NeRF of the seed, and its extras as switches of the same model.

* position only (the seed): 8 ReLU layers on γ(x), one head for density and colour;
* ``view_dependence``: the colour branch also takes γ(d), the encoded viewing direction;
* ``fine_samples > 0``: hierarchical sampling with a coarse and a fine network, the fine
  samples drawn by inverse-CDF sampling of the coarse weights, both losses trained;
* ``activation: siren | garf``: periodic (Sitzmann et al. 2020) or Gaussian (Chng et al. 2022)
  activations on raw coordinates, without positional encoding;
* ``occupancy``: instead of ``num_samples`` stratified samples from near to far, even steps
  through the scene box, with empty space skipped by an occupancy mask and each ray stopped
  once it is opaque (:class:`pipeline.occupancy.OccupancyGrid`, as TensoRF does): the MLP
  runs with gradients only on the samples that can matter.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from pipeline import PipelineError
from pipeline.config import model_settings
from pipeline.contraction import even_steps
from pipeline.encoding import encoded_size, positional_encoding
from pipeline.fields.mlp import MLPField
from pipeline.models.base import RadianceModel
from pipeline.occupancy import OccupancyGrid, padded_samples, ray_box
from pipeline.render import composite_packed, packed_compositing_weights, render_samples
from pipeline.sampling import sample_pdf, stratified_samples

# Samples per ray and block of the gradient-free march: a ray that turns opaque wastes at most
# this many density evaluations past its stop (they cost an MLP forward each, not a grid read).
MARCH_BLOCK = 16


class Nerf(RadianceModel):
    """Stratified samples along each ray, queried in :class:`MLPField`, composited; with
    ``fine_samples`` a second, fine network renders at coarse + importance samples; with
    ``occupancy`` the samples are even steps through ``occupancy_aabb`` that an occupancy
    mask (the buffer ``estimator.occupancy``, rebuilt on schedule) and early stopping keep.

    Args (the occupancy ones; the rest are workflow/config.yaml's ``nerf`` section):
        occupancy_aabb: [[x, y, z] min, [x, y, z] max] box the rays are clipped to and the mask
            covers (from_settings: the scene box when the config says null).
        occupancy_resolution: mask points per axis; occupancy_step: march step as a fraction of
            the box diagonal; occupancy_steps, occupancy_every: the mask's update schedule;
            occupancy_threshold: α over one step above which a mask point is occupied;
            occupancy_early_stop: a ray stops once its transmittance is below this.
    """

    name = "nerf"
    # Checkpoints from before occupancy existed: stratified sampling (the other values unused).
    legacy_spec = {
        "occupancy": False,
        "occupancy_aabb": None,
        "occupancy_resolution": 64,
        "occupancy_step": 0.01,
        "occupancy_steps": [],
        "occupancy_every": 0,
        "occupancy_threshold": 0.01,
        "occupancy_early_stop": 1e-3,
    }
    uses_scene = True  # from_settings refuses occupancy on an unbounded scene

    def __init__(
        self,
        *,
        depth: int,
        width: int,
        skip: int,
        pe_freqs: int,
        include_input: bool,
        view_dependence: bool,
        dir_freqs: int,
        fine_samples: int,
        activation: str,
        siren_w0: float,
        garf_sigma: float,
        occupancy: bool,
        occupancy_aabb: list | None,
        occupancy_resolution: int,
        occupancy_step: float,
        occupancy_steps: list[int],
        occupancy_every: int,
        occupancy_threshold: float,
        occupancy_early_stop: float,
        input_scale: float = 1.0,
    ):
        # Hyper-parameters without defaults: workflow/config.yaml is their one source
        # (input_scale is derived from the scene box by from_settings).
        super().__init__()
        if occupancy and fine_samples > 0:
            raise ValueError(
                "nerf.occupancy and nerf.fine_samples > 0 do not combine (the occupancy march already puts "
                "the samples where the density is); set nerf.fine_samples: 0 or nerf.occupancy: false"
            )
        if occupancy and occupancy_aabb is None:
            raise ValueError("nerf.occupancy needs a box: pass occupancy_aabb (from_settings uses the scene box)")
        self._spec = dict(
            depth=depth,
            width=width,
            skip=skip,
            pe_freqs=pe_freqs,
            include_input=include_input,
            view_dependence=view_dependence,
            dir_freqs=dir_freqs,
            fine_samples=fine_samples,
            activation=activation,
            siren_w0=siren_w0,
            garf_sigma=garf_sigma,
            occupancy=bool(occupancy),
            occupancy_aabb=None if occupancy_aabb is None else [[float(v) for v in row] for row in occupancy_aabb],
            occupancy_resolution=int(occupancy_resolution),
            occupancy_step=float(occupancy_step),
            occupancy_steps=[int(v) for v in occupancy_steps or []],
            occupancy_every=int(occupancy_every),
            occupancy_threshold=float(occupancy_threshold),
            occupancy_early_stop=float(occupancy_early_stop),
            input_scale=input_scale,
        )
        in_dim = encoded_size(3, pe_freqs, include_input)
        dir_dim = encoded_size(3, dir_freqs, True) if view_dependence else 0

        def make() -> MLPField:
            return MLPField(
                in_dim, depth, width, skip, dir_dim=dir_dim, activation=activation, w0=siren_w0, garf_sigma=garf_sigma
            )

        self.field = make()
        self.fine = make() if fine_samples > 0 else None
        # Only with occupancy: a model without it keeps the seed's state_dict (old checkpoints load).
        self.estimator = None
        if occupancy:
            s = self._spec
            self.estimator = OccupancyGrid(
                s["occupancy_aabb"],
                [s["occupancy_resolution"]] * 3,  # all occupied until the first update
                steps=s["occupancy_steps"],
                every=s["occupancy_every"],
            )

    @classmethod
    def from_settings(cls, settings: dict, aabb: torch.Tensor, scene=None) -> "Nerf":
        kwargs = model_settings(settings)
        if kwargs.get("activation", "relu") != "relu":
            # Periodic/Gaussian activations see raw coordinates: bring the scene box to [−1, 1].
            kwargs["input_scale"] = 1.0 / float(aabb.abs().max())
        if kwargs.get("occupancy"):
            if getattr(scene, "unbounded", False):
                raise PipelineError(
                    "train",
                    "nerf.occupancy is for bounded scenes (RGBA datasets such as Lego): rays are clipped to the "
                    "scene box, and this capture shows background beyond it. Set nerf.occupancy: false, or use "
                    "model: tensorf, which contracts unbounded space.",
                )
            if kwargs.get("occupancy_aabb") is None:
                kwargs["occupancy_aabb"] = aabb.reshape(2, 3).tolist()
        try:
            return cls(**kwargs)
        except ValueError as exc:  # a combination of settings the model refuses: one line, no traceback
            raise PipelineError("train", str(exc)) from None

    def spec(self) -> dict:
        return copy.deepcopy(self._spec)  # a copy: the caller may change the box's rows

    def sampling(self, num_samples: int) -> dict:
        if self.estimator is not None:
            return {
                "samples_per_ray": None,
                "step_size": self.step_size(),
                "occupancy_resolution": self._spec["occupancy_resolution"],
                "early_stop": self._spec["occupancy_early_stop"],
            }
        fine = self._spec["fine_samples"]
        return {"samples_per_ray": num_samples + fine, "coarse_samples": num_samples, "fine_samples": fine}

    def query(
        self, points: torch.Tensor, dirs: torch.Tensor | None = None, field: MLPField | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) world points [and (..., 3) view directions] -> density (...), colour (..., 3)."""
        s = self._spec
        field = field or self.field
        x = positional_encoding(points.reshape(-1, 3) * s["input_scale"], s["pe_freqs"], s["include_input"])
        d = None
        if s["view_dependence"]:
            if dirs is None:
                raise ValueError("a view-dependent model needs directions")
            unit = nn.functional.normalize(dirs.reshape(-1, 3), dim=-1)
            d = positional_encoding(unit, s["dir_freqs"], True)
        sigma, rgb = field(x, d)
        return sigma.reshape(points.shape[:-1]), rgb.reshape(*points.shape[:-1], 3)

    def density_at(self, points: torch.Tensor) -> torch.Tensor:
        # Density comes from the position branch alone; any direction serves the colour branch.
        return self.query(points, points.new_tensor([0.0, 0.0, -1.0]).expand_as(points))[0]

    def colour_at(self, points: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return self.query(points, dirs)[1]

    def _render(self, field, origins, dirs, t, far, background):
        points = origins[:, None, :] + t[..., None] * dirs[:, None, :]  # (R, N, 3)
        view = dirs[:, None, :].expand_as(points)
        sigma, rgb = self.query(points, view, field)
        return render_samples(sigma, rgb, t, dirs, far, background)

    def forward(self, origins, dirs, near, far, *, num_samples, perturb, background):
        if self.estimator is not None:
            return self._render_occupancy(origins, dirs, near, far, perturb, background)
        t = stratified_samples(near, far, num_samples, perturb)  # (R, N)
        coarse = self._render(self.field, origins, dirs, t, far, background)
        if self.fine is None:
            return coarse
        # Fine samples where the coarse pass put its weight (bins between sample midpoints).
        mids = 0.5 * (t[:, 1:] + t[:, :-1])
        t_fine = sample_pdf(mids, coarse["weights"][:, 1:-1].detach(), self._spec["fine_samples"], perturb)
        t_all = torch.sort(torch.cat([t, t_fine], dim=-1), dim=-1).values
        fine = self._render(self.fine, origins, dirs, t_all, far, background)
        fine["rgb_coarse"] = coarse["rgb"]
        return fine

    # --- occupancy ---------------------------------------------------------------------------
    def step_size(self) -> float:
        """World distance between the occupancy march's samples: ``occupancy_step`` × box diagonal."""
        box = self.estimator.box
        return float((box[1] - box[0]).norm()) * self._spec["occupancy_step"]

    @torch.no_grad()
    def march(self, origins, dirs, near, far, offset):
        """The gradient-free pass: even steps from max(near, box entry) to min(far, box exit),
        samples at ``offset`` (R,) within their bins, kept where the mask is occupied and the
        ray not yet opaque. Returns packed :class:`pipeline.occupancy.Samples`."""
        step_world = self.step_size()
        t_in, t_out = ray_box(origins, dirs, self.estimator.box)
        t0, t_end = torch.maximum(t_in, near), torch.minimum(t_out, far)
        # t is depth along unit-depth directions: a world step is step_world / |d| in t.
        steps = even_steps(t0, t_end, step_world / dirs.norm(dim=-1))

        def sigma_fn(ray, t):
            return self.density_at(torch.addcmul(origins.index_select(0, ray), t[:, None], dirs.index_select(0, ray)))

        return self.estimator.sampling(
            origins,
            dirs,
            steps,
            offset,
            sigma_fn,
            step_world=step_world,
            t_end=t_end,
            early_stop_eps=self._spec["occupancy_early_stop"],
            block=MARCH_BLOCK,
        )

    def _render_occupancy(self, origins, dirs, near, far, perturb, background):
        """Render rays (R, 3) with the occupancy march; the output's ``counts`` are (samples,
        samples, R): every marched sample gets a colour."""
        R, device = origins.shape[0], origins.device
        offset = torch.rand(R, device=device) if perturb else torch.full((R,), 0.5, device=device)
        s = self.march(origins, dirs, near, far, offset)
        # The field with gradients on the kept samples only (P of them); with none the call still
        # links the output to the weights, so backward() works on a batch that kept nothing.
        sample_dirs = dirs.index_select(0, s.ray)
        sigma, rgb = self.query(torch.addcmul(origins.index_select(0, s.ray), s.t[:, None], sample_dirs), sample_dirs)
        # Each kept sample stands for one step (σ per world unit, δ in world units).
        weights = packed_compositing_weights(sigma, torch.full_like(sigma, self.step_size()), s.ray)
        out = composite_packed(weights, s.t, s.ray, R, rgb, background=background)
        if torch.is_grad_enabled():  # for the losses on a ray's samples (train.sparse_depth_loss)
            out["weights"], out["t"] = padded_samples(s.ray, R, weights, s.t)
        out["counts"] = (int(s.ray.shape[0]), int(s.ray.shape[0]), R)  # for logs and benchmarks
        return out

    @torch.no_grad()
    def update_mask(self) -> bool:
        """Rebuild the mask from α = 1 − exp(−σ · step) at its points (:meth:`OccupancyGrid.update`:
        occupied above min(``occupancy_threshold``, mean α), dilated by one point)."""
        step = self.step_size()

        def alpha(points):  # (P, 3) -> (P,)
            return 1.0 - torch.exp(-self.density_at(points) * step)

        points = self.estimator.grid_points().reshape(-1, 3)
        values = torch.cat([alpha(chunk) for chunk in points.split(1 << 16)])
        return self.estimator.update(values.reshape(self.estimator.occupancy.shape), self._spec["occupancy_threshold"])

    def after_step(self, step: int, optimizer: torch.optim.Optimizer) -> bool:
        """Rebuild the occupancy mask on schedule (``step`` 0-based); never re-filters rays."""
        if self.estimator is not None and self.estimator.due(step):
            self.update_mask()
        return False

    def loss(self, out, target):
        loss = torch.mean((out["rgb"] - target) ** 2)
        if "rgb_coarse" in out:
            loss = loss + torch.mean((out["rgb_coarse"] - target) ** 2)
        return loss
