"""Stage ``extract_frames``: a video (or a folder of photos) -> sharp, evenly spaced frames.

Video: the clip is streamed once with OpenCV (only the current frame and, per time window,
the sharpest frame so far are in memory). It is split into ``frames.target`` equal windows
by frame index; each window keeps its sharpest frame (variance of the Laplacian at output
size), which is written as soon as the window closes. Afterwards a window whose best frame
is far blurrier than its neighbours' (below ``frames.blur_ratio`` × their median) is dropped:
SfM registers such frames badly and NeRF learns their blur. Rotation metadata is applied
(OpenCV auto-orientation), so portrait phone videos come out upright.

Photos: every readable photo is kept under its own stem (``IMG_0042.jpg`` ->
``IMG_0042.png``), EXIF orientation applied, so a frame can be traced back to its photo
through every later stage. HEIC/HEIF (an iPhone's default) is read with pillow-heif; a photo
that embeds a colour profile other than sRGB (an iPhone's Display P3) is converted to sRGB,
since training and scoring take pixel values as sRGB.

Outputs: ``<out>/frame_00000.png`` ... (PNG: lossless and bit-identical run to run) and a
report ``frames.json`` describing every candidate frame (source index, time, sharpness,
kept or why not). Both are written atomically; the report last.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import math
import re
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline import PipelineError
from pipeline.io import atomic_dir, write_json
from pipeline.records import (
    FRAME_BLURRY,
    FRAME_PHOTO,
    FRAME_SHARPER_IN_WINDOW,
    FRAME_SHARPEST,
    FRAME_UNREADABLE,
    FramesRecord,
)

STAGE = "extract_frames"

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v")
# Transfer functions of HDR video as ffmpeg names them: HLG (iPhone HDR video) and PQ (HDR10).
HDR_TRANSFERS = ("arib-std-b67", "smpte2084")
HEIF_SUFFIXES = (".heic", ".heif")
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", *HEIF_SUFFIXES)
# Raw formats cameras produce: named in the error so the user can convert them.
UNSUPPORTED_PHOTO_SUFFIXES = (".dng", ".raw", ".cr2", ".nef", ".arw")
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]
# The written frames carry no EXIF, so COLMAP cannot read a focal length from them: the photos'
# FocalLengthIn35mmFilm (EXIF sub-IFD tag 0xA405) goes to sfm through frames.json instead.
EXIF_IFD, EXIF_FOCAL_35MM = 0x8769, 0xA405
FOCAL_AGREEMENT = 0.01

# frames.min_frames: auto, the fewest frames the later stages can use: to_transforms holds out
# every TEST_EVERY-th frame (transforms.test_every's default) as a test view, and a
# radiance field needs MIN_TRAIN_VIEWS views or so to train on; SfM itself registers as few as 2.
TEST_EVERY = 8
MIN_TRAIN_VIEWS = 7


# ----------------------------------------------------------------------------- inputs


def find_capture(scene_dir: str | Path) -> Path:
    """The capture of a scene folder: ``video.{mp4,mov,m4v}`` (any case) or ``photos/``.

    Returns ``<scene_dir>/video.mp4`` when there is neither, so that Snakemake reports that
    file as the missing input (or makes it, for the demo scene). Raises PipelineError when
    the choice is ambiguous.
    """
    scene_dir = Path(scene_dir)
    videos = (
        sorted(
            p
            for p in scene_dir.glob("*")
            if p.is_file() and p.stem.lower() == "video" and p.suffix.lower() in VIDEO_SUFFIXES
        )
        if scene_dir.is_dir()
        else []
    )
    photos = scene_dir / "photos"
    if len(videos) > 1 or (videos and photos.is_dir()):
        found = [p.name for p in videos] + (["photos/"] if photos.is_dir() else [])
        raise PipelineError(
            STAGE,
            f"{scene_dir} holds several captures ({', '.join(found)}): "
            "keep one video.mp4/.mov/.m4v or one photos/ folder",
        )
    if videos:
        return videos[0]
    if photos.is_dir():
        return photos
    return scene_dir / "video.mp4"


def minimum_frames(setting) -> tuple[int, str]:
    """(the fewest frames accepted, why) for ``frames.min_frames`` (an integer, or ``auto``).

    >>> minimum_frames("auto")[0]
    8
    """
    if setting != "auto":
        return int(setting), f"frames.min_frames is {setting}"
    n = MIN_TRAIN_VIEWS
    while n - math.ceil(n / TEST_EVERY) < MIN_TRAIN_VIEWS:
        n += 1
    return n, (
        f"the later stages need {n}: every {TEST_EVERY}th frame becomes a test view "
        f"(transforms.test_every) and training needs {MIN_TRAIN_VIEWS} views or more "
        "(frames.min_frames: auto)"
    )


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a grayscale uint8 image: higher is sharper."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def resize_to_max_side(image: np.ndarray, max_side: int) -> np.ndarray:
    """Shrink (never enlarge) so that the longer side is at most ``max_side`` (area interpolation)."""
    h, w = image.shape[:2]
    scale = max_side / max(h, w)
    if scale >= 1.0:
        return image
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _measure(image: np.ndarray) -> tuple[float, float]:
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return sharpness(gray), float(gray.std())


# ----------------------------------------------------------------------------- video


def _open_video(video: Path) -> cv2.VideoCapture:
    if not video.exists():
        raise PipelineError(
            STAGE,
            f"video {video} does not exist: put your clip at "
            f"data/<scene>/video.mp4 (or .mov/.m4v) or photos in data/<scene>/photos/",
        )
    if not video.is_file():
        raise PipelineError(STAGE, f"{video} is not a file")
    cap = cv2.VideoCapture(str(video), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise PipelineError(
            STAGE,
            f"cannot open {video} as a video: it is not a video file, or it was cut "
            "off before its index was written (re-export or re-copy the clip from "
            "the phone; MP4/MOV with H.264 or HEVC works)",
        )
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)  # portrait phone clips come out upright
    return cap


def ffmpeg_exe() -> str:
    """The ffmpeg binary imageio-ffmpeg ships (built with zscale and tonemap)."""
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


_COLOUR = re.compile(r"Video: .*?, (\w+)\((\w+)(?:, (\w+)/(\w+)/([\w-]+))?")


def video_colour(video: Path) -> dict:
    """The colour description of the first video stream, as ffmpeg reads it from the container:
    ``pix_fmt``, ``range``, ``matrix``, ``primaries``, ``transfer`` (None where untagged) and
    ``hdr``: an HLG (``arib-std-b67``, iPhone HDR video) or PQ (``smpte2084``) transfer."""
    run = subprocess.run(
        [ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(video)], capture_output=True, text=True
    )  # exits 1: no output named
    m = _COLOUR.search(run.stderr)
    info = dict(zip(("pix_fmt", "range", "matrix", "primaries", "transfer"), m.groups() if m else (None,) * 5))
    info["hdr"] = info["transfer"] in HDR_TRANSFERS
    return info


def tone_map_to_sdr(video: Path, out: Path, max_side: int) -> None:
    """Write ``out``: ``video`` (HDR) in SDR BT.709, its longer side at most ``max_side``, every
    frame kept, rotation applied. Linear light at 100 nits nominal, then BT.2020 -> BT.709
    primaries and ffmpeg's ``mobius`` tone curve, linear up to 0.9 and highlights compressed
    smoothly above (SDR white stays white; an SDR clip round-tripped through HLG comes back
    within 16.6 grey levels on average, against 28.9 with mobius's default 0.3 and 53.3 with
    hable), then the BT.709 transfer."""
    fit = f"scale='if(gte(iw,ih),min(iw,{max_side}),-2)':'if(gte(iw,ih),-2,min(ih,{max_side}))':flags=area"
    chain = (
        f"{fit},zscale=t=linear:npl=100,format=gbrpf32le,zscale=p=bt709,tonemap=mobius:param=0.9:desat=0,"
        "zscale=t=bt709:m=bt709:r=tv,format=yuv420p"
    )
    run = subprocess.run(
        [
            ffmpeg_exe(),
            "-hide_banner",
            "-loglevel",
            "error",
            "-nostdin",
            "-y",
            "-i",
            str(video),
            "-map",
            "0:v:0",
            "-fps_mode",
            "passthrough",
            "-vf",
            chain,
            "-c:v",
            "libx264",
            "-crf",
            "12",
            "-preset",
            "veryfast",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    if run.returncode != 0 or not out.is_file():
        raise PipelineError(
            STAGE,
            f"{video} is HDR video and tone-mapping it to SDR failed "
            f"({run.stderr.strip()[-300:]}): export the clip in SDR (iPhone: Settings > "
            "Camera > Record Video > HDR Video off) or convert it with ffmpeg's zscale "
            "and tonemap filters",
        )


def _count_frames(video: Path) -> int:
    """Frame count by decoding, for containers whose header does not say."""
    cap = _open_video(video)
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def blurry_windows(sharp: list[float], ratio: float, neighbours: int) -> list[bool]:
    """Per window: is its best sharpness below ``ratio`` × the median of its ±``neighbours`` windows?

    >>> blurry_windows([100, 90, 10, 95, 100], ratio=0.35, neighbours=2)
    [False, False, True, False, False]
    """
    out = []
    for i, s in enumerate(sharp):
        nb = sharp[max(0, i - neighbours) : i] + sharp[i + 1 : i + 1 + neighbours]
        out.append(bool(ratio > 0 and nb and s < ratio * float(np.median(nb))))
    return out


def extract_video_frames(
    video: str | Path, out_dir: str | Path, report_path: str | Path, settings: dict, progress: bool = True
) -> dict:
    """Extract sharp, evenly spaced frames of ``video`` into ``out_dir``; returns the report.

    ``settings`` is the ``frames`` config section (target, max_side, blur_ratio,
    blur_neighbours, min_frames: an integer or ``auto``, see :func:`minimum_frames`). An HDR
    clip (HLG or PQ, see :func:`video_colour`) is first tone-mapped into a temporary SDR copy
    (:func:`tone_map_to_sdr`): decoded as it is, its frames come out grey and washed out.
    """
    video = Path(video)
    t0 = time.perf_counter()
    probe = _open_video(video)
    rotation = float(probe.get(cv2.CAP_PROP_ORIENTATION_META))  # the SDR copy comes upright, untagged
    probe.release()
    colour = video_colour(video)
    if not colour["hdr"]:
        return _select_frames(
            video,
            video,
            Path(out_dir),
            Path(report_path),
            settings,
            progress,
            {**colour, "tone_mapped": False},
            rotation,
            t0,
        )
    print(f"[{STAGE}] {video} is HDR video ({colour['transfer']}, {colour['primaries']}): tone-mapping it to SDR")
    with tempfile.TemporaryDirectory(prefix="video2nerf_sdr_") as tmp:
        sdr = Path(tmp) / "sdr.mkv"
        tone_map_to_sdr(video, sdr, settings["max_side"])
        return _select_frames(
            sdr,
            video,
            Path(out_dir),
            Path(report_path),
            settings,
            progress,
            {**colour, "tone_mapped": "mobius 0.9, BT.709"},
            rotation,
            t0,
        )


@dataclasses.dataclass
class _Decoded:
    """What one pass over a clip gave (:func:`_pick_sharpest`)."""

    header_count: int  # the container's frame count (0: it does not say)
    fps: float
    candidates: list[dict] = dataclasses.field(default_factory=list)  # per decoded frame: frames.json's "frames"
    window_best: dict[int, dict] = dataclasses.field(default_factory=dict)  # window -> its sharpest candidate (a copy)
    size: tuple[int, int] | None = None  # (w, h) of the frames as written

    @property
    def frames_read(self) -> int:
        return len(self.candidates)

    @property
    def truncated(self) -> bool:
        """Far fewer frames decoded than the header says (a clip cut off while copying)."""
        return self.header_count > 0 and self.frames_read < self.header_count - max(2, self.header_count // 100)


def _select_frames(
    decoded: Path,
    video: Path,
    out_dir: Path,
    report_path: Path,
    settings: dict,
    progress: bool,
    colour: dict,
    rotation: float,
    t0: float,
) -> dict:
    """The frame selection of :func:`extract_video_frames` on ``decoded`` (``video`` itself, or
    its SDR copy); messages and the report name ``video``."""
    cap, clip, total = _open_counted(decoded)
    windows = max(1, min(settings["target"], total))
    with atomic_dir(out_dir) as tmp:
        _pick_sharpest(cap, clip, tmp, settings["max_side"], windows, total, progress)
        _check_decoded(video, clip)
        names, dropped_blurry = _drop_blurry_windows(tmp, clip.window_best, settings)
        _label_candidates(clip, names, settings["blur_ratio"])
        _require_frames(video, clip, len(names), settings["min_frames"])
        report = _video_report(video, clip, len(names), len(dropped_blurry), rotation, colour, settings, windows, t0)
        FramesRecord.from_json(report, report_path, STAGE, writing=True)
    write_json(report_path, report)
    if clip.truncated:
        print(
            f"[{STAGE}] warning: {video} is truncated ({clip.frames_read} of {clip.header_count} frames decoded); "
            f"using what could be read"
        )
    print(
        f"[{STAGE}] {len(names)} frames of {clip.frames_read} -> {out_dir} ({len(dropped_blurry)} blurry windows "
        "dropped)"
    )
    return report


def _open_counted(decoded: Path) -> tuple[cv2.VideoCapture, _Decoded, int]:
    """The opened clip, its header facts, and its frame count (decoded when the header has none)."""
    cap = _open_video(decoded)
    header_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 0.0
    total = header_count if header_count > 0 else _count_frames(decoded)
    return cap, _Decoded(header_count, fps), total


def _decoded_frames(cap: cv2.VideoCapture, fps: float):
    """(index, BGR frame (H, W, 3), seconds) of each frame, until the clip ends or a frame is
    not colour."""
    index = 0
    while True:
        ok, frame = cap.read()
        if not ok or frame is None or frame.ndim != 3:
            return
        # Container timestamps follow variable frame rates; some backends report 0: use fps.
        timestamp = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if timestamp <= 0 and index > 0 and fps > 0:
            timestamp = index / fps
        yield index, frame, timestamp
        index += 1


def _pick_sharpest(
    cap: cv2.VideoCapture, clip: _Decoded, tmp: Path, max_side: int, windows: int, total: int, progress: bool
) -> None:
    """Stream the clip once into ``clip``: every frame measured, and per window its sharpest
    (ties: the earlier) written to ``tmp/w_<window>.png`` as soon as the window closes, so
    only the current frame and one window's best are in memory."""
    from pipeline.progress import bar as progress_bar

    best = None  # the current window's sharpest so far: (candidate, pixels, unrounded sharpness)
    decoding = progress_bar(total=total, desc=f"{STAGE}: decode", unit="frame", disable=not progress)
    for index, frame, timestamp in _decoded_frames(cap, clip.fps):
        if index >= total:  # the header undercounted: later frames join the last window
            total = index + 1
        small = resize_to_max_side(frame, max_side)
        clip.size = small.shape[1], small.shape[0]
        sharp, contrast = _measure(small)
        window = min(windows - 1, index * windows // max(total, 1))
        cand = {
            "index": index,
            "time_s": round(timestamp, 4),
            "window": window,
            "sharpness": round(sharp, 3),
            "contrast": round(contrast, 3),
        }
        clip.candidates.append(cand)
        if best is not None and best[0]["window"] != window:
            _close_window(tmp, best, clip.window_best)
            best = None
        if best is None or sharp > best[2]:
            best = (cand, small, sharp)
        decoding.update(1)
    decoding.close()
    cap.release()
    if best is not None:
        _close_window(tmp, best, clip.window_best)


def _close_window(tmp: Path, best: tuple[dict, np.ndarray, float], window_best: dict[int, dict]) -> None:
    cand, image, _ = best
    cv2.imwrite(str(tmp / f"w_{cand['window']:05d}.png"), image, PNG_PARAMS)
    window_best[cand["window"]] = dict(cand)  # as it was measured, before the labels are added


def _check_decoded(video: Path, clip: _Decoded) -> None:
    if clip.frames_read == 0:
        raise PipelineError(
            STAGE, f"{video} contains no decodable frames (an empty or damaged clip): record or export it again"
        )


def _drop_blurry_windows(tmp: Path, window_best: dict[int, dict], settings: dict) -> tuple[dict[int, str], set[int]]:
    """Name the kept windows' frames ``frame_<k>.png`` in order and delete the blurry ones;
    returns (window -> file name of the kept, the dropped windows)."""
    order = sorted(window_best)
    blurry = blurry_windows(
        [window_best[w]["sharpness"] for w in order], settings["blur_ratio"], settings["blur_neighbours"]
    )
    kept_windows = [w for w, b in zip(order, blurry) if not b]
    dropped_blurry = {w for w, b in zip(order, blurry) if b}
    names = {}
    for k, w in enumerate(kept_windows):
        names[w] = f"frame_{k:05d}.png"
        (tmp / f"w_{w:05d}.png").rename(tmp / names[w])
    for w in dropped_blurry:
        (tmp / f"w_{w:05d}.png").unlink()
    return names, dropped_blurry


def _label_candidates(clip: _Decoded, names: dict[int, str], blur_ratio: float) -> None:
    """Add to each candidate whether it was kept, its file, and why (sentence and code)."""
    chosen = {clip.window_best[w]["index"]: w for w in sorted(clip.window_best)}
    for cand in clip.candidates:
        w = cand["window"]
        if chosen.get(cand["index"]) == w and w in names:
            cand.update(kept=True, file=names[w], reason="sharpest in its window", reason_code=FRAME_SHARPEST)
        elif chosen.get(cand["index"]) == w:
            cand.update(
                kept=False,
                reason=f"sharpest in its window but blurry: below {blur_ratio} x the median of its neighbours",
                reason_code=FRAME_BLURRY,
            )
        else:
            cand.update(
                kept=False, reason="a sharper frame in the same window was kept", reason_code=FRAME_SHARPER_IN_WINDOW
            )


def _require_frames(video: Path, clip: _Decoded, kept: int, min_frames) -> None:
    least, reason = minimum_frames(min_frames)
    if kept < least:
        why = (
            f"{video} is truncated: only {clip.frames_read} of its {clip.header_count} frames could be decoded"
            if clip.truncated
            else f"{video} has {clip.frames_read} frames"
        )
        raise PipelineError(
            STAGE,
            f"{why}, giving {kept} usable frames; at least {least} are needed "
            f"({reason}). Record a longer clip (or re-copy a damaged one)",
        )


def _video_report(
    video: Path,
    clip: _Decoded,
    kept: int,
    dropped_blurry: int,
    rotation: float,
    colour: dict,
    settings: dict,
    windows: int,
    t0: float,
) -> dict:
    """frames.json of a video (the keys of pipeline.records.FramesRecord)."""
    return {
        "stage": STAGE,
        "source": {
            "kind": "video",
            "path": str(video),
            "fps": clip.fps,
            "header_frame_count": clip.header_count,
            "frames_read": clip.frames_read,
            "truncated": clip.truncated,
            "rotation_deg": rotation,
            "colour": colour,
        },
        "settings": dict(settings),
        "summary": {
            "windows": windows,
            "kept": kept,
            "dropped_blurry": dropped_blurry,
            "empty_windows": windows - len(clip.window_best),
            "size": list(clip.size),
            "seconds": round(time.perf_counter() - t0, 3),
        },
        "frames": clip.candidates,
    }


# ----------------------------------------------------------------------------- photos


def _colour_profile(image) -> tuple[object | None, str | None]:
    """(the embedded ICC profile, its description) of a PIL image, or (None, None) without one."""
    from PIL import ImageCms

    icc = image.info.get("icc_profile")
    if not icc:
        return None, None
    try:
        profile = ImageCms.ImageCmsProfile(io.BytesIO(icc))
        return profile, ImageCms.getProfileDescription(profile).strip()
    except (OSError, ImageCms.PyCMSError):
        return None, "unreadable colour profile (taken as sRGB)"


def _exif_focal_35mm(image) -> float | None:
    """An open PIL image's EXIF FocalLengthIn35mmFilm in mm (phones write it), or None."""
    try:
        value = image.getexif().get_ifd(EXIF_IFD).get(EXIF_FOCAL_35MM)
        return float(value) if value and float(value) > 0 else None
    except (TypeError, ValueError, OSError):
        return None


def focal_prior(entries: list[dict]) -> tuple[float | None, str]:
    """(initial focal length in px for SfM, why) from the kept photos' ``exif_focal_px``: their
    median when every kept photo has one and they agree within FOCAL_AGREEMENT (one shared
    camera: photos zoomed differently give none)."""
    values = [e.get("exif_focal_px") for e in entries if e.get("kept")]
    if not values or any(v is None for v in values):
        return None, "not every photo carries an EXIF 35 mm focal length: COLMAP starts from 1.2 x the longer side"
    if max(values) > min(values) * (1 + FOCAL_AGREEMENT):
        return None, (
            f"the photos' EXIF focal lengths differ ({min(values):.0f}-{max(values):.0f} px: zoomed): "
            "COLMAP starts from 1.2 x the longer side"
        )
    return float(np.median(values)), (
        "EXIF FocalLengthIn35mmFilm of the photos (focal / 35 mm x the longer side, as COLMAP reads it)"
    )


def read_photo(path: Path) -> tuple[np.ndarray | None, str, float | None]:
    """(8-bit BGR image upright by its EXIF orientation, in sRGB, or None if unreadable; how
    its colours were taken; its EXIF 35 mm focal length or None), from one opening. HEIC/HEIF
    and photos with a colour profile other than sRGB go through Pillow (pillow-heif,
    LittleCMS); the rest through OpenCV, which also turns them upright."""
    from PIL import Image, ImageCms, ImageOps, UnidentifiedImageError

    heif = path.suffix.lower() in HEIF_SUFFIXES
    if heif:
        import pillow_heif

        pillow_heif.register_heif_opener()
    try:
        with Image.open(path) as image:
            profile, described = _colour_profile(image)
            f35 = _exif_focal_35mm(image)
            if not heif and (profile is None or "srgb" in described.lower()):
                return cv2.imread(str(path), cv2.IMREAD_COLOR), described or "sRGB (no profile)", f35
            if image.mode not in ("1", "L", "LA", "P", "RGB", "RGBA", "CMYK", "YCbCr"):  # 16-bit, float
                return (cv2.imread(str(path), cv2.IMREAD_COLOR), f"{described} (not applied: {image.mode} pixels)", f35)
            # A JPEG's EXIF rotation; a HEIC comes rotated by libheif already (orientation 1 then).
            image = ImageOps.exif_transpose(image).convert("RGB")  # alpha means nothing to SfM
            if profile is not None and "srgb" not in described.lower():
                image = ImageCms.profileToProfile(image, profile, ImageCms.createProfile("sRGB"), outputMode="RGB")
                described = f"{described}, converted to sRGB"
            return np.ascontiguousarray(np.asarray(image)[..., ::-1]), described or "sRGB (no profile)", f35
    except (UnidentifiedImageError, OSError, ValueError):
        if heif:
            return None, "unreadable", None
        return cv2.imread(str(path), cv2.IMREAD_COLOR), "sRGB (no profile)", None


def _natural_key(name: str):
    """IMG_2 before IMG_10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def extract_photo_frames(
    photos: str | Path, out_dir: str | Path, report_path: str | Path, settings: dict, progress: bool = True
) -> dict:
    """Copy the photos of ``photos`` (EXIF-upright, resized) as PNGs named by their stems."""
    photos, out_dir = Path(photos), Path(out_dir)
    t0 = time.perf_counter()
    files, usable, unsupported = _list_photos(photos)
    with atomic_dir(out_dir) as tmp:
        entries, sizes = _convert_photos(usable, tmp, settings["max_side"], progress)
        kept = sum(e["kept"] for e in entries)
        _require_photos(photos, kept, unsupported, settings["min_frames"])
        size = _one_size(photos, sizes)
        report = _photos_report(photos, files, unsupported, settings, entries, kept, size, t0)
        FramesRecord.from_json(report, report_path, STAGE, writing=True)
    write_json(report_path, report)
    print(f"[{STAGE}] {kept} photos -> {out_dir}")
    return report


def _list_photos(photos: Path) -> tuple[list[Path], list[Path], list[str]]:
    """(every file, in natural name order; those read as photos; names of raw files not read)."""
    if not photos.is_dir():
        raise PipelineError(
            STAGE,
            f"photo folder {photos} does not exist: put your photos in "
            "data/<scene>/photos/ (or a video at data/<scene>/video.mp4)",
        )
    files = sorted(
        (p for p in photos.iterdir() if p.is_file() and not p.name.startswith(".")), key=lambda p: _natural_key(p.name)
    )
    usable = [p for p in files if p.suffix.lower() in PHOTO_SUFFIXES]
    unsupported = [p.name for p in files if p.suffix.lower() in UNSUPPORTED_PHOTO_SUFFIXES]
    stems: dict[str, str] = {}
    for p in usable:
        if p.stem in stems:
            raise PipelineError(
                STAGE,
                f"{photos} holds {stems[p.stem]} and {p.name}: two photos with one "
                "name would become one frame; rename one of them",
            )
        stems[p.stem] = p.name
    return files, usable, unsupported


def _convert_photos(
    usable: list[Path], tmp: Path, max_side: int, progress: bool
) -> tuple[list[dict], dict[tuple[int, int], list[str]]]:
    """Write each readable photo as ``tmp/<stem>.png``; returns the frames.json entries and
    the photo names by written size (w, h)."""
    from pipeline.progress import bar as progress_bar

    entries = []
    sizes: dict[tuple[int, int], list[str]] = {}
    for i, p in enumerate(progress_bar(usable, desc=f"{STAGE}: photos", disable=not progress)):
        image, colour, f35 = read_photo(p)
        if image is None:
            entries.append(
                {
                    "index": i,
                    "source": p.name,
                    "kept": False,
                    "reason": "unreadable image",
                    "reason_code": FRAME_UNREADABLE,
                }
            )
            continue
        small = resize_to_max_side(image, max_side)
        sharp, contrast = _measure(small)
        name = f"{p.stem}.png"
        cv2.imwrite(str(tmp / name), small, PNG_PARAMS)
        sizes.setdefault((small.shape[1], small.shape[0]), []).append(p.name)
        focal = round(f35 / 35.0 * max(small.shape[:2]), 2) if f35 else None  # in the written frame's px
        entries.append(
            {
                "index": i,
                "source": p.name,
                "file": name,
                "kept": True,
                "reason": "photo",
                "reason_code": FRAME_PHOTO,
                "colour": colour,
                "exif_focal_px": focal,
                "sharpness": round(sharp, 3),
                "contrast": round(contrast, 3),
            }
        )
    return entries, sizes


def _require_photos(photos: Path, kept: int, unsupported: list[str], min_frames) -> None:
    least, reason = minimum_frames(min_frames)
    if kept < least:
        extra = (
            f"; {len(unsupported)} are raw files, which are not read ({', '.join(unsupported[:5])}): "
            "convert them to JPEG"
            if unsupported
            else ""
        )
        raise PipelineError(
            STAGE,
            f"{photos} has {kept} readable photos{extra}; at least {least} are "
            f"needed ({reason}): take more photos around the subject",
        )


def _one_size(photos: Path, sizes: dict[tuple[int, int], list[str]]) -> tuple[int, int]:
    """The one size (w, h) all photos share; several are an error (one shared camera)."""
    if len(sizes) > 1:
        listing = "; ".join(f"{w}x{h}: {', '.join(n[:3])}{' ...' if len(n) > 3 else ''}" for (w, h), n in sizes.items())
        raise PipelineError(
            STAGE,
            f"the photos in {photos} differ in size or orientation ({listing}); "
            "one shared camera needs one size: keep photos from one camera in "
            "one orientation",
        )
    return next(iter(sizes))


def _photos_report(
    photos: Path,
    files: list[Path],
    unsupported: list[str],
    settings: dict,
    entries: list[dict],
    kept: int,
    size: tuple[int, int],
    t0: float,
) -> dict:
    """frames.json of a photo folder (the keys of pipeline.records.FramesRecord)."""
    prior, prior_why = focal_prior(entries)
    return {
        "stage": STAGE,
        "source": {"kind": "photos", "path": str(photos), "files": len(files), "unsupported": unsupported},
        "settings": dict(settings),
        "summary": {
            "kept": kept,
            "size": list(size),
            "focal_prior_px": prior,
            "focal_prior": prior_why,
            "seconds": round(time.perf_counter() - t0, 3),
        },
        "frames": entries,
    }


def extract_frames(
    source: str | Path, out_dir: str | Path, report_path: str | Path, settings: dict, progress: bool = True
) -> dict:
    """A video file or a photo folder -> frames in ``out_dir`` + report (dispatches on the source)."""
    source = Path(source)
    if source.is_dir():
        return extract_photo_frames(source, out_dir, report_path, settings, progress)
    return extract_video_frames(source, out_dir, report_path, settings, progress)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", help="video file (.mp4/.mov/.m4v)")
    src.add_argument("--photos", help="folder of photos")
    src.add_argument("--source", help="either: a folder means photos, a file a video")
    parser.add_argument("--out", required=True, help="folder for the frames, e.g. data/<scene>/images")
    parser.add_argument("--report", required=True, help="frames.json to write, e.g. data/<scene>/frames.json")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    settings = settings_from_args(args)["frames"]
    progress = not args.no_progress
    if args.video:
        extract_video_frames(args.video, args.out, args.report, settings, progress)
    elif args.photos:
        extract_photo_frames(args.photos, args.out, args.report, settings, progress)
    else:
        extract_frames(args.source, args.out, args.report, settings, progress)
