"""Stage ``train``: a Lego-style dataset -> a trained radiance field.

Writes into ``out_dir``: ``model.pt`` (final weights + model spec), ``train_log.csv``
(iteration, seconds, loss, train PSNR, learning rate) and ``checkpoints/last.pt``, the
resumable state. A rerun after an interruption continues from ``checkpoints/last.pt`` when it
was written with the same settings; otherwise it starts over.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import time
from pathlib import Path

import torch
from tqdm import tqdm

from pipeline import PipelineError
from pipeline.dataset import Split, load_split
from pipeline.io import atomic_file
from pipeline.metrics import mse_to_psnr
from pipeline.models import RadianceModel, build_model
from pipeline.rays import rays_from_pixels

STAGE = "train"
LOG_COLUMNS = ["iteration", "seconds", "loss", "train_psnr", "lr"]
# The settings that decide what training computes; a checkpoint made with others is not resumed.
TRAINING_KEYS = ("seed", "model", "downscale", "background", "near", "far", "train")


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PipelineError(STAGE, "device: cuda was asked for but no CUDA device is visible; "
                                   "set device: auto or cpu")
    return torch.device(name)


def fingerprint(settings: dict) -> str:
    relevant = {k: settings.get(k) for k in TRAINING_KEYS}
    relevant["model_settings"] = settings.get(settings["model"])
    relevant.pop("train", None)
    train = dict(settings["train"])
    # How often we log or checkpoint, or a time budget, does not change the trained weights.
    for key in ("checkpoint_every", "log_every", "time_budget_s", "iterations"):
        train.pop(key, None)
    relevant["train"] = train
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:16]


def learning_rate(step: int, total: int, lr: float, lr_final: float) -> float:
    """Exponential decay from ``lr`` at step 0 to ``lr_final`` at step ``total``."""
    return lr * (lr_final / lr) ** (step / max(total, 1))


class RaySampler:
    """Random batches of rays drawn uniformly across all pixels of all training images."""

    def __init__(self, split: Split, device: torch.device):
        self.split = split
        self.device = device
        self.pixels = split.images.reshape(-1, 3)
        self.n, self.h, self.w = len(split), split.height, split.width

    def sample(self, batch: int):
        """-> origins (B, 3), directions (B, 3), target colours (B, 3), on the device."""
        idx = torch.randint(0, self.n * self.h * self.w, (batch,))
        img, pix = idx // (self.h * self.w), idx % (self.h * self.w)
        v, u = (pix // self.w).float() + 0.5, (pix % self.w).float() + 0.5
        origins, dirs = rays_from_pixels(u, v, self.split.K[img], self.split.c2w[img])
        return origins.to(self.device), dirs.to(self.device), self.pixels[idx].to(self.device)


def save_state(path: Path, state: dict) -> None:
    # Serialise in memory first so a full disk fails before the old checkpoint is replaced.
    buffer = io.BytesIO()
    torch.save(state, buffer)
    with atomic_file(path) as tmp:
        tmp.write_bytes(buffer.getvalue())


def load_state(path: Path) -> dict:
    """A checkpoint, loaded without running any pickled code (``weights_only=True``)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise PipelineError(STAGE, f"cannot load checkpoint {path}: {exc}. A checkpoint holds "
                                   "only tensors and plain values; delete it to start over.") from None


def write_log(path: Path, rows: list[list[float]]) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(LOG_COLUMNS)
        writer.writerows(rows)


def train(data_dir: str | Path, out_dir: str | Path, settings: dict, *, progress: bool = True) -> dict:
    """Train ``settings["model"]`` on ``data_dir``'s train split; returns a summary dict."""
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    cfg = settings["train"]
    device = pick_device(settings["device"])
    split = load_split(data_dir, "train", settings["downscale"], settings["background"],
                       settings["near"], settings["far"])
    torch.manual_seed(settings["seed"])
    model: RadianceModel = build_model(settings, split.aabb).to(device)
    optimizer = torch.optim.Adam(model.param_groups(cfg["lr"]))
    sampler = RaySampler(split, device)
    background = 1.0 if settings["background"] == "white" else 0.0
    near = torch.full((cfg["batch_rays"],), split.near, device=device)
    far = torch.full((cfg["batch_rays"],), split.far, device=device)

    ckpt_path = out_dir / "checkpoints" / "last.pt"
    fp = fingerprint(settings)
    start, seconds, rows = 0, 0.0, []
    if ckpt_path.exists():
        state = load_state(ckpt_path)
        if state.get("fingerprint") == fp and state["step"] <= cfg["iterations"]:
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            torch.set_rng_state(state["rng"])
            start, seconds, rows = state["step"], state["seconds"], state["log"]
            print(f"[train] resuming from {ckpt_path} at iteration {start}")
        else:
            print(f"[train] {ckpt_path} was made with other settings; starting over")

    def state_dict(step: int) -> dict:
        return {"model_name": model.name, "model_spec": model.spec(), "model": model.state_dict(),
                "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(), "step": step,
                "seconds": seconds, "log": rows, "fingerprint": fp,
                "near": split.near, "far": split.far, "background": settings["background"],
                "image_size": [split.height, split.width]}

    total = cfg["iterations"]
    budget = cfg["time_budget_s"]
    bar = tqdm(range(start, total), initial=start, total=total, desc="train", disable=not progress,
               dynamic_ncols=True)
    step = start
    t_last = time.perf_counter()
    for step in bar:
        lr = learning_rate(step, total, cfg["lr"], cfg["lr_final"])
        for group in optimizer.param_groups:
            group["lr"] = lr * group.get("lr_scale", 1.0)
        origins, dirs, target = sampler.sample(cfg["batch_rays"])
        out = model(origins, dirs, near, far, num_samples=cfg["samples"], perturb=True,
                    background=background)
        loss = model.loss(out, target)
        if not torch.isfinite(loss):
            last = f"{ckpt_path} (iteration {state_step})" if (state_step := _saved_step(ckpt_path)) else "none"
            raise PipelineError(STAGE, f"the loss became {loss.item()} at iteration {step}; "
                                       f"last good checkpoint: {last}. Lower train.lr or check the data.")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        model.after_step(step, optimizer)
        now = time.perf_counter()
        seconds += now - t_last
        t_last = now
        done = step + 1
        if done % cfg["log_every"] == 0 or done == total:
            mse = torch.mean((out["rgb"].detach() - target) ** 2).item()
            rows.append([done, round(seconds, 3), loss.item(), mse_to_psnr(mse), lr])
            bar.set_postfix(loss=f"{loss.item():.4f}", psnr=f"{mse_to_psnr(mse):.2f}")
        if done % cfg["checkpoint_every"] == 0 and done < total:
            save_state(ckpt_path, state_dict(done))
            t_last = time.perf_counter()  # checkpoint I/O is not training time
        if budget is not None and seconds >= budget:
            print(f"[train] time budget of {budget} s reached at iteration {done}")
            break
    bar.close()
    final_step = step + 1 if total > start else start
    final = state_dict(final_step)
    save_state(ckpt_path, final)
    write_log(out_dir / "train_log.csv", rows)
    weights = {k: final[k] for k in ("model_name", "model_spec", "model", "step", "seconds",
                                     "near", "far", "background", "image_size", "fingerprint")}
    save_state(out_dir / "model.pt", weights)
    return {"iterations": final_step, "train_seconds": seconds, "model": model.name}


def _saved_step(path: Path) -> int | None:
    if not path.exists():
        return None
    return int(load_state(path)["step"])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments
    parser.add_argument("--data", required=True, help="Lego-style dataset folder (transforms_train.json)")
    parser.add_argument("--out", required=True, help="output folder: model.pt, train_log.csv, checkpoints/")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args
    summary = train(args.data, args.out, settings_from_args(args), progress=not args.no_progress)
    print(f"[train] {summary['iterations']} iterations in {summary['train_seconds']:.1f} s -> {args.out}")
