"""Volume rendering: the one compositing path every model uses.

Small pure functions in the style of nerfacc: densities and sample positions in, weights out;
weights and per-sample values in, pixels out. Shapes: R rays, N samples per ray.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch


class RenderCancelled(Exception):
    """:func:`render_image` stopped between two chunks because its ``cancel`` said so."""


def sample_deltas(t: torch.Tensor, far: torch.Tensor | float, dirs: torch.Tensor | None = None) -> torch.Tensor:
    """Interval lengths δ_i = t_{i+1} − t_i, the last one far − t_N, in world units if ``dirs`` given.

    Sample i stands for the segment from t_i to the next sample, and the last for the rest of
    the ray up to ``far``. The original NeRF code gives the last interval 1e10 instead, which
    only works with a density that can be exactly 0 (its ReLU): with a softplus density every
    ray would turn opaque at its last sample, and the background would never show.

    Args:
        t: (R, N) sorted ray parameters (depth along the optical axis for unit-depth directions).
        far: (R,) or scalar end of each ray, in the same units as t.
        dirs: (R, 3) ray directions; δ is scaled by their norm so that density is per world unit.

    Returns:
        (R, N) interval lengths, all ≥ 0.

    >>> sample_deltas(torch.tensor([[2.5, 3.5, 5.0]]), 6.0)
    tensor([[1.0000, 1.5000, 1.0000]])
    """
    far = torch.as_tensor(far, dtype=t.dtype, device=t.device).reshape(-1, 1)  # (R, 1) or (1, 1)
    last = (far - t[:, -1:]).clamp(min=0.0).expand(t.shape[0], 1)
    deltas = torch.cat([t[:, 1:] - t[:, :-1], last], dim=-1)
    if dirs is not None:
        deltas = deltas * dirs.norm(dim=-1, keepdim=True)
    return deltas


def transmittance(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """T_i = exp(−Σ_{j<i} σ_j δ_j) = Π_{j<i} (1 − α_j): the light that reaches sample i.

    Used by models that march in segments (a segment's T_start times this) or stop rays early.

    Args:
        sigma: (R, N) non-negative densities.
        deltas: (R, N) interval lengths.

    Returns:
        (R, N) transmittance before each sample; the first column is 1.

    >>> transmittance(torch.tensor([[1.0, 1.0, 0.0]]), torch.ones(1, 3))
    tensor([[1.0000, 0.3679, 0.1353]])
    """
    sd = sigma * deltas
    # Exclusive cumulative sum: sample i sees the optical depth of samples 0 … i−1 only.
    return torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(sd[:, :1]), sd[:, :-1]], -1), -1))


def compositing_weights(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """w_i = T_i · α_i with α_i = 1 − exp(−σ_i δ_i) and T_i = Π_{j<i} (1 − α_j).

    Args:
        sigma: (R, N) non-negative densities.
        deltas: (R, N) interval lengths.

    Returns:
        (R, N) weights; each row sums to at most 1 (the accumulated opacity).

    >>> compositing_weights(torch.tensor([[0.0, 1e9, 5.0]]), torch.ones(1, 3))
    tensor([[0., 1., 0.]])
    """
    alpha = 1.0 - torch.exp(-sigma * deltas)
    return transmittance(sigma, deltas) * alpha


def composite(
    weights: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, background: torch.Tensor | float | None = None
) -> dict[str, torch.Tensor]:
    """Pixel colour Σ w_i c_i, depth Σ w_i t_i and opacity Σ w_i of each ray.

    Args:
        weights: (R, N) from :func:`compositing_weights`.
        rgb: (R, N, 3) per-sample colours in [0, 1].
        t: (R, N) sample parameters (depth along the optical axis for unit-depth directions).
        background: colour behind the scene (a float or (3,) tensor); the ray's remaining
            transmittance 1 − Σ w_i shows it. None: no background (black).

    Returns:
        dict with ``rgb`` (R, 3), ``depth`` (R,) and ``acc`` (R,), and the ``weights`` and ``t``
        it was given (for losses on the samples, e.g. :func:`sparse_depth_loss`).
    """
    acc = weights.sum(-1)
    color = (weights[..., None] * rgb).sum(-2)
    if background is not None:
        color = color + (1.0 - acc)[:, None] * background
    depth = (weights * t).sum(-1)
    return {"rgb": color, "depth": depth, "acc": acc, "weights": weights, "t": t}


def packed_compositing_weights(sigma: torch.Tensor, deltas: torch.Tensor, ray: torch.Tensor) -> torch.Tensor:
    """:func:`compositing_weights` of packed samples: w_i = T_i · α_i along each ray.

    A march keeps a few samples of each ray (a Lego view: ~6 a pixel, up to ~180 on one ray);
    padding them to (R, max) would compute ten times the samples there are.

    Args:
        sigma, deltas: (P,) densities and interval lengths of the samples, sorted by ray (a
            ray's samples contiguous and in order, as :class:`pipeline.occupancy.Samples`).
        ray: (P,) each sample's ray.

    Returns:
        (P,) weights; a ray's sum to at most 1.

    >>> packed_compositing_weights(torch.tensor([1e9, 5.0, 0.0, 1e9]), torch.ones(4), torch.tensor([0, 0, 1, 1]))
    tensor([1., 0., 0., 1.])
    """
    sd = sigma * deltas
    # Exclusive optical depth within each ray: a running sum over all the samples minus its value
    # at the ray's first sample, in float64 so that the rays before do not swamp a ray's own.
    before = torch.cumsum(sd.double(), 0) - sd
    first = torch.arange(ray.shape[0], device=ray.device) - ray_positions(ray)
    trans = torch.exp(before.index_select(0, first) - before).to(sigma.dtype)
    return trans * (1.0 - torch.exp(-sd))


def ray_positions(ray: torch.Tensor) -> torch.Tensor:
    """(P,) each packed sample's position within its ray (``ray`` sorted).

    >>> ray_positions(torch.tensor([0, 0, 2, 2, 2]))
    tensor([0, 1, 0, 1, 2])
    """
    counts = torch.bincount(ray)
    first = torch.cumsum(counts, 0) - counts
    return torch.arange(ray.shape[0], device=ray.device) - first.index_select(0, ray)


def accumulate_along_rays(values: torch.Tensor, ray: torch.Tensor, num_rays: int) -> torch.Tensor:
    """Per-sample ``values`` (P, ...) summed per ray: (R, ...), 0 for a ray without samples."""
    return values.new_zeros(num_rays, *values.shape[1:]).index_add(0, ray, values)


def composite_packed(
    weights: torch.Tensor,
    t: torch.Tensor,
    ray: torch.Tensor,
    num_rays: int,
    rgb: torch.Tensor,
    coloured: torch.Tensor | None = None,
    background: torch.Tensor | float | None = None,
) -> dict[str, torch.Tensor]:
    """:func:`composite` of packed samples: ``rgb`` (R, 3), ``depth`` (R,) and ``acc`` (R,).

    Args:
        weights, t, ray: (P,) the samples' weights (:func:`packed_compositing_weights`),
            parameters and rays.
        rgb: (C, 3) colours of the samples ``coloured`` (C,) (None: of all P samples); a sample
            without a colour adds its weight to the opacity only (its colour would be ~0 × it).
        background: as :func:`composite`'s.
    """
    acc = accumulate_along_rays(weights, ray, num_rays)
    depth = accumulate_along_rays(weights * t, ray, num_rays)
    if coloured is not None:
        weights, ray = weights.index_select(0, coloured), ray.index_select(0, coloured)
    color = accumulate_along_rays(weights[:, None] * rgb, ray, num_rays)
    if background is not None:
        color = color + (1.0 - acc)[:, None] * background
    return {"rgb": color, "depth": depth, "acc": acc}


def sparse_depth_loss(weights: torch.Tensor, t: torch.Tensor, depth: torch.Tensor, margin: float = 0.1) -> torch.Tensor:
    """Per-ray loss (R,) of rays through pixels where structure from motion saw a point at
    ``depth`` (R,): the weight the ray puts in front of the point, closer than (1 − ``margin``)
    × depth (free space, as in URF's line-of-sight loss; the fog a few views paint near their
    cameras), plus the relative error of the ray's expected depth (Σ w t against depth; DS-NeRF
    and depth-nerfacto supervise it too).

    Args:
        weights, t: (R, N) compositing weights and sample depths (padding: weight 0).
        depth: (R,) the sparse points' depths, same unit as t.

    >>> t = torch.tensor([[1.0, 2.0, 3.0]])
    >>> sparse_depth_loss(torch.tensor([[0.0, 0.0, 1.0]]), t, torch.tensor([3.0]))  # all at the point
    tensor([0.])
    >>> sparse_depth_loss(torch.tensor([[1.0, 0.0, 0.0]]), t, torch.tensor([3.0]))  # fog in front
    tensor([1.6667])
    """
    in_front = (weights * (t < (1.0 - margin) * depth[:, None])).sum(-1)
    return in_front + ((weights * t).sum(-1) - depth).abs() / depth


def render_samples(
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    t: torch.Tensor,
    dirs: torch.Tensor,
    far: torch.Tensor | float,
    background: torch.Tensor | float | None = None,
) -> dict[str, torch.Tensor]:
    """Densities (R, N) and colours (R, N, 3) at parameters t (R, N) of rays with directions (R, 3)
    that end at ``far`` ((R,) or scalar) -> pixels: ``rgb`` (R, 3), ``depth`` (R,), ``acc`` (R,)
    and the ``weights`` (R, N).

    An empty field (σ = 0) shows exactly the background:

    >>> out = render_samples(torch.zeros(1, 4), torch.rand(1, 4, 3), torch.tensor([[2.5, 3.5, 4.5, 5.5]]),
    ...                      torch.tensor([[0.0, 0.0, -1.0]]), 6.0, background=1.0)
    >>> out["rgb"], out["acc"]
    (tensor([[1., 1., 1.]]), tensor([0.]))
    """
    weights = compositing_weights(sigma, sample_deltas(t, far, dirs))
    return composite(weights, rgb, t, background)


@torch.no_grad()
def render_image(
    model,
    H: int,
    W: int,
    K: torch.Tensor,
    c2w: torch.Tensor,
    near: float,
    far: float,
    *,
    num_samples: int,
    background: float | None,
    chunk: int = 4096,
    device: torch.device | str = "cpu",
    cancel: Callable[[], bool] | None = None,
    workers: int | None = None,
) -> dict[str, torch.Tensor]:
    """Render a whole H×W view with ``model`` (a :class:`pipeline.models.RadianceModel`):
    :func:`render_rays` of all its pixels, row-major.

    Returns:
        dict with ``rgb`` (H, W, 3), ``depth`` (H, W) and ``acc`` (H, W), on the CPU.
    """
    from pipeline.rays import get_rays

    origins, dirs = get_rays(H, W, K, c2w)
    out = render_rays(
        model,
        origins.reshape(-1, 3),
        dirs.reshape(-1, 3),
        near,
        far,
        num_samples=num_samples,
        background=background,
        chunk=chunk,
        device=device,
        cancel=cancel,
        workers=workers,
    )
    return {"rgb": out["rgb"].reshape(H, W, 3), "depth": out["depth"].reshape(H, W), "acc": out["acc"].reshape(H, W)}


RENDERED = ("rgb", "depth", "acc")  # what render_rays returns of a model's output


@torch.no_grad()
def render_rays(
    model,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    near: float,
    far: float,
    *,
    num_samples: int,
    background: float | None,
    chunk: int = 4096,
    device: torch.device | str = "cpu",
    cancel: Callable[[], bool] | None = None,
    workers: int | None = None,
) -> dict[str, torch.Tensor]:
    """Render rays (R, 3), (R, 3) ``chunk`` at a time, deterministically (bin midpoints). If
    ``cancel`` is given, it is asked before each chunk and a True raises
    :class:`RenderCancelled` (the viewer drops a view whose camera has moved on); no chunk
    starts after that.

    On a CPU, ``workers`` threads (default: torch's thread count) render chunks side by side,
    each chunk's operators on one core: a chunk is mostly small operators that torch runs on
    one thread anyway (a Lego view kept 1.24 of 2 cores busy rendered chunk after chunk; two at
    a time, 0.80 against 1.17 s). The image is the one a single thread renders chunk after
    chunk, bit for bit. What a model builds on first use (the summed density volume, the baked
    features, the padded masks) is built by one of the threads while the others wait
    (:mod:`pipeline.caches`).

    Returns:
        dict with ``rgb`` (R, 3), ``depth`` (R,) and ``acc`` (R,), on the CPU.
    """

    stop = threading.Event()
    asking = threading.Lock()

    @torch.no_grad()  # grad mode is per thread: the workers' too
    def render_chunk(i: int) -> dict[str, torch.Tensor]:
        with asking:  # one question at a time; once cancelled (or failed), no chunk starts again
            if stop.is_set() or (cancel is not None and cancel()):
                stop.set()
                raise RenderCancelled
        try:
            o, d = origins[i : i + chunk].to(device), dirs[i : i + chunk].to(device)
            n = torch.full((o.shape[0],), near, device=device)
            f = torch.full((o.shape[0],), far, device=device)
            out = model(o, d, n, f, num_samples=num_samples, perturb=False, background=background)
            return {key: out[key].cpu() for key in RENDERED}
        except BaseException:
            stop.set()
            raise

    starts = list(range(0, origins.shape[0], chunk))
    if workers is None:
        workers = torch.get_num_threads() if torch.device(device).type == "cpu" else 1
    if workers <= 1 or len(starts) <= 2:
        return concat_chunks([render_chunk(i) for i in starts])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one core per chunk; restored below
    try:
        with ThreadPoolExecutor(workers) as pool:
            outs = list(pool.map(render_chunk, starts))
    finally:
        torch.set_num_threads(threads)
    return concat_chunks(outs)


def concat_chunks(outs: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Chunks' ``rgb``, ``depth`` and ``acc``, in order, as one result."""
    return {key: torch.cat([out[key] for out in outs]) for key in RENDERED}


def distortion(weights: torch.Tensor, s: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Mip-NeRF 360's distortion loss of each ray: Σ_ij w_i w_j |s_i − s_j| + ⅓ Σ_i w_i² δ_i.

    Small when a ray's weight sits in one compact spot (a surface), large when it is spread
    along the ray (floaters, fog). The double sum is 2 Σ_i w_i (s_i W_<i − (ws)_<i) over
    samples sorted by s, O(N) with exclusive cumulative sums.

    Args:
        weights: (R, N) compositing weights (padding: 0); s: (R, N) sorted sample positions in
            a normalised ray coordinate; width: (R, N) the width δ of each sample's interval in s.

    Returns:
        (R,) the loss per ray.

    >>> distortion(torch.tensor([[0.5, 0.5]]), torch.tensor([[0.0, 1.0]]), torch.ones(1, 2))
    tensor([0.6667])
    """
    ws = weights * s
    before_w = torch.cumsum(weights, -1) - weights
    before_ws = torch.cumsum(ws, -1) - ws
    return 2.0 * (weights * (s * before_w - before_ws)).sum(-1) + (weights**2 * width).sum(-1) / 3.0
