"""The files the stages hand on, as checked records: ``frames.json`` and ``sfm.json`` (the
capture stages), ``metrics.json`` and ``run.json`` (evaluate), ``video.json`` (render_video).

``extract_frames`` writes ``frames.json`` (read by ``sfm`` and the report); ``sfm`` writes
``sfm.json`` (read by ``to_transforms`` and the report); ``evaluate`` writes ``metrics.json``
(read by the ablation report and the benchmarks) and ``run.json``. Each file stays the plain JSON it
always was: the writers build the dicts, in the same key order as before. This module says
which keys each file holds and of what type (the ``*_KEYS`` tables below, taken from the
writers), checks a dict against that just before it is written and just after it is read,
and gives readers typed records (:class:`FramesRecord`, :class:`SfmRecord`) instead of
string keys. A file that fails the check is refused with a message naming the file, the key
and the stage to rerun.

Reason codes. Beside each sentence written for people the writers store a short code that
programs match instead (never the sentence, which may be reworded):

* per frame of frames.json, ``reason_code`` beside ``reason``: :data:`FRAME_REASONS`;
* per frame of sfm.json's ``images`` that was not registered, ``reason_code`` beside
  ``status``: :data:`IMAGE_REASONS`;
* per attempt of sfm.json, ``change_code`` beside ``change`` (:data:`ATTEMPT_CHANGES`) and
  ``camera_problem_code`` beside ``camera_problem`` (:data:`CAMERA_PROBLEMS`, or null).

Files written before the codes existed still read: a missing code is derived from its
sentence (each table gives the sentence's opening words); a sentence no table knows is
refused, asking to rerun the stage that wrote the file.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

from pipeline import PipelineError

FRAMES_WRITER = "extract_frames"
SFM_WRITER = "sfm"

# ----------------------------------------------------------------------------- reason codes
# Each table: code -> the opening words of the sentence written beside it (how a file
# without codes is read). Order matters where one opening starts another: longer first.

FRAME_BLURRY = "blurry"
FRAME_SHARPEST = "sharpest"
FRAME_SHARPER_IN_WINDOW = "sharper_in_window"
FRAME_PHOTO = "photo"
FRAME_UNREADABLE = "unreadable"
FRAME_REASONS = {
    FRAME_BLURRY: "sharpest in its window but blurry",  # dropped: far blurrier than its neighbours
    FRAME_SHARPEST: "sharpest in its window",  # kept
    FRAME_SHARPER_IN_WINDOW: "a sharper frame in the same window",  # dropped: another frame of its window won
    FRAME_PHOTO: "photo",  # kept: every readable photo is
    FRAME_UNREADABLE: "unreadable image",  # dropped: the photo could not be decoded
}

IMAGE_FEW_FEATURES = "few_features"
IMAGE_NO_MATCH = "no_match"
IMAGE_SEPARATE_MODEL = "separate_model"
IMAGE_NO_POSE = "no_pose"
IMAGE_REASONS = {
    IMAGE_FEW_FEATURES: "not registered: too few features",
    IMAGE_NO_MATCH: "not registered: no verified match",
    IMAGE_SEPARATE_MODEL: "not registered: matched, but in a smaller separate model",
    IMAGE_NO_POSE: "not registered: matched, but its pose could not be estimated",
}

ATTEMPT_CHANGES = {
    "as_configured": "as configured",
    "simple_radial": "SIMPLE_RADIAL camera",
    "relaxed_thresholds": "relaxed initial-pair",
    "exhaustive": "exhaustive matching",
    "wider_sequential": "wider sequential matching",
    "upsampled": "upsampled SIFT",
    "more_features": "more SIFT features",
    "global_mapper": "global mapper",
    "incremental_mapper": "incremental mapper",
}

CAMERA_FOCAL_DISAGREE = "focal_lengths_disagree"
CAMERA_IMPLAUSIBLE = "implausible_parameters"
CAMERA_PROBLEMS = {
    CAMERA_FOCAL_DISAGREE: "its focal lengths disagree",
    CAMERA_IMPLAUSIBLE: "its parameters are implausible",
}


def code_of(sentence: str, table: dict[str, str]) -> str | None:
    """The code whose sentence opens ``sentence`` (for files written without codes), or None.

    >>> code_of("sharpest in its window but blurry: below 0.35 x the median", FRAME_REASONS)
    'blurry'
    >>> code_of("sharpest in its window", FRAME_REASONS), code_of("moved", FRAME_REASONS)
    ('sharpest', None)
    """
    return next((code for code, opening in table.items() if sentence.startswith(opening)), None)


# ----------------------------------------------------------------------------- value kinds
# (what the message calls it, the test). JSON has one number type: a float key takes ints.

Kind = tuple[str, Callable[[object], bool]]


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


INT: Kind = ("an integer", _is_int)
NUMBER: Kind = ("a number", lambda v: _is_int(v) or isinstance(v, float))
STR: Kind = ("a string", lambda v: isinstance(v, str))
BOOL: Kind = ("true or false", lambda v: isinstance(v, bool))
OBJECT: Kind = ("an object", lambda v: isinstance(v, dict))
ANY: Kind = ("any value", lambda v: True)


def optional(kind: Kind) -> Kind:
    return (f"{kind[0]} or null", lambda v: v is None or kind[1](v))


def either(a: Kind, b: Kind) -> Kind:
    return (f"{a[0]} or {b[0]}", lambda v: a[1](v) or b[1](v))


def list_of(kind: Kind, length: int | None = None) -> Kind:
    what = f"a list of {length} ({kind[0]})" if length else f"a list ({kind[0]} each)"
    return (what, lambda v: isinstance(v, list) and (length is None or len(v) == length) and all(kind[1](x) for x in v))


def object_of(kind: Kind) -> Kind:
    return (f"an object ({kind[0]} each)", lambda v: isinstance(v, dict) and all(kind[1](x) for x in v.values()))


# ----------------------------------------------------------------------------- the keys
# Every key the writers write (pipeline/video.py, pipeline/sfm.py), by part of the file.

FRAMES_KEYS = {"stage": STR, "source": OBJECT, "settings": OBJECT, "summary": OBJECT, "frames": list_of(OBJECT)}
VIDEO_COLOUR_KEYS = {
    "pix_fmt": optional(STR),
    "range": optional(STR),
    "matrix": optional(STR),
    "primaries": optional(STR),
    "transfer": optional(STR),
    "hdr": BOOL,
    "tone_mapped": either(BOOL, STR),
}
SOURCE_KEYS = {
    "video": {
        "kind": STR,
        "path": STR,
        "fps": NUMBER,
        "header_frame_count": INT,
        "frames_read": INT,
        "truncated": BOOL,
        "rotation_deg": NUMBER,
        "colour": OBJECT,
    },
    "photos": {"kind": STR, "path": STR, "files": INT, "unsupported": list_of(STR)},
}
SUMMARY_KEYS = {
    "video": {
        "windows": INT,
        "kept": INT,
        "dropped_blurry": INT,
        "empty_windows": INT,
        "size": list_of(INT, 2),
        "seconds": NUMBER,
    },
    "photos": {
        "kept": INT,
        "size": list_of(INT, 2),
        "focal_prior_px": optional(NUMBER),
        "focal_prior": STR,
        "seconds": NUMBER,
    },
}
FRAME_KEYS = {"index": INT, "kept": BOOL, "reason": STR}
FRAME_KIND_KEYS = {
    "video": {"time_s": NUMBER, "window": INT, "sharpness": NUMBER, "contrast": NUMBER},
    "photos": {"source": STR},
}
KEPT_FRAME_KEYS = {"file": STR}
KEPT_PHOTO_KEYS = {"colour": STR, "exif_focal_px": optional(NUMBER), "sharpness": NUMBER, "contrast": NUMBER}

SFM_KEYS = {
    "stage": STR,
    "images_dir": STR,
    "undistorted_dir": STR,
    "source_kind": optional(STR),
    "settings": OBJECT,
    "auto": object_of(OBJECT),
    "threads": INT,
    "repeatable": BOOL,
    "repeatable_note": STR,
    "registered": INT,
    "total": INT,
    "registered_ratio": NUMBER,
    "dropped": list_of(STR),
    "models": list_of(INT),
    "points3D": INT,
    "mean_reprojection_error_px": NUMBER,
    "mean_track_length": NUMBER,
    "attempt_kept": INT,
    "attempts": list_of(OBJECT),
    "matching": OBJECT,
    "camera": OBJECT,
    "focal_prior": OBJECT,
    "undistorted_camera": OBJECT,
    "timings_s": object_of(NUMBER),
    "cpu_s": NUMBER,
    "images": list_of(OBJECT),
}
AUTO_KEYS = {"setting": ANY, "value": ANY, "why": STR}
MATCHING_KEYS = {"method": STR, "verified_pairs": INT, "median_inliers": NUMBER}
CAMERA_KEYS = {"model": STR, "width": INT, "height": INT, "params": list_of(NUMBER), "params_info": STR}
FOCAL_PRIOR_KEYS = {"px": optional(NUMBER), "why": STR}
UNDISTORTED_KEYS = {
    "camera_model": STR,
    "fl_x": NUMBER,
    "fl_y": NUMBER,
    "cx": NUMBER,
    "cy": NUMBER,
    "w": INT,
    "h": INT,
    "border_fraction": NUMBER,
}
ATTEMPT_KEYS = {
    "attempt": INT,
    "change": STR,
    "settings": OBJECT,
    "described": STR,
    "seconds": object_of(NUMBER),
    "registered": INT,
    "total": INT,
    "models": list_of(INT),
    "mean_reprojection_error_px": optional(NUMBER),
    "camera": optional(OBJECT),
    "camera_problem": optional(STR),
    "kept": BOOL,
    "summary": STR,
}
IMAGE_KEYS = {"name": STR, "registered": BOOL, "features": INT, "verified_pairs": INT}
REGISTERED_IMAGE_KEYS = {"points3D": INT, "reprojection_error_px": optional(NUMBER)}
DROPPED_IMAGE_KEYS = {"status": STR}


# ----------------------------------------------------------------------------- checking


@dataclasses.dataclass(frozen=True)
class _Check:
    """Where a check runs, for its message: the file, the checking stage, the file's writer,
    and whether the dict is about to be written (a bug) or was read (a stale or edited file)."""

    path: Path
    stage: str
    writer: str
    writing: bool

    def fail(self, what: str) -> PipelineError:
        name = self.path.name
        if self.writing:
            return PipelineError(
                self.stage,
                f"{self.writer} was about to write {self.path} with {what}, which the "
                f"stages reading {name} would refuse: a bug in {self.writer}; nothing "
                "was written, please report it",
            )
        return PipelineError(
            self.stage,
            f"{self.path} is not a {name} as {self.writer} writes it: {what}. It comes "
            f"from another version of the pipeline or was edited: rerun the "
            f"{self.writer} stage to write it again",
        )

    def keys(self, obj: dict, spec: dict[str, Kind], where: str) -> None:
        """Every key of ``spec`` is in ``obj`` with a value of its kind."""
        for key, (what, test) in spec.items():
            if key not in obj:
                raise self.fail(f"{where} has no {key!r}")
            if not test(obj[key]):
                raise self.fail(f"{key!r} of {where} is {json.dumps(obj[key])[:60]}, not {what}")

    def code(self, obj: dict, key: str, sentence_key: str, table: dict[str, str], where: str) -> str | None:
        """``obj[key]``, a code of ``table``; derived from ``obj[sentence_key]`` in a file read
        that predates the codes (None when that sentence is null too)."""
        if key in obj:
            if obj[key] is None and obj.get(sentence_key) is None:
                return None
            if obj[key] not in table:
                raise self.fail(f"{key!r} of {where} is {json.dumps(obj[key])[:60]}, not one of {', '.join(table)}")
            return obj[key]
        if self.writing:
            raise self.fail(f"{where} has no {key!r}")
        sentence = obj.get(sentence_key)
        if sentence is None:
            return None
        code = code_of(sentence, table)
        if code is None:
            raise self.fail(
                f"{where} has no {key!r} and its {sentence_key} {sentence[:60]!r} is not one this version knows"
            )
        return code

    def stage_is(self, obj: dict) -> None:
        if obj["stage"] != self.writer:
            raise self.fail(f"its 'stage' is {obj['stage']!r}, not {self.writer!r} (another stage's file?)")


def _load(path: Path, check: _Check) -> dict:
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PipelineError(
            check.stage, f"cannot read {path} ({exc}): rerun the {check.writer} stage to write it again"
        ) from None
    if not isinstance(obj, dict):
        raise check.fail("it is not a JSON object")
    return obj


def _fields(cls, obj: dict, **given) -> dict:
    """Keyword arguments of dataclass ``cls`` from the checked ``obj`` (absent optional keys:
    their defaults), overridden by ``given``."""
    out = {f.name: obj[f.name] for f in dataclasses.fields(cls) if f.name in obj}
    return {**out, **given}


# ----------------------------------------------------------------------------- frames.json


@dataclasses.dataclass(frozen=True)
class FrameRecord:
    """One candidate frame of frames.json: a decoded video frame, or a photo.

    ``file`` is the written frame (kept frames only). Video frames have ``time_s``,
    ``window``, ``sharpness``, ``contrast``; photos ``source`` (the photo's name) and, kept,
    ``colour``, ``exif_focal_px``, ``sharpness``, ``contrast``; the rest is None.
    """

    index: int
    kept: bool
    reason: str  # for people
    reason_code: str  # a key of FRAME_REASONS, for programs
    file: str | None = None
    time_s: float | None = None
    window: int | None = None
    source: str | None = None
    colour: str | None = None
    exif_focal_px: float | None = None
    sharpness: float | None = None
    contrast: float | None = None


@dataclasses.dataclass(frozen=True)
class FramesRecord:
    """frames.json of extract_frames. ``source`` and ``summary`` are the file's objects as
    written (their keys: SOURCE_KEYS / SUMMARY_KEYS of the source kind); ``settings`` the
    ``frames`` config section it ran with."""

    stage: str
    source: dict
    settings: dict
    summary: dict
    frames: list[FrameRecord]

    @property
    def kind(self) -> str:
        """``video`` or ``photos``."""
        return self.source["kind"]

    def by_file(self) -> dict[str, FrameRecord]:
        """The frames written, by file name."""
        return {f.file: f for f in self.frames if f.file}

    @classmethod
    def from_json(cls, obj: dict, path: str | Path, stage: str, writing: bool = False) -> FramesRecord:
        """Check ``obj`` (frames.json's content) and type it. ``stage``: the stage checking;
        ``writing``: extract_frames is about to write it (every code then required)."""
        check = _Check(Path(path), stage, FRAMES_WRITER, writing)
        if not isinstance(obj, dict):
            raise check.fail("it is not a JSON object")
        check.keys(obj, FRAMES_KEYS, "the file")
        check.stage_is(obj)
        kind = obj["source"].get("kind")
        if kind not in SOURCE_KEYS:
            raise check.fail(f"its source kind is {kind!r}, not one of {', '.join(SOURCE_KEYS)}")
        check.keys(obj["source"], SOURCE_KEYS[kind], "'source'")
        if kind == "video":
            check.keys(obj["source"]["colour"], VIDEO_COLOUR_KEYS, "'source' 'colour'")
        check.keys(obj["summary"], SUMMARY_KEYS[kind], "'summary'")
        frames = [_frame(check, f, kind, f"frame {i}") for i, f in enumerate(obj["frames"])]
        return cls(obj["stage"], obj["source"], obj["settings"], obj["summary"], frames)

    @classmethod
    def read(cls, path: str | Path, stage: str) -> FramesRecord:
        """frames.json at ``path``, checked (a PipelineError of ``stage`` if it is not one)."""
        return cls.from_json(_load(Path(path), _Check(Path(path), stage, FRAMES_WRITER, False)), path, stage)


def _frame(check: _Check, obj: dict, kind: str, where: str) -> FrameRecord:
    check.keys(obj, FRAME_KEYS, where)
    check.keys(obj, FRAME_KIND_KEYS[kind], where)
    if obj["kept"]:
        check.keys(obj, KEPT_FRAME_KEYS, where)
        if kind == "photos":
            check.keys(obj, KEPT_PHOTO_KEYS, where)
    code = check.code(obj, "reason_code", "reason", FRAME_REASONS, where)
    return FrameRecord(**_fields(FrameRecord, obj, reason_code=code))


# ----------------------------------------------------------------------------- sfm.json


@dataclasses.dataclass(frozen=True)
class SfmAttempt:
    """One attempt of the sfm stage's ladder, as sfm.json lists it."""

    attempt: int  # 1, 2, ...
    change: str  # what it changed, for people
    change_code: str  # a key of ATTEMPT_CHANGES
    settings: dict  # pipeline.sfm.Attempt.as_dict()
    described: str
    seconds: dict  # phase -> seconds
    registered: int
    total: int
    models: list[int]  # registered frames per model, largest first
    mean_reprojection_error_px: float | None
    camera: dict | None  # {"model", "params"} of its largest model
    camera_problem: str | None  # why its camera cannot be right, for people
    camera_problem_code: str | None  # a key of CAMERA_PROBLEMS
    kept: bool
    summary: str


@dataclasses.dataclass(frozen=True)
class SfmImage:
    """One frame of sfm.json's ``images``: registered with its points and error, or why not."""

    name: str
    registered: bool
    features: int
    verified_pairs: int
    points3D: int | None = None
    reprojection_error_px: float | None = None
    status: str | None = None  # why it is not registered, for people
    reason_code: str | None = None  # a key of IMAGE_REASONS (not registered only)


@dataclasses.dataclass(frozen=True)
class SfmRecord:
    """sfm.json of the sfm stage (the kept model; every attempt). The objects ``auto``,
    ``matching``, ``camera``, ``focal_prior``, ``undistorted_camera`` are as written, with
    the keys of AUTO_KEYS (each entry), MATCHING_KEYS, CAMERA_KEYS, FOCAL_PRIOR_KEYS and
    UNDISTORTED_KEYS at least."""

    stage: str
    images_dir: str
    undistorted_dir: str
    source_kind: str | None
    settings: dict
    auto: dict
    threads: int
    repeatable: bool
    repeatable_note: str
    registered: int
    total: int
    registered_ratio: float
    dropped: list[str]
    models: list[int]
    points3D: int
    mean_reprojection_error_px: float
    mean_track_length: float
    attempt_kept: int
    attempts: list[SfmAttempt]
    matching: dict
    camera: dict
    focal_prior: dict
    undistorted_camera: dict
    timings_s: dict
    cpu_s: float
    images: list[SfmImage]

    @classmethod
    def from_json(cls, obj: dict, path: str | Path, stage: str, writing: bool = False) -> SfmRecord:
        """Check ``obj`` (sfm.json's content) and type it; as :meth:`FramesRecord.from_json`."""
        check = _Check(Path(path), stage, SFM_WRITER, writing)
        if not isinstance(obj, dict):
            raise check.fail("it is not a JSON object")
        check.keys(obj, SFM_KEYS, "the file")
        check.stage_is(obj)
        for name, entry in obj["auto"].items():
            check.keys(entry, AUTO_KEYS, f"'auto' {name!r}")
        for key, spec in (
            ("matching", MATCHING_KEYS),
            ("camera", CAMERA_KEYS),
            ("focal_prior", FOCAL_PRIOR_KEYS),
            ("undistorted_camera", UNDISTORTED_KEYS),
        ):
            check.keys(obj[key], spec, f"{key!r}")
        attempts = [_attempt(check, a, f"attempt {i + 1}") for i, a in enumerate(obj["attempts"])]
        images = [_image(check, im, f"image {i}") for i, im in enumerate(obj["images"])]
        return cls(**_fields(cls, obj, attempts=attempts, images=images))

    @classmethod
    def read(cls, path: str | Path, stage: str) -> SfmRecord:
        """sfm.json at ``path``, checked (a PipelineError of ``stage`` if it is not one)."""
        return cls.from_json(_load(Path(path), _Check(Path(path), stage, SFM_WRITER, False)), path, stage)


def _attempt(check: _Check, obj: dict, where: str) -> SfmAttempt:
    check.keys(obj, ATTEMPT_KEYS, where)
    change = check.code(obj, "change_code", "change", ATTEMPT_CHANGES, where)
    problem = check.code(obj, "camera_problem_code", "camera_problem", CAMERA_PROBLEMS, where)
    return SfmAttempt(**_fields(SfmAttempt, obj, change_code=change, camera_problem_code=problem))


def _image(check: _Check, obj: dict, where: str) -> SfmImage:
    check.keys(obj, IMAGE_KEYS, where)
    if obj["registered"]:
        check.keys(obj, REGISTERED_IMAGE_KEYS, where)
        return SfmImage(**_fields(SfmImage, obj))
    check.keys(obj, DROPPED_IMAGE_KEYS, where)
    return SfmImage(
        **_fields(SfmImage, obj, reason_code=check.code(obj, "reason_code", "status", IMAGE_REASONS, where))
    )


# ----------------------------------------------------------------------------- metrics.json, run.json

EVALUATE_WRITER = "evaluate"

METRICS_KEYS = {
    "psnr": NUMBER,
    "ssim": optional(NUMBER),
    "num_views": INT,
    "views": list_of(STR),
    "test_views_total": INT,
    "every": INT,
    "per_view": list_of(OBJECT),
    "image_size": list_of(INT, 2),
    "model": STR,
    "iterations": INT,
    "train_seconds": NUMBER,
    "render_seconds_per_view": NUMBER,
    "samples_per_ray": optional(INT),  # None: the model steps through a grid (its own keys say how)
    "appearance": optional(OBJECT),
    "ssim_settings": STR,
    "lpips": optional(NUMBER),
    "pipeline_version": STR,
    "torch_version": STR,
}
VIEW_KEYS = {"view": STR, "psnr": NUMBER}
# render_video's video.json; a video of 0 frames (evaluate.video_frames: 0) has nulls.
VIDEO_WRITER, VIDEO_RECORD = "render_video", "video.json"
VIDEO_KEYS = {
    "frames": INT,
    "path": optional(STR),
    "fps": optional(NUMBER),
    "size": optional(list_of(INT, 2)),
    "render_seconds_per_frame": optional(NUMBER),
    "pipeline_version": STR,
}
RUN_KEYS = {
    "versions": OBJECT,
    "train_settings": optional(OBJECT),
    "evaluate_settings": OBJECT,
    "model_spec": OBJECT,
    "train_runtime": optional(OBJECT),
    "evaluate_runtime": OBJECT,
}


@dataclasses.dataclass(frozen=True)
class MetricsRecord:
    """evaluate's ``metrics.json``: the scores of the test views and how they were made. The
    model's own sampling keys (``model.sampling()``: steps, grid size, ...) stay in ``extra``."""

    psnr: float
    ssim: float | None
    num_views: int
    views: list[str]
    test_views_total: int
    every: int
    per_view: list[dict]  # {"view", "psnr", ["ssim"], [appearance scores]} per scored view
    image_size: list[int]  # [height, width]
    model: str
    iterations: int
    train_seconds: float
    render_seconds_per_view: float
    samples_per_ray: int | None
    appearance: dict | None  # the appearance protocol and its scores (None: no per-image codes)
    ssim_settings: str
    lpips: float | None
    pipeline_version: str
    torch_version: str
    extra: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_json(cls, obj: dict, path: str | Path, stage: str, writing: bool = False) -> MetricsRecord:
        """Check ``obj`` (metrics.json's content) and type it; ``writing``: evaluate is about to write it."""
        check = _Check(Path(path), stage, EVALUATE_WRITER, writing)
        if not isinstance(obj, dict):
            raise check.fail("it is not a JSON object")
        check.keys(obj, METRICS_KEYS, "the file")
        for i, row in enumerate(obj["per_view"]):
            check.keys(row, VIEW_KEYS, f"per_view {i}")
        if len(obj["per_view"]) != obj["num_views"] or len(obj["views"]) != obj["num_views"]:
            raise check.fail(f"num_views is {obj['num_views']} but {len(obj['per_view'])} views are listed")
        extra = {k: v for k, v in obj.items() if k not in METRICS_KEYS}
        return cls(**_fields(cls, obj, extra=extra))

    @classmethod
    def read(cls, path: str | Path, stage: str) -> MetricsRecord:
        """metrics.json at ``path``, checked (a PipelineError of ``stage`` if it is not one)."""
        return cls.from_json(_load(Path(path), _Check(Path(path), stage, EVALUATE_WRITER, False)), path, stage)


def read_metrics(path: str | Path, stage: str) -> dict:
    """metrics.json at ``path`` as the dict it holds, checked as :meth:`MetricsRecord.read` checks it."""
    obj = _load(Path(path), _Check(Path(path), stage, EVALUATE_WRITER, False))
    MetricsRecord.from_json(obj, path, stage)
    return obj


def _check_flat(obj: dict, path: str | Path, stage: str, writer: str, keys: dict, writing: bool) -> dict:
    """Check a record that is one JSON object of ``keys``; returns it unchanged."""
    check = _Check(Path(path), stage, writer, writing)
    if not isinstance(obj, dict):
        raise check.fail("it is not a JSON object")
    check.keys(obj, keys, "the file")
    return obj


def check_run(obj: dict, path: str | Path, stage: str, writing: bool = False) -> dict:
    """Check evaluate's ``run.json`` (what a result was made with: versions, both stages'
    settings, the model spec, the runtimes); returns it unchanged."""
    return _check_flat(obj, path, stage, EVALUATE_WRITER, RUN_KEYS, writing)


def read_run(path: str | Path, stage: str) -> dict:
    """run.json at ``path``, checked."""
    return check_run(_load(Path(path), _Check(Path(path), stage, EVALUATE_WRITER, False)), path, stage)


def check_video(obj: dict, path: str | Path, stage: str, writing: bool = False) -> dict:
    """Check render_video's ``video.json`` (what video.mp4 shows: its camera path, frames, fps,
    size and the seconds a frame took); returns it unchanged."""
    return _check_flat(obj, path, stage, VIDEO_WRITER, VIDEO_KEYS, writing)


def read_video(path: str | Path, stage: str) -> dict:
    """video.json at ``path``, checked."""
    return check_video(_load(Path(path), _Check(Path(path), stage, VIDEO_WRITER, False)), path, stage)
