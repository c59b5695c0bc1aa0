"""The seed's first experiment: fit a 2D image with an MLP on (encoded) pixel coordinates.

Variants differ only in settings (``image2d.variants`` in the config): the seed's baseline
(input layer, one hidden layer, output layer, ReLU, sigmoid), a larger improved model, the
same without positional encoding (spectral bias), and SIREN / GARF activations on raw
coordinates. Each variant trains on random pixel batches and is scored on the whole image.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import torch
from torch import nn

from pipeline import PipelineError
from pipeline.checkpoint import pick_device
from pipeline.encoding import encoded_size, positional_encoding
from pipeline.fields.mlp import make_activation, siren_init_
from pipeline.io import atomic_file, to_uint8, write_json
from pipeline.metrics import mse_to_psnr
from pipeline.progress import bar

STAGE = "fit_image"


def load_target(source: str, size: int) -> np.ndarray:
    """(size, size, 3) float32 in [0, 1] from an image file or ``skimage:<name>`` (a sample
    image that ships with scikit-image, e.g. ``skimage:astronaut``), centre-cropped square."""
    if source.startswith("skimage:"):
        from skimage import data

        name = source.split(":", 1)[1]
        loader = getattr(data, name, None)
        if loader is None or not callable(loader):
            raise PipelineError(STAGE, f"scikit-image has no sample image {name!r} (try astronaut, coffee, chelsea)")
        img = loader()
    else:
        path = Path(source)
        if not path.is_file():
            raise PipelineError(STAGE, f"target image {path} does not exist")
        try:
            img = iio.imread(path)
        except Exception as exc:
            raise PipelineError(STAGE, f"cannot read target image {path}: {exc}") from None
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    img = img[..., :3].astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 255.0)
    h, w = img.shape[:2]
    side = min(h, w)
    img = img[(h - side) // 2 : (h - side) // 2 + side, (w - side) // 2 : (w - side) // 2 + side]
    if side < size:
        raise PipelineError(STAGE, f"target {source} is {side}px after cropping, smaller than image2d.size={size}")
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def variant_config(cfg: dict, variant: str) -> dict:
    """The settings of one variant: ``cfg["defaults"]`` (the ``image2d`` section's) with what
    ``cfg["variants"][variant]`` overrides."""
    if variant not in cfg["variants"]:
        raise PipelineError(STAGE, f"no variant {variant!r} in image2d.variants ({', '.join(cfg['variants'])})")
    return {**cfg["defaults"], **cfg["variants"][variant]}


def layer_sizes(pe_freqs: int, include_input: bool, hidden: int, width: int) -> list[int]:
    """Widths from the (encoded) input through ``hidden`` hidden layers to the 3 colours.

    >>> layer_sizes(6, True, 1, 256)
    [26, 256, 256, 3]
    """
    return [encoded_size(2, pe_freqs, include_input)] + [width] * (hidden + 1) + [3]


def multiply_adds(v: dict) -> int:
    """Multiply-adds of one pixel through variant ``v``'s MLP (its :func:`variant_config`).
    The matrix products are most of a step, so this ranks the variants by what their fits cost:
    the workflow starts the costliest first, and two cores stay busy to the end."""
    dims = layer_sizes(v["pe_freqs"], v["include_input"], v["hidden"], v["width"])
    return sum(a * b for a, b in zip(dims[:-1], dims[1:]))


class ImageMLP(nn.Module):
    """(P, 2) coordinates in [−1, 1] -> (P, 3) colours: encoding, ``hidden`` hidden layers."""

    def __init__(
        self,
        pe_freqs: int = 6,
        include_input: bool = True,
        hidden: int = 1,
        width: int = 256,
        activation: str = "relu",
        siren_w0: float = 30.0,
        garf_sigma: float = 0.1,
    ):
        super().__init__()
        self.pe_freqs, self.include_input = pe_freqs, include_input
        dims = layer_sizes(pe_freqs, include_input, hidden, width)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-2], dims[1:-1]))
        self.out = nn.Linear(dims[-2], dims[-1])
        self.act = make_activation(activation, siren_w0, garf_sigma)
        if activation == "siren":
            siren_init_(list(self.layers), siren_w0)

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        h = positional_encoding(xy, self.pe_freqs, self.include_input) if self.pe_freqs else xy
        for layer in self.layers:
            h = self.act(layer(h))
        return torch.sigmoid(self.out(h))


def pixel_grid(size: int) -> torch.Tensor:
    """(size², 2) pixel-centre coordinates in [−1, 1], row-major (x right, y down)."""
    c = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xx, yy], -1).reshape(-1, 2)


@torch.no_grad()
def predict(model: ImageMLP, coords: torch.Tensor, size: int, chunk: int = 65536) -> torch.Tensor:
    return torch.cat([model(coords[i : i + chunk]) for i in range(0, coords.shape[0], chunk)]).reshape(size, size, 3)


def fit_image(source: str, out_dir: str | Path, settings: dict, variant: str, *, progress: bool = True) -> dict:
    """Fit variant ``variant`` of ``settings["image2d"]`` to the image; write ``out_dir``:
    ``reconstruction.png``, ``log.csv`` (iteration, seconds, loss, psnr) and ``metrics.json``."""
    cfg = settings["image2d"]
    v = variant_config(cfg, variant)
    out_dir = Path(out_dir)
    device = pick_device(settings["device"])
    torch.manual_seed(settings["seed"])
    target = torch.from_numpy(load_target(source, cfg["size"])).to(device)
    coords, colours = pixel_grid(cfg["size"]).to(device), target.reshape(-1, 3)
    model = ImageMLP(
        v["pe_freqs"], v["include_input"], v["hidden"], v["width"], v["activation"], v["siren_w0"], v["garf_sigma"]
    ).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=v["lr"])
    iterations, batch = cfg["iterations"], min(cfg["batch"], coords.shape[0])
    rows, seconds = [], 0.0
    for step in bar(range(iterations), desc=f"fit {variant}", disable=not progress):
        t0 = time.perf_counter()
        for group in optimizer.param_groups:
            group["lr"] = v["lr"] * (v["lr_final"] / v["lr"]) ** (step / max(iterations, 1))
        # drawn by the CPU generator on every device, so a seed picks the same pixels on all
        idx = torch.randint(0, coords.shape[0], (batch,)).to(device)
        loss = torch.mean((model(coords[idx]) - colours[idx]) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)  # GPU work is asynchronous: count it in this step
        seconds += time.perf_counter() - t0
        done = step + 1
        if done % cfg["log_every"] == 0 or done == iterations:
            full = torch.mean((predict(model, coords, cfg["size"]) - target) ** 2).item()
            rows.append([done, round(seconds, 3), loss.item(), mse_to_psnr(full)])
    image = predict(model, coords, cfg["size"]).cpu().numpy()
    metrics = {
        "variant": variant,
        "source": source,
        "psnr": mse_to_psnr(float(np.mean((image - target.cpu().numpy()) ** 2))),
        "iterations": iterations,
        "train_seconds": seconds,
        "settings": v,
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_file(out_dir / "reconstruction.png") as tmp:
        iio.imwrite(tmp, to_uint8(image), extension=".png")
    with atomic_file(out_dir / "log.csv") as tmp, open(tmp, "w", newline="") as fh:
        csv.writer(fh).writerows([["iteration", "seconds", "loss", "psnr"], *rows])
    write_json(out_dir / "metrics.json", metrics)  # last: its presence means the run is complete
    return metrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments, add_threads_argument

    parser.add_argument("--image", required=True, help="image file, or skimage:<name> (e.g. skimage:astronaut)")
    parser.add_argument("--variant", required=True, help="a key of image2d.variants")
    parser.add_argument("--out", required=True, help="output folder")
    add_threads_argument(parser)
    parser.add_argument("--no-progress", action="store_true")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args, use_threads

    use_threads(args)  # several fits at once must not each take every core
    m = fit_image(args.image, args.out, settings_from_args(args), args.variant, progress=not args.no_progress)
    print(
        f"[fit_image] {m['variant']}: PSNR {m['psnr']:.2f} dB after {m['iterations']} iterations "
        f"in {m['train_seconds']:.1f} s"
    )
