"""Stage ``render_video``: a trained model -> a video of novel views along ``evaluate.path``.

Writes ``results/video/<scene>/`` as one unit (built in a temporary folder, then renamed):
``video.mp4`` (H.264; an orbit, the capture's own path or a nerfstudio camera_path.json) and
``video.json`` (what it shows: the path, frames, fps, size, seconds a frame). A stage of its own,
as nerfstudio's ``ns-render`` beside ``ns-eval``: a new camera path or frame count renders the
video again without scoring the test views again, and the scores' stage times the scoring alone.
With ``evaluate.video_frames: 0`` only video.json is written (``frames`` 0).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from pipeline import __version__, camera_path
from pipeline.checkpoint import load_state, model_from_state, pick_device
from pipeline.dataset import read_split
from pipeline.evaluate import load_test_split, render_options
from pipeline.io import atomic_dir, to_uint8, write_json
from pipeline.progress import bar
from pipeline.records import VIDEO_RECORD, check_video
from pipeline.render import render_image

STAGE = "render_video"
VIDEO_NAME = "video.mp4"


def render_video(
    model_path: str | Path, data_dir: str | Path, out_dir: str | Path, settings: dict, *, progress: bool = True
) -> dict:
    """Render ``evaluate.video_frames`` views along ``evaluate.path`` into ``out_dir``; returns
    video.json's content."""
    cfg = settings["evaluate"]
    device = pick_device(settings["device"])
    state = load_state(Path(model_path))
    model = model_from_state(state, model_path).to(device).eval()
    split = load_test_split(data_dir, settings, state, STAGE)
    with atomic_dir(out_dir) as tmp:
        record = {"frames": 0, "path": None, "fps": None, "size": None, "render_seconds_per_frame": None}
        if cfg["video_frames"] > 0:
            cameras = video_cameras(cfg, split, data_dir, settings["downscale"])
            seconds = write_video(tmp / VIDEO_NAME, model, split, cameras, render_options(settings, device), progress)
            record = {
                "frames": len(cameras["poses"]),
                "path": cameras["path"],
                "fps": cameras["fps"],
                "size": [cameras["height"], cameras["width"]],
                "render_seconds_per_frame": seconds,
            }
        record["pipeline_version"] = __version__
        write_json(tmp / VIDEO_RECORD, check_video(record, tmp / VIDEO_RECORD, STAGE, writing=True))
    return record


def video_scale(setting, downscale: int) -> float:
    """The video's size relative to the scored views (``evaluate.video_scale``); ``auto``: the
    stored frames' size, undoing ``downscale`` (a capture scored at half size still gets a
    full-size video)."""
    return float(downscale) if setting == "auto" else float(setting)


def video_cameras(cfg: dict, split, data_dir: str | Path, downscale: int = 1) -> dict:
    """The cameras of the video (``evaluate.path``, see :mod:`pipeline.camera_path`): ``path``
    (what was rendered), ``poses`` (F, 4, 4), ``K`` (F, 3, 3), ``height``, ``width``, ``fps``,
    at ``evaluate.video_scale`` × the scored views' size."""
    choice = camera_path.choose_path(cfg["path"], split.unbounded)
    scale = video_scale(cfg["video_scale"], downscale)
    height, width = max(2, round(split.height * scale)), max(2, round(split.width * scale))
    K = split.K[0].numpy().astype(np.float64).copy()
    K[0] *= width / split.width  # as the loader scales K with its images
    K[1] *= height / split.height
    frames, fps = cfg["video_frames"], float(cfg["video_fps"])
    if choice == "orbit":
        poses, Ks = camera_path.orbit(split.c2w[:, :3, 3].numpy(), K, frames, cfg["video_elevation_deg"])
    elif choice == "capture":
        poses, Ks = camera_path.along_capture(capture_cameras(data_dir), K, frames)
    else:
        poses, Ks, width, file_fps = camera_path.read_camera_path(choice, height)
        fps = file_fps or fps
    return {"path": choice, "poses": poses, "K": Ks, "height": height, "width": width, "fps": fps}


def capture_cameras(data_dir: str | Path) -> np.ndarray:
    """(N, 4, 4) every camera of the train and test splits, in capture (file name) order."""
    named = {}
    for split_name in ("train", "test"):
        cams = read_split(data_dir, split_name)
        for frame, c2w in zip(cams.frames, cams.c2w):
            named[str(frame.get("file_path"))] = c2w
    return np.stack([named[k] for k in sorted(named)])


def write_video(path: Path, model, split, cameras: dict, render: dict, progress: bool = True) -> float:
    """Render ``cameras`` (:func:`video_cameras`) into an H.264 video; returns the seconds a
    frame took to render."""
    frames, seconds = [], []
    for c2w, K in bar(list(zip(cameras["poses"], cameras["K"])), desc="video", disable=not progress):
        t0 = time.perf_counter()
        out = render_image(
            model,
            cameras["height"],
            cameras["width"],
            torch.from_numpy(K).float(),
            torch.from_numpy(c2w).float(),
            split.near,
            split.far,
            **render,
        )
        seconds.append(time.perf_counter() - t0)
        frames.append(to_uint8(out["rgb"].numpy()))
    # H.264 wants even sizes; pad by edge replication rather than resample.
    h, w = frames[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    frames = [np.pad(f, pad, mode="edge") for f in frames]
    iio.imwrite(path, np.stack(frames), fps=cameras["fps"], codec="libx264", macro_block_size=1)
    return float(np.mean(seconds))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_model_stage_arguments

    add_model_stage_arguments(
        parser,
        "Lego-style dataset folder (its test cameras place the orbit)",
        "folder to write video.mp4 and video.json in (replaced as a whole)",
    )


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import start_model_stage

    settings = start_model_stage(args, STAGE)
    record = render_video(args.model, args.data, args.out, settings, progress=not args.no_progress)
    if record["frames"]:
        print(f"[{STAGE}] {record['frames']} frames along the {record['path']} path -> {Path(args.out) / VIDEO_NAME}")
    else:
        print(f"[{STAGE}] evaluate.video_frames is 0: no video, {Path(args.out) / VIDEO_RECORD} says so")
