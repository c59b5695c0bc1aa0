"""Stage ``train``: a Lego-style dataset -> a trained radiance field.

Writes into ``out_dir``: ``model.pt`` (final weights + model spec), ``train_log.csv``
(iteration, seconds, loss, train PSNR, learning rate) and, while training runs,
``checkpoints/last.pt``, the resumable state. A rerun after an interruption continues from it
when it was written with the same settings; otherwise it starts over. A finished run removes it.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.profiler import (
    record_function,  # labels for bench/bench_profile.py; ~free when not profiling
)

from pipeline import PipelineError
from pipeline.checkpoint import load_state, model_from_state, pick_device, save_state
from pipeline.config import STAGE_KEYS, model_settings, training_steps
from pipeline.dataset import Split, load_split
from pipeline.io import atomic_file
from pipeline.metrics import mse_to_psnr
from pipeline.models import RadianceModel, build_model
from pipeline.progress import bar as progress_bar
from pipeline.provenance import runtime
from pipeline.rays import rays_from_pixels
from pipeline.render import sparse_depth_loss

STAGE = "train"
# lr: the rate of the optimizer's first parameter group (the fast model: its grids').
LOG_COLUMNS = ["iteration", "seconds", "loss", "train_psnr", "lr"]
# The settings that decide what training computes; a checkpoint made with others is not resumed
# (the device is not one: CPU and CUDA agree to rounding, and a run may resume on the other).
TRAINING_KEYS = tuple(key for key in STAGE_KEYS["train"] if key != "device")


def fingerprint(settings: dict) -> str:
    relevant = {k: settings.get(k) for k in TRAINING_KEYS}
    relevant["model_settings"] = model_settings(settings)
    relevant.pop("train", None)
    train = dict(settings["train"])
    # How often we log or checkpoint, or a time budget, does not change the trained weights; the
    # step count does (the learning rate decays over it), in whichever key it was given.
    for key in ("checkpoint_every", "log_every", "time_budget_s", "iterations"):
        train.pop(key, None)
    relevant["train"] = train
    relevant["steps"] = training_steps(settings)
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:16]


# train.batch_rays "auto": rays per step of a bounded scene (Lego) and of an unbounded one (a
# capture, whose rays cross the whole room). Measured on kitchen (2026-12-17, 2 cores), 3,000
# steps: 4,096 rays 853 s and 17.60 dB, 2,048 rays 851.5 s and 17.89 dB: the step's cost there
# is not in the rays (bench/bench_profile.py: ~12 samples a ray survive the mask and early stop,
# so the march and the whole-plane grid work dominate), so the smaller batch is kept for its score.
AUTO_BATCH_RAYS = {False: 4096, True: 2048}


def batch_size(setting, unbounded: bool) -> int:
    """Rays per step: ``train.batch_rays``, or for ``auto`` AUTO_BATCH_RAYS by the scene's kind."""
    return AUTO_BATCH_RAYS[bool(unbounded)] if setting == "auto" else int(setting)


def learning_rate(progress: float, lr: float, lr_final: float) -> float:
    """Exponential decay from ``lr`` at progress 0 to ``lr_final`` at progress 1."""
    return lr * (lr_final / lr) ** min(max(progress, 0.0), 1.0)


def training_progress(step: int, total: int, seconds: float, budget: float | None) -> float:
    """How far training is, in [0, 1]: by steps, or by time when a time budget ends it sooner
    (so a run stopped by its budget still finishes its learning-rate schedule)."""
    progress = step / max(total, 1)
    return max(progress, seconds / budget) if budget else progress


class RaySampler:
    """Random batches of rays drawn uniformly across all pixels of all training images.

    It draws from torch's global CPU generator, whose state the checkpoint carries (``rng``),
    so a resumed run draws the same batches as an uninterrupted one.
    """

    def __init__(self, split: Split, device: torch.device):
        self.split = split
        self.device = device
        self.pixels = split.images.reshape(-1, 3)
        self.n, self.h, self.w = len(split), split.height, split.width
        self.index: torch.Tensor | None = None  # (K,) pixels that may be drawn; None: all

    def restrict(self, keep) -> None:
        """Draw only pixels whose rays ``keep(origins, dirs) -> (R,) bool`` accepts (a model's
        ``keep_rays``: e.g. rays that miss its scene box give no gradient). None: all pixels."""
        if keep is None:
            self.index = None
            return
        kept = []
        v, u = torch.meshgrid(
            torch.arange(self.h, dtype=torch.float32) + 0.5,
            torch.arange(self.w, dtype=torch.float32) + 0.5,
            indexing="ij",
        )
        u, v = u.reshape(-1), v.reshape(-1)
        for i in range(self.n):  # one image at a time keeps memory at one image's rays
            origins, dirs = rays_from_pixels(u, v, self.split.K[i], self.split.c2w[i])
            mask = keep(origins.to(self.device), dirs.to(self.device)).cpu()
            kept.append(torch.nonzero(mask).squeeze(1) + i * self.h * self.w)
        index = torch.cat(kept)
        self.index = index if index.numel() > 0 else None

    def sample_depth(self, batch: int):
        """Rays through ``batch`` random sparse points of the split (its ``depth_points``) ->
        origins, directions, target colours (the pixel the point falls in), (B, 3) each, and the
        points' depths (B,), on the device; sets ``last_image`` like :meth:`sample`."""
        points = self.split.depth_points[torch.randint(0, self.split.depth_points.shape[0], (batch,))]
        img, u, v = points[:, 0].long(), points[:, 1], points[:, 2]
        col = u.long().clamp(0, self.w - 1)
        row = v.long().clamp(0, self.h - 1)
        self.last_image = img
        origins, dirs = rays_from_pixels(u, v, self.split.K[img], self.split.c2w[img])
        target = self.pixels[img * self.h * self.w + row * self.w + col]
        return origins.to(self.device), dirs.to(self.device), target.to(self.device), points[:, 3].to(self.device)

    def sample(self, batch: int):
        """-> origins (B, 3), directions (B, 3), target colours (B, 3), on the device."""
        if self.index is None:
            idx = torch.randint(0, self.n * self.h * self.w, (batch,))
        else:
            idx = self.index[torch.randint(0, self.index.shape[0], (batch,))]
        img, pix = idx // (self.h * self.w), idx % (self.h * self.w)
        self.last_image = img  # (B,) training image of each ray, for per-image models
        v, u = (pix // self.w).float() + 0.5, (pix % self.w).float() + 0.5
        origins, dirs = rays_from_pixels(u, v, self.split.K[img], self.split.c2w[img])
        return origins.to(self.device), dirs.to(self.device), self.pixels[idx].to(self.device)


def write_log(path: Path, rows: list[list[float]]) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(LOG_COLUMNS)
        writer.writerows(rows)


@dataclass
class TrainingRun:
    """What one training run carries between its phases (:func:`train`)."""

    settings: dict
    out_dir: Path
    device: torch.device
    split: Split
    model: RadianceModel
    sampler: RaySampler
    batch_rays: int
    depth_rays: int  # extra rays a step through the sparse points (0: no depth loss)
    near: torch.Tensor  # (batch_rays + depth_rays,)
    far: torch.Tensor
    background: float
    fingerprint: str
    total: int  # steps to train
    optimizer: torch.optim.Optimizer | None = None
    start: int = 0  # first step of this process (> 0 when resumed)
    seconds: float = 0.0  # training time so far, resumed parts included
    rows: list = field(default_factory=list)  # train_log.csv rows
    resumed_from: int | None = None

    @property
    def ckpt_path(self) -> Path:
        return self.out_dir / "checkpoints" / "last.pt"

    def state(self, step: int) -> dict:
        """The checkpoint of this run after ``step`` steps (resumable: optimizer and RNG too)."""
        model = self.model
        return {
            "model_name": model.name,
            "model_spec": model.spec(),
            "model": model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            **rng_state(self.device),
            "step": step,
            "runtime": runtime(self.device),
            "resumed_from": self.resumed_from,
            "seconds": self.seconds,
            "log": self.rows,
            "fingerprint": self.fingerprint,
            "near": self.split.near,
            "far": self.split.far,
            "background": self.settings["background"],
            "image_size": [self.split.height, self.split.width],
            # the full resolved settings, as JSON text (plain data for weights_only loading)
            "settings": json.dumps(self.settings, sort_keys=True),
        }


def train(data_dir: str | Path, out_dir: str | Path, settings: dict, *, progress: bool = True, on_log=None) -> dict:
    """Train ``settings["model"]`` on ``data_dir``'s train split; returns a summary dict.

    ``on_log(iteration, seconds, model)``, if given, runs at every log row (e.g. to evaluate a
    benchmark's fixed views); its own time is not counted as training time.
    """
    run = setup_run(Path(data_dir), Path(out_dir), settings)
    resume_or_start(run)
    final_step = train_loop(run, progress, on_log)
    save_results(run, final_step)
    return {
        "iterations": final_step,
        "train_seconds": run.seconds,
        "model": run.model.name,
        "resumed_from": run.resumed_from,
    }


def setup_run(data_dir: Path, out_dir: Path, settings: dict) -> TrainingRun:
    """The data, a fresh model (seeded) and the ray sampler of a run."""
    cfg = settings["train"]
    device = pick_device(settings["device"])
    split = load_split(
        data_dir, "train", settings["downscale"], settings["background"], settings["near"], settings["far"]
    )
    torch.manual_seed(settings["seed"])
    model = build_model(settings, split.aabb, scene=split).to(device)
    # Sparse depth (a capture's SfM points, see pipeline.transforms.sparse_depth): that many more
    # rays a step, through the points, whose weight in front of the point is penalised.
    depth_rays = cfg["depth_rays"] if split.depth_points is not None and cfg["depth_weight"] > 0 else 0
    batch_rays = batch_size(cfg["batch_rays"], split.unbounded)
    rays = batch_rays + depth_rays
    return TrainingRun(
        settings=settings,
        out_dir=out_dir,
        device=device,
        split=split,
        model=model,
        sampler=RaySampler(split, device),
        batch_rays=batch_rays,
        depth_rays=depth_rays,
        near=torch.full((rays,), split.near, device=device),
        far=torch.full((rays,), split.far, device=device),
        background=1.0 if settings["background"] == "white" else 0.0,
        fingerprint=fingerprint(settings),
        total=training_steps(settings),
    )


def resume_or_start(run: TrainingRun) -> None:
    """The optimizer, and the state of a checkpoint made with the same settings, if any."""
    resumed = None
    if run.ckpt_path.exists():
        state = load_state(run.ckpt_path)
        if state.get("fingerprint") == run.fingerprint and state["step"] <= run.total:
            resumed = state
        else:
            print(f"[train] {run.ckpt_path} was made with other settings; starting over")
    if resumed is not None:
        # Rebuilt from the checkpoint's spec: a model whose grids grew has other shapes than a
        # fresh one from the settings.
        run.model = model_from_state(resumed, run.ckpt_path).to(run.device)
    # Fused Adam: one kernel over all tensors (on 2 CPU cores 1.7 ms a step for the grown
    # TensoRF's 4 million parameters, against 8.4 ms for the per-tensor loop).
    run.optimizer = torch.optim.Adam(run.model.param_groups(run.settings["train"]["lr"]), fused=True)
    if resumed is not None:
        run.optimizer.load_state_dict(resumed["optimizer"])
        restore_rng(resumed, run.device)
        run.start, run.seconds, run.rows = resumed["step"], resumed["seconds"], resumed["log"]
        run.resumed_from = run.start
        print(f"[train] resuming from {run.ckpt_path} at iteration {run.start}")
        warn_if_runtime_differs(resumed.get("runtime"), runtime(run.device))
    run.sampler.restrict(run.model.keep_rays)


def train_loop(run: TrainingRun, progress: bool, on_log) -> int:
    """Steps ``run.start`` … ``run.total`` − 1 (or until the opt-in time budget ends), with log
    rows and checkpoints on schedule; returns the number of steps done."""
    cfg = run.settings["train"]
    budget = cfg["time_budget_s"]
    bar = training_bar(run, budget, progress)
    step = run.start
    t_last = time.perf_counter()
    lr_final = cfg["lr"] * run.model.lr_decay(cfg)
    for step in range(run.start, run.total):
        lr = learning_rate(training_progress(step, run.total, run.seconds, budget), cfg["lr"], lr_final)
        loss, mse = train_step(run, step, lr)
        now = time.perf_counter()
        run.seconds += now - t_last
        t_last = now
        done = step + 1
        bar.update(min(run.seconds, budget) - bar.n if budget is not None else 1)
        if done % cfg["log_every"] == 0 or done == run.total:
            run.rows.append([done, round(run.seconds, 3), loss, mse_to_psnr(mse), run.optimizer.param_groups[0]["lr"]])
            bar.set_postfix(it=done, loss=f"{loss:.4f}", psnr=f"{mse_to_psnr(mse):.2f}")
            if on_log is not None:
                on_log(done, run.seconds, run.model)
                t_last = time.perf_counter()  # the callback's time is not training time
        if done % cfg["checkpoint_every"] == 0 and done < run.total:
            check_finite(run.model, done, run.ckpt_path)
            save_state(run.ckpt_path, run.state(done))
            t_last = time.perf_counter()  # checkpoint I/O is not training time
        if budget is not None and run.seconds >= budget:
            bar.write(f"[train] time budget of {budget} s reached at iteration {done}")
            break
    bar.close()
    return step + 1 if run.total > run.start else run.start


def training_bar(run: TrainingRun, budget: float | None, progress: bool):
    """Progress by steps, or under a time cap by training seconds (so its ETA is the cap's end;
    an iteration bar would show the hours that a large step count would take)."""
    if budget is None:
        return progress_bar(total=run.total, initial=run.start, desc="train", disable=not progress)
    return progress_bar(
        total=float(budget),
        initial=min(run.seconds, budget),
        desc="train",
        disable=not progress,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s of the time budget"
        " [{elapsed}<{remaining}{postfix}]",
    )


def train_step(run: TrainingRun, step: int, lr: float) -> tuple[float, float]:
    """One optimizer step at learning rate ``lr``; returns (loss, batch MSE) as floats."""
    cfg, model, sampler = run.settings["train"], run.model, run.sampler
    for group in run.optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
    with record_function("train.sample_rays"):
        origins, dirs, target = sampler.sample(run.batch_rays)
        image = sampler.last_image
        if run.depth_rays:
            d_origins, d_dirs, d_target, d_depth = sampler.sample_depth(run.depth_rays)
            origins, dirs, target = (
                torch.cat([origins, d_origins]),
                torch.cat([dirs, d_dirs]),
                torch.cat([target, d_target]),
            )
            image = torch.cat([image, sampler.last_image])
    extra = {"image_index": image.to(run.device)} if getattr(model, "per_image", False) else {}
    out = model(
        origins, dirs, run.near, run.far, num_samples=cfg["samples"], perturb=True, background=run.background, **extra
    )
    loss = model.loss(out, target)
    if run.depth_rays:
        loss = (
            loss
            + cfg["depth_weight"]
            * sparse_depth_loss(
                out["weights"][-run.depth_rays :], out["t"][-run.depth_rays :], d_depth, cfg["depth_margin"]
            ).mean()
        )
    if not torch.isfinite(loss):
        raise PipelineError(
            STAGE,
            f"the loss became {loss.item()} at iteration {step + 1}; "
            f"last good checkpoint: {_last_good(run.ckpt_path)}. "
            "Lower train.lr or check the data; nothing was saved from this run.",
        )
    run.optimizer.zero_grad(set_to_none=True)
    with record_function("train.backward"):
        loss.backward()
    with record_function("train.optimizer"):
        run.optimizer.step()
    if model.after_step(step, run.optimizer):
        sampler.restrict(model.keep_rays)  # the model's box changed: re-filter the training rays
    log_due = (step + 1) % cfg["log_every"] == 0 or step + 1 == run.total
    # .item() synchronises a GPU: only when a log row needs the figures.
    mse = torch.mean((out["rgb"].detach() - target) ** 2).item() if log_due else float("nan")
    return (loss.item() if log_due else float("nan")), mse


def save_results(run: TrainingRun, final_step: int) -> None:
    """model.pt and train_log.csv; the resumable checkpoint goes."""
    check_finite(run.model, final_step, run.ckpt_path)
    final = run.state(final_step)
    write_log(run.out_dir / "train_log.csv", run.rows)
    weights = {
        k: final[k]
        for k in (
            "model_name",
            "model_spec",
            "model",
            "step",
            "seconds",
            "near",
            "far",
            "runtime",
            "resumed_from",
            "background",
            "image_size",
            "fingerprint",
            "settings",
        )
    }
    save_state(run.out_dir / "model.pt", weights)
    # The resumable state is for unfinished runs only: once model.pt exists it goes, so a
    # forced rerun (snakemake --forcerun train) trains afresh instead of "resuming" at the end.
    run.ckpt_path.unlink(missing_ok=True)


def rng_state(device: torch.device) -> dict:
    """The generators training draws from: the CPU one (ray batches; on a CPU also the model's
    sample jitter) and, on CUDA, every GPU's (the jitter there). Byte tensors, weights_only-safe."""
    cuda = torch.cuda.get_rng_state_all() if device.type == "cuda" else []
    return {"rng": torch.get_rng_state(), "cuda_rng": cuda}


def restore_rng(state: dict, device: torch.device) -> None:
    """Put back what :func:`rng_state` saved (a checkpoint from a CPU run has no CUDA state:
    :func:`warn_if_runtime_differs` says so as a device change)."""
    torch.set_rng_state(state["rng"])
    if device.type == "cuda":
        for index, gpu_state in enumerate(state.get("cuda_rng", [])[: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(gpu_state, index)


def warn_if_runtime_differs(saved: dict | None, now: dict) -> None:
    """Say when the resumed part runs under other threads, device or torch than the first part
    (it still resumes, but the weights will not equal an uninterrupted run's bit for bit)."""
    keys = ("torch", "device", "threads", "cpu_capability", "cuda", "cudnn")
    changed = [f"{k} {saved.get(k)} -> {now[k]}" for k in keys if saved is not None and saved.get(k) != now[k]]
    if changed:
        print(
            f"[train] note: resuming under another runtime ({', '.join(changed)}); the result can "
            "differ from an uninterrupted run in the last bits"
        )


def _last_good(path: Path) -> str:
    return f"{path} (iteration {int(load_state(path)['step'])})" if path.exists() else "none"


def check_finite(model: torch.nn.Module, step: int, ckpt_path: Path) -> None:
    """Refuse to save weights holding NaN or inf (they would poison every resume)."""
    bad = [name for name, p in model.named_parameters() if not torch.isfinite(p).all()]
    if bad:
        raise PipelineError(
            STAGE,
            f"weights {', '.join(bad[:3])} became NaN or infinite by iteration {step}; "
            f"not saving them. Last good checkpoint: {_last_good(ckpt_path)}. "
            "Lower train.lr.",
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments, add_threads_argument

    parser.add_argument("--data", required=True, help="Lego-style dataset folder (transforms_train.json)")
    parser.add_argument("--out", required=True, help="output folder: model.pt, train_log.csv, checkpoints/")
    add_threads_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args, use_threads

    use_threads(args)
    summary = train(args.data, args.out, settings_from_args(args), progress=not args.no_progress)
    resumed = f" (resumed from iteration {summary['resumed_from']})" if summary["resumed_from"] is not None else ""
    print(f"[train] {summary['iterations']} iterations in {summary['train_seconds']:.1f} s{resumed} -> {args.out}")
