"""A fast radiance field: TensoRF's vector–matrix factorised grids (Chen et al. 2022) with an
occupancy mask, early ray termination and coarse-to-fine growth, rendered by the shared
compositing code of :mod:`pipeline.render`.

Why this design on a CPU (measured on the 2-core machine, see the issue-4 report): the
8×256 MLP of :mod:`pipeline.models.nerf` costs ~2 s per 65,536 samples forward+backward;
one bilinear ``grid_sample`` lookup in a 16-channel plane costs ~0.01 s, and its forward
alone ~0.002 s. So the field is a sum of products of planes and lines
(:class:`pipeline.fields.vm.TensoRFField`), and this model — the sampling, rendering and
loss around it — makes the expensive backward pass run only on the samples that can matter:

1. candidate samples every ``step`` (``step_ratio`` voxels) are placed along each ray;
2. the occupancy estimator (:class:`pipeline.occupancy.OccupancyGrid`, rebuilt at
   ``mask_steps``) drops those in empty space and, in a gradient-free first pass, evaluates
   density on the survivors segment by segment, stopping each ray once its transmittance
   falls below ``early_stop``;
3. only those samples get density with gradients, and only samples whose weight exceeds
   ``weight_threshold`` get a colour (appearance grid + a small MLP).

Two kinds of scene (``unbounded``, chosen from the dataset by default):

* **bounded** (Lego, RGBA datasets): the grids span the scene box ``aabb``, which shrinks to
  the occupied region; rays are clipped to it and what they do not absorb shows the
  ``background`` colour;
* **unbounded** (captures): ``aabb`` is the inner box (the cameras and the sparse points) and
  the grids span the contracted space of :mod:`pipeline.contraction` ([−2, 2]³, the inner box
  in its middle half), so the room around the object is part of the field and no ray is
  dropped. Samples are even in t inside the inner box and even in disparity beyond, out to
  ``FAR_FACTOR`` × the box's size. What a ray has not absorbed by then lands, in training
  (``random_background``), on a random colour per ray: every pixel of a photo shows
  something, so light that passes through the whole field is an error. A render shows that
  colour's mean, 0.5 grey (black without ``random_background``). Black alone let
  it leak: the colosseum's aerial frames were fitted by a translucent fog, each ray keeping
  ~80 samples and 30 % of its light at step 700 (13 samples and none with the random colour,
  2.5× faster steps and +0.5 dB). (Measured on kitchen: with a learned constant colour there
  instead, a third of each view stayed transparent, painted by that colour where it happened
  to match the tablecloth, and held-out views lost 1 dB.) So that colours are learnt from the
  start, when every sample is faint, unbounded scenes colour samples down to a weight of
  ``FAINT_WEIGHT_THRESHOLD`` for their first ``faint_steps`` steps, then like a render. The
  occupancy mask covers the contracted cube.

Per-image appearance (``appearance_dim`` > 0): a learned code per training image (exposure,
white balance) joins the colour MLP's input, as in NeRF-W and nerfacto; a view without an
image index is rendered with the mean code or with :meth:`TensoRF.using_code`'s.

Samples per ray follow from the step (``step_ratio`` × mean voxel side of the current grid)
and the ray's length; the ``num_samples`` argument of ``forward`` is unused.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import nn
from torch.profiler import record_function  # phase labels for bench/bench_profile.py

from pipeline import PipelineError
from pipeline.config import model_settings
from pipeline.contraction import OUTER, contract, even_steps, inner_box, lin_disp_steps
from pipeline.fields.vm import TensoRFField, resolution_for
from pipeline.models.base import RadianceModel
from pipeline.occupancy import OccupancyGrid, padded_samples, ray_box
from pipeline.render import composite_packed, distortion, packed_compositing_weights

# Unbounded scenes: rays end this many inner-box half-sizes away (contracted radius 2 − ~1e-3).
FAR_FACTOR = 1e3
# The mean of the uniform random background of training: what a render shows behind its rays.
RANDOM_BACKGROUND_MEAN = 0.5
# Config values resolved from the dataset when "auto", for unbounded scenes (bounded: 0):
# appearance code size, the weights of the distortion loss (Mip-NeRF 360's value) and of the
# total variation of the grids' planes.
AUTO_APPEARANCE_DIM = 8
AUTO_DISTORTION_WEIGHT = 0.01
AUTO_TV_WEIGHT = 1.0  # TensoRF's weight for its real forward-facing scenes
# Training colours a sample above weight_threshold. A bounded scene starts on its background
# colour and needs colours only where the field is already visible; an unbounded one starts
# black everywhere and must colour its faint first samples to learn, so for its first
# faint_steps steps ("auto": AUTO_FAINT_STEPS) it colours them down to FAINT_WEIGHT_THRESHOLD.
# After that its colours come from the visible samples, as in a render: colosseum at step 750
# had 99 samples a ray above 1e-5 and 43 above 1e-3.
FAINT_WEIGHT_THRESHOLD = 1e-5
AUTO_FAINT_STEPS = 100
# A render (no gradients) colours no sample at or below this weight, whatever the training
# threshold: a colour there can move a pixel by at most its weight. Measured on kitchen (a test
# view, trained at 1e-5): 19.763 -> 19.761 dB, 59 dB from the 1e-5 render; bench/bench_render.py:
# 12.6 -> 7.8 coloured samples a pixel.
RENDER_WEIGHT_THRESHOLD = 1e-3
# With a mask, on the CPU, the march runs as pipeline.compiled_march's loop (False: the torch
# march of pipeline.occupancy, the reference, which a GPU runs).
COMPILED_MARCH = True
# Submodules of the field that older checkpoints kept on the model itself.
FIELD_PARTS = ("density.", "appearance.", "basis.", "decoder.", "codes.")
# The spec keys the field (pipeline.fields.vm.TensoRFField) is built from; the rest steer sampling,
# the schedule and the losses.
FIELD_KEYS = (
    "density_rank",
    "app_rank",
    "app_dim",
    "feat_pe",
    "view_pe",
    "mlp_width",
    "decoder",
    "density_shift",
    "density_scale",
    "num_images",
    "appearance_dim",
)

__all__ = ["TensoRF"]


@dataclass
class ShadedSamples:
    """What :meth:`TensoRF.shaded_samples` gives :meth:`TensoRF.shade`: S kept samples of R rays,
    packed (a ray's samples contiguous, in order)."""

    ray: torch.Tensor  # (S,) each sample's ray
    k: torch.Tensor  # (S,) its bin index along the ray (for the distortion loss)
    weights: torch.Tensor  # (S,) compositing weights
    t: torch.Tensor  # (S,) ray parameters
    show: torch.Tensor  # (C,) indices of the samples to colour (weight above the threshold)
    features: torch.Tensor  # (C, app_dim) their appearance features, the colour decoder's input
    viewdir: torch.Tensor  # (R, 3) unit view directions


class TensoRF(RadianceModel):
    """The fast model (``model: tensorf``). All constructor arguments are plain values, and
    the ones that change during training (``aabb``, ``resolution``, ``mask_*``) describe the
    current state, so ``cls(**spec())`` rebuilds a grown model for ``load_state_dict``.

    Args:
        aabb: [[x, y, z] min, [x, y, z] max]: a bounded scene's current (possibly shrunk) box;
            an unbounded scene's inner box (fixed).
        resolution: current grid points per axis.
        mask_aabb, mask_resolution: box (grid space: world, or the contracted cube when
            unbounded) and size of the occupancy mask; [1, 1, 1] means no mask yet.
        final_voxels, upsample_steps, mask_steps, shrink: the training schedule (see config).
        random_background: training composites what an unbounded scene's rays do not absorb
            onto a random colour per ray (see the module docstring); renders onto its mean, 0.5 grey.
        faint_steps, faint: training colours samples down to FAINT_WEIGHT_THRESHOLD while
            ``faint`` (None: ``faint_steps`` > 0), until ``faint_steps`` steps are done.
        unbounded: model all of space by contraction (see the module docstring); no shrinking.
        num_images, appearance_dim: rows and size of the per-image appearance codes (0: none).
        The rest are the hyper-parameters of ``workflow/config.yaml``'s ``tensorf`` section.
    """

    name = "tensorf"
    # Keys that checkpoints from before they existed lack, with the value that reproduces how
    # those models behaved (see pipeline.checkpoint.model_from_state; lr_decay: the shared
    # train.lr -> train.lr_final, 0.1x, before the fast model had rates of its own).
    legacy_spec = {"faint_steps": 0, "random_background": False, "lr_decay": 0.1}
    uses_scene = True  # from_settings reads the training split (see pipeline.models.build_model)

    def __init__(
        self,
        aabb: list,
        resolution: list[int],
        *,
        mask_aabb: list | None = None,
        mask_resolution: list[int] | None = None,
        faint: bool | None = None,
        num_images: int = 0,
        density_rank: int,
        app_rank: int,
        app_dim: int,
        feat_pe: int,
        view_pe: int,
        mlp_width: int,
        decoder: str,
        density_shift: float,
        density_scale: float,
        step_ratio: float,
        early_stop: float,
        weight_threshold: float,
        faint_steps: int,
        mask_threshold: float,
        init_voxels: int,
        final_voxels: int,
        upsample_steps: list[int],
        mask_steps: list[int],
        shrink: bool,
        grid_lr: float,
        network_lr: float,
        lr_decay: float,
        l1_weight: float,
        l1_weight_masked: float,
        march_block: int,
        unbounded: bool,
        appearance_dim: int,
        distortion_weight: float,
        tv_weight: float,
        random_background: bool,
    ):
        # Long on purpose: one keyword per config key (ruff format puts each on its own line),
        # then the spec and the parts; splitting it would scatter what a checkpoint rebuilds.
        # No hyper-parameter has a default here: they all come from workflow/config.yaml (through
        # from_settings) or from a checkpoint's spec, so there is one source per default.
        super().__init__()
        mask_resolution = list(mask_resolution or [1, 1, 1])
        if unbounded:
            shrink = False  # the contracted cube is all of space: nothing to crop
            mask_aabb = mask_aabb or [[-OUTER] * 3, [OUTER] * 3]
        mask_aabb = mask_aabb or aabb
        appearance_dim = int(appearance_dim) if num_images > 0 else 0
        self._spec = dict(
            aabb=[[float(v) for v in row] for row in aabb],
            resolution=[int(v) for v in resolution],
            mask_aabb=[[float(v) for v in row] for row in mask_aabb],
            mask_resolution=mask_resolution,
            density_rank=density_rank,
            app_rank=app_rank,
            app_dim=app_dim,
            feat_pe=feat_pe,
            view_pe=view_pe,
            mlp_width=mlp_width,
            decoder=decoder,
            density_shift=density_shift,
            density_scale=density_scale,
            step_ratio=step_ratio,
            early_stop=early_stop,
            weight_threshold=weight_threshold,
            faint_steps=int(faint_steps),
            faint=int(faint_steps) > 0 if faint is None else bool(faint),
            mask_threshold=mask_threshold,
            init_voxels=init_voxels,
            final_voxels=final_voxels,
            upsample_steps=list(upsample_steps or []),
            mask_steps=list(mask_steps or []),
            shrink=shrink,
            grid_lr=grid_lr,
            network_lr=network_lr,
            lr_decay=float(lr_decay),
            l1_weight=l1_weight,
            l1_weight_masked=l1_weight_masked,
            march_block=march_block,
            unbounded=bool(unbounded),
            num_images=int(num_images),
            appearance_dim=appearance_dim,
            distortion_weight=float(distortion_weight),
            tv_weight=float(tv_weight),
            random_background=bool(random_background),
        )
        self.field = TensoRFField(resolution, **{key: self._spec[key] for key in FIELD_KEYS})
        self.register_buffer("aabb", torch.tensor(self._spec["aabb"]), persistent=False)
        self.estimator = OccupancyGrid(
            self._spec["mask_aabb"], mask_resolution, contracted=bool(unbounded), steps=self._spec["mask_steps"]
        )
        self.test_code: torch.Tensor | None = None  # see using_code()

    # --- construction and checkpoints ------------------------------------------------------
    @classmethod
    def from_settings(cls, settings: dict, aabb: torch.Tensor, scene=None) -> "TensoRF":
        """A fresh model for a scene box ``aabb`` (2, 3); ``scene`` (the training
        :class:`pipeline.dataset.Split`) decides ``unbounded: auto``, places the inner box
        around its cameras and sizes the appearance codes."""
        cfg = model_settings(settings)
        unbounded = cfg.pop("unbounded", False)
        unbounded = bool(getattr(scene, "unbounded", False)) if unbounded == "auto" else bool(unbounded)
        if cfg.get("faint_steps") == "auto":
            cfg["faint_steps"] = AUTO_FAINT_STEPS if unbounded else 0
        appearance_dim = cfg.pop("appearance_dim", 0)
        if appearance_dim == "auto":
            appearance_dim = AUTO_APPEARANCE_DIM if unbounded and cfg.get("decoder", "mlp") == "mlp" else 0
        distortion_weight = cfg.pop("distortion_weight", 0.0)
        if distortion_weight == "auto":
            distortion_weight = AUTO_DISTORTION_WEIGHT if unbounded else 0.0
        tv_weight = cfg.pop("tv_weight", 0.0)
        if tv_weight == "auto":
            tv_weight = AUTO_TV_WEIGHT if unbounded else 0.0
        random_background = cfg.pop("random_background", False)
        if random_background == "auto":
            random_background = unbounded
        elif random_background and not unbounded:
            raise PipelineError(
                "train",
                "tensorf.random_background: true is for unbounded scenes (captures): a bounded scene's images "
                "are composited onto the `background` colour, which a random colour behind its rays would "
                "contradict. Set tensorf.random_background: auto or false.",
            )
        box = aabb.reshape(2, 3).float()
        if unbounded and scene is not None:
            box = torch.from_numpy(inner_box(scene.c2w[:, :3, 3].double().numpy(), box.double().numpy())).float()
        return cls(
            aabb=box.tolist(),
            resolution=resolution_for(cfg["init_voxels"], box),
            unbounded=unbounded,
            num_images=len(scene) if scene is not None else 0,
            appearance_dim=int(appearance_dim),
            distortion_weight=float(distortion_weight),
            tv_weight=float(tv_weight),
            random_background=bool(random_background),
            **cfg,
        )

    def spec(self) -> dict:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in self._spec.items()}

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints from before the estimator was its own module kept the mask at "occupancy".
        if prefix + "occupancy" in state_dict:
            state_dict[prefix + "estimator.occupancy"] = state_dict.pop(prefix + "occupancy")
        # ... and, before the field was its own module (pipeline.fields.vm), its parts sat here.
        for key in [k for k in state_dict if k.startswith(tuple(prefix + p for p in FIELD_PARTS))]:
            state_dict[prefix + "field." + key[len(prefix) :]] = state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def param_groups(self, lr: float) -> list[dict]:
        """Grids at ``grid_lr``, basis, MLP and codes at ``network_lr``: the
        trainer's schedule multiplies each group's ``lr_scale`` by its decaying rate, so express
        both relative to ``lr``."""
        grids = self.grid_parameters()
        nets = self.field.network_parameters()
        return [
            {"params": grids, "lr": self._spec["grid_lr"], "lr_scale": self._spec["grid_lr"] / lr},
            {"params": nets, "lr": self._spec["network_lr"], "lr_scale": self._spec["network_lr"] / lr},
        ]

    def lr_decay(self, train_settings: dict) -> float:
        """Both groups decay to ``tensorf.lr_decay`` of their start: the fast model's own
        schedule, tuned for its few thousand steps (train.lr / lr_final are the classic NeRF's)."""
        return self._spec["lr_decay"]

    def sampling(self, num_samples: int) -> dict:
        """Steps of a fixed length through the occupied grid, not ``num_samples`` per ray."""
        return {
            "samples_per_ray": None,
            "step_size": self.step_size(),
            "grid_resolution": list(self._spec["resolution"]),
            "early_stop": self._spec["early_stop"],
            "unbounded": self._spec["unbounded"],
            "appearance_dim": self._spec["appearance_dim"],
        }

    @property
    def unbounded(self) -> bool:
        return self._spec["unbounded"]

    @property
    def has_mask(self) -> bool:
        return self.estimator.has_mask

    @property
    def per_image(self) -> bool:
        """Whether training rays should come with their image's index (``image_index``)."""
        return self.field.codes is not None

    # --- geometry ----------------------------------------------------------------------------
    def step_size(self) -> float:
        """World distance between samples (inside the inner box when unbounded): ``step_ratio``
        × mean voxel side of the current grid."""
        size = self.aabb[1] - self.aabb[0]
        if self.unbounded:
            size = size * OUTER  # the grid spans twice the inner box, which fills its middle half
        units = size / (torch.tensor(self._spec["resolution"], device=size.device) - 1)
        return float(units.mean()) * self._spec["step_ratio"]

    def inner(self, x: torch.Tensor) -> torch.Tensor:
        """World points (P, 3) -> normalised coordinates of an unbounded scene (inner box: [−1, 1]³)."""
        return (x - (self.aabb[0] + self.aabb[1]) / 2) * (2.0 / (self.aabb[1] - self.aabb[0]))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """World points (P, 3) -> grid coordinates in [−1, 1] (bounded: outside the box, beyond)."""
        if self.unbounded:
            return contract(self.inner(x)) / OUTER
        return (x - self.aabb[0]) * (2.0 / (self.aabb[1] - self.aabb[0])) - 1.0

    def rays_in_grid(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """(R, 3) world rays -> (R, 6) origins and directions in which the field is sampled:
        grid coordinates (bounded: a sample o + t·d of the world lies at o' + t·d'), or
        normalised coordinates to be contracted (unbounded; see :meth:`field_points`)."""
        if self.unbounded:
            return torch.cat([self.inner(origins), dirs * (2.0 / (self.aabb[1] - self.aabb[0]))], dim=1)
        return torch.cat([self.normalize(origins), dirs * (2.0 / (self.aabb[1] - self.aabb[0]))], dim=1)

    def field_points(self, rays: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(P, 6) rays of :meth:`rays_in_grid` and (P,) parameters -> (P, 3) grid coordinates."""
        x = torch.addcmul(rays[:, :3], t[:, None], rays[:, 3:])
        return contract(x) / OUTER if self.unbounded else x

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) world points (inside the box when bounded) -> (...) bool: in an occupied mask cell."""
        return self.estimator.occupied(contract(self.inner(x)) if self.unbounded else x)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """(P, 3) world points -> (P,) density per world unit: softplus(f + shift) · scale."""
        return self.sigma_norm(self.normalize(x))

    def sigma_norm(self, xn: torch.Tensor) -> torch.Tensor:
        """:meth:`sigma` of points already in grid coordinates ([−1, 1] over the grid)."""
        return self.field.sigma(xn)

    def density_at(self, points: torch.Tensor) -> torch.Tensor:
        return self.sigma(points)

    def colour_at(self, points: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return self.rgb(points, dirs)

    def rgb(self, x: torch.Tensor, viewdir: torch.Tensor) -> torch.Tensor:
        """(P, 3) world points and unit view directions -> (P, 3) colours (test-view appearance)."""
        return self.rgb_norm(self.normalize(x), viewdir, self.codes_for(x.shape[0], None))

    def rgb_norm(
        self, xn: torch.Tensor, viewdir: torch.Tensor, code: torch.Tensor | None = None, ray: torch.Tensor | None = None
    ) -> torch.Tensor:
        """:meth:`rgb` of points already in grid coordinates, with (P, appearance_dim) codes;
        with ``ray`` (P,), ``viewdir`` and ``code`` have a row per ray instead (see AppearanceMLP)."""
        return self.field.rgb(xn, viewdir, code, ray)

    # --- per-image appearance ----------------------------------------------------------------
    def codes_for(self, count: int, image_index: torch.Tensor | None) -> torch.Tensor | None:
        """(count, appearance_dim) codes of ``count`` rays: their training image's
        (``image_index`` (count,)), else the test code of :meth:`using_code`, else the mean code."""
        return self.field.codes_for(count, image_index, self.test_code)

    def mean_code(self) -> torch.Tensor | None:
        """(appearance_dim,) the mean of the training images' codes (None without codes)."""
        codes = self.field.codes
        return None if codes is None else codes.weight.detach().mean(0)

    @contextmanager
    def using_code(self, code: torch.Tensor | None):
        """Render rays without an image index with ``code`` (appearance_dim,) inside the block."""
        previous, self.test_code = self.test_code, code
        try:
            yield self
        finally:
            self.test_code = previous

    # --- rendering ---------------------------------------------------------------------------
    @property
    def keep_rays(self):
        """Bounded: :meth:`rays_in_box`, the rays worth training on. Unbounded: None (all)."""
        return None if self.unbounded else self.rays_in_box

    def rays_in_box(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """(R,) bool: rays that cross the current box; the others render the background only
        and give no gradient, so the trainer need not draw them."""
        t_in, t_out = ray_box(origins, dirs, self.aabb)
        return t_out > torch.clamp(t_in, min=0.0)

    @torch.no_grad()
    def march(self, origins, dirs, near, far, offset, rays_f=None):
        """The estimator's gradient-free pass over rays (R, 3) from near to far (R,), samples at
        ``offset`` (R,) within their bins: a :class:`pipeline.occupancy.Samples`.

        Bounded: bins of one step from where the ray enters the box (or ``near``) to where it
        leaves (or ``far``). Unbounded: from ``near``, even inside the inner box and even in
        disparity beyond it, to ``FAR_FACTOR`` × the box's half-size (or ``far`` if further).
        """
        step_world = self.step_size()
        step_t = step_world / dirs.norm(dim=-1)
        if rays_f is None:
            rays_f = self.rays_in_grid(origins, dirs)
        if self.unbounded:
            reach = FAR_FACTOR * float((self.aabb[1] - self.aabb[0]).max()) / 2
            t_end = torch.clamp(far, min=reach)
            steps = lin_disp_steps(near, t_end, step_t, rays_f[:, :3], rays_f[:, 3:])
            mask_o, mask_d = rays_f[:, :3], rays_f[:, 3:]
        else:
            t_in, t_out = ray_box(origins, dirs, self.aabb)
            t0, t_end = torch.maximum(t_in, near), torch.minimum(t_out, far)
            steps = even_steps(t0, t_end, step_t)
            mask_o, mask_d = origins, dirs
        if COMPILED_MARCH and self.has_mask and origins.device.type == "cpu":
            # The same march as one compiled loop per ray, its rays split over torch's threads (a
            # render's chunks already run one per thread). A model in training reads its density
            # factors, a fixed one its cached density volume. Imported here: numba costs a
            # process ~0.3 s and ~50 MB, which a model on a GPU is spared.
            from pipeline import compiled_march

            mask_rays = rays_f if self.unbounded else self.estimator.mask_rays(origins, dirs)
            return compiled_march.march(
                self.estimator, self.field, steps, offset, t_end, mask_rays, rays_f, step_world,
                self._spec["early_stop"], factors=self.training, parts=torch.get_num_threads(),
            )  # fmt: skip

        def sigma_fn(ray, t):
            return self.sigma_norm(self.field_points(rays_f.index_select(0, ray), t))

        return self.estimator.sampling(
            mask_o,
            mask_d,
            steps,
            offset,
            sigma_fn,
            step_world=step_world,
            t_end=t_end,
            early_stop_eps=self._spec["early_stop"],
            block=self._spec["march_block"],
        )

    def forward(self, origins, dirs, near, far, *, num_samples=None, perturb=False, background=None, image_index=None):
        """Render rays (see :class:`RadianceModel`); ``num_samples`` is unused (step-based).

        ``image_index`` (R,): each ray's training image, for its appearance code (None: the
        test code, see :meth:`codes_for`). Unbounded scenes ignore ``background`` (see
        :meth:`background_behind`); their rays reach at least ``FAR_FACTOR`` half-sizes.

        Returns the usual ``rgb`` (R, 3), ``depth`` (R,), ``acc`` (R,), and ``counts``: (density
        samples, coloured samples, rays) of this batch, for logs and benchmarks (in the output,
        not on the model: render_rays renders chunks in several threads at once). With
        gradients enabled also ``weights`` and ``t`` (R, M), the samples padded (0 in the
        padding), and ``distortion`` (R,) when its weight is set.
        """
        R, device = origins.shape[0], origins.device
        offset = torch.rand(R, device=device) if perturb else torch.full((R,), 0.5, device=device)
        background = self.background_behind(R, background, perturb)
        g = self.shaded_samples(origins, dirs, near, far, offset)
        out = self.shade(g, self.codes_for(R, image_index), background)
        if torch.is_grad_enabled():
            # The losses on a ray's samples (the distortion below, train.sparse_depth_loss) take
            # them padded: ``weights`` and ``t`` (R, M), 0 in the padding.
            wanted = [g.weights, g.t]
            if self._spec["distortion_weight"] > 0:
                # Positions in bins (about one grid voxel each, in contracted space), scaled so a
                # ray across the whole grid spans ~2.
                unit = self._spec["step_ratio"] / (sum(self._spec["resolution"]) / 3 - 1)
                wanted.append((g.k + offset.index_select(0, g.ray)) * unit)
            out["weights"], out["t"], *s_pad = padded_samples(g.ray, R, *wanted)
            if s_pad:
                out["distortion"] = distortion(out["weights"], s_pad[0], torch.full_like(s_pad[0], unit))
        out["counts"] = (int(g.ray.shape[0]), int(g.show.numel()), R)
        return out

    def background_behind(self, R: int, background, perturb: bool):
        """What shows behind R rays: ``background`` for a bounded scene; for an unbounded one
        black (None), or with ``random_background`` a random colour per ray in training
        (``perturb``, (R, 3)) and that colour's mean, 0.5 grey, in a render."""
        if not self.unbounded:
            return background
        if self._spec["random_background"]:
            # Training taught the field that light it lets through lands on an unknown colour, so
            # a render shows that colour's expectation: what a ray into a part of the room no
            # training photo saw is best guessed as. Black, the darkest guess, cost the two kitchen
            # views that look past every nearby training photo's top edge 0.9 and 1.5 dB.
            return torch.rand(R, 3, device=self.aabb.device) if perturb else RANDOM_BACKGROUND_MEAN
        return None

    def shaded_samples(self, origins, dirs, near, far, offset) -> "ShadedSamples":
        """The geometry of a render and what colouring it needs: march rays (R, 3) from near to
        far (R,) at ``offset`` (R,) within their bins, composite the density into weights, pick
        the samples worth colouring and read their appearance features (with gradients when
        they are enabled)."""
        rays_f = self.rays_in_grid(origins, dirs)
        with record_function("tensorf.march"):
            s = self.march(origins, dirs, near, far, offset, rays_f)
        ray = s.ray
        with record_function("tensorf.density"):
            xn = self.field_points(rays_f.index_select(0, ray), s.t)  # samples in grid coordinates
            sigma = self.sigma_norm(xn) if torch.is_grad_enabled() else s.sigma

        # Each kept sample stands for one step of length δ (in the contracted shell too: density
        # there is per contracted step, see pipeline.contraction).
        with record_function("tensorf.composite"):
            weights = packed_compositing_weights(sigma, torch.full_like(sigma, self.step_size()), ray)

        # Colour only where the weight can be seen; elsewhere it would be multiplied by ~0.
        # "faint": the first faint_steps training steps (see FAINT_WEIGHT_THRESHOLD)
        threshold = FAINT_WEIGHT_THRESHOLD if self._spec.get("faint") else self._spec["weight_threshold"]
        if not torch.is_grad_enabled():
            threshold = max(threshold, RENDER_WEIGHT_THRESHOLD)
        show = torch.nonzero(weights.detach() > threshold).squeeze(1)
        # A render's features come from the baked grid: no sample below this density is coloured.
        min_sigma = None if torch.is_grad_enabled() else -math.log1p(-threshold) / self.step_size()
        with record_function("tensorf.colour"):
            features = self.field.colour_features(xn.index_select(0, show), min_sigma)
        viewdir = dirs / dirs.norm(dim=-1, keepdim=True)  # (R, 3): per ray, see AppearanceMLP
        return ShadedSamples(ray, s.k, weights, s.t, show, features, viewdir)

    def shade(self, g: "ShadedSamples", codes: torch.Tensor | None, background=None) -> dict:
        """Colour the samples ``g.show`` from their appearance features and the rays' ``codes``
        (R, appearance_dim) and composite: the ``rgb``, ``depth``, ``acc`` of :meth:`forward`.
        Split from :meth:`shaded_samples` so that a fixed model's geometry can be computed once
        and shaded with many codes (:mod:`pipeline.appearance`)."""
        R = g.viewdir.shape[0]
        with record_function("tensorf.colour"):
            rgb = g.features.new_zeros(0, 3)
            if g.show.numel():
                rgb = self.field.decode(g.features, g.viewdir, codes, g.ray.index_select(0, g.show))
        with record_function("tensorf.composite"):
            return composite_packed(g.weights, g.t, g.ray, R, rgb, g.show, background)

    @torch.no_grad()
    def frozen_rays(self, origins, dirs, near, far, background=None):
        """A render's geometry and appearance features, computed once: ``recolour(code)`` on the
        result composites rays (R, 3) with any appearance code without reading a grid again
        (as :meth:`forward` without ``perturb``; the model must not change in between)."""
        R = origins.shape[0]
        g = self.shaded_samples(origins, dirs, near, far, torch.full((R,), 0.5, device=origins.device))
        background = self.background_behind(R, background, perturb=False)
        return lambda code: self.shade(g, self.field.codes_for(R, None, code), background)

    # --- training ----------------------------------------------------------------------------
    def loss(self, out: dict[str, torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """MSE + λ · L1(density factors) (+ ``distortion_weight`` × the rays' mean distortion and
        ``tv_weight`` × the planes' total variation, when set); λ drops to ``l1_weight_masked``
        once a mask exists."""
        loss = torch.mean((out["rgb"] - target) ** 2)
        weight = self._spec["l1_weight_masked"] if self.has_mask else self._spec["l1_weight"]
        if weight > 0:
            loss = loss + weight * self.field.l1()
        if "distortion" in out:
            loss = loss + self._spec["distortion_weight"] * out["distortion"].mean()
        if self._spec["tv_weight"] > 0:
            loss = loss + self._spec["tv_weight"] * self.field.tv()
        return loss

    def after_step(self, step: int, optimizer: torch.optim.Optimizer) -> bool:
        """Grow the grids and rebuild the mask on schedule (``step`` is 0-based: step + 1 done).

        Returns True when the box changed, so the trainer re-filters its rays (``keep_rays``).
        """
        with record_function("tensorf.after_step"):
            return self._grow_on_schedule(step, optimizer)

    def _grow_on_schedule(self, step: int, optimizer: torch.optim.Optimizer) -> bool:
        done = step + 1
        if done >= self._spec.get("faint_steps", 0):
            self._spec["faint"] = False  # in the spec: a checkpoint rebuilds it past the faint steps
        changed = False
        old = self.grid_parameters()
        if self.estimator.due(step):
            changed = self.update_mask(shrink=self._spec["shrink"])
        if done in self._spec["upsample_steps"]:
            i = self._spec["upsample_steps"].index(done)
            n = len(self._spec["upsample_steps"])
            voxels = self._spec["init_voxels"] * (self._spec["final_voxels"] / self._spec["init_voxels"]) ** (
                (i + 1) / n
            )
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
        return self.field.grid_parameters()

    @torch.no_grad()
    def regrid(self, resolution: list[int], lo: list[int] | None = None, hi: list[int] | None = None) -> None:
        """Resample both grids to ``resolution`` (optionally after cropping to points lo:hi)."""
        self.field.resample(resolution, lo, hi)
        self._spec["resolution"] = [int(v) for v in resolution]

    @torch.no_grad()
    def update_mask(self, shrink: bool = False, chunk: int = 1 << 18) -> bool:
        """Rebuild the occupancy mask at the grid points (:meth:`OccupancyGrid.update`: α of one
        step above min(``mask_threshold``, mean α), dilated by one point).

        Bounded: with ``shrink``, the box (and the grids, cropped at grid points) then shrinks
        to the occupied points' bounding box; returns True if the box changed. Unbounded: the
        mask covers the contracted cube; returns False.
        """
        if self.unbounded:
            return self.update_contracted_mask()
        device = self.aabb.device
        res = self._spec["resolution"]
        lo, hi = self.aabb[0], self.aabb[1]
        axes = [torch.linspace(float(lo[d]), float(hi[d]), res[d], device=device) for d in range(3)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        step = self.step_size()
        alpha = torch.cat(
            [1.0 - torch.exp(-self.sigma(grid[i : i + chunk]) * step) for i in range(0, grid.shape[0], chunk)]
        ).reshape(res)
        if not self.estimator.update(alpha, self._spec["mask_threshold"], box=self.aabb):
            return False  # nothing learnt yet: keep the old mask rather than empty the scene
        occ = self.estimator.occupancy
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

    @torch.no_grad()
    def update_contracted_mask(self) -> bool:
        """:meth:`update_mask` of an unbounded scene, from the summed density volume (exact at
        the grid points, one einsum instead of 8 million factor reads)."""
        sigma = self.field.activate(self.field.density.dense().permute(2, 1, 0))  # (X, Y, Z)
        alpha = 1.0 - torch.exp(-sigma * self.step_size())
        if self.estimator.update(alpha, self._spec["mask_threshold"]):
            self._spec["mask_resolution"] = list(self.estimator.occupancy.shape)
        return False
