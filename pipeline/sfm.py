"""Stage ``sfm``: frames -> COLMAP sparse model (pycolmap 4): one shared camera's intrinsics, poses.

The stage adapts to the capture, then tries a short, fixed ladder of alternatives before it
gives up. Phases (each timed in ``sfm.json``):

1. Settings. ``auto`` values are resolved from the frames: ``sfm.first_octave: auto`` probes
   a few frames at full size and upsamples the first SIFT octave (-1, as stock COLMAP does)
   when they yield fewer than half of ``sfm.max_num_features``; ``sfm.matcher: auto`` matches
   photos, and videos of up to ``EXHAUSTIVE_MAX_FRAMES`` frames, exhaustively (every pair: on
   few frames as cheap as sequential matching, measured by ``bench/bench_matching.py``),
   longer videos sequentially with loop detection.
2. Attempts. Each attempt extracts SIFT features (one camera shared by all frames,
   ``CameraMode.SINGLE``), matches and maps; features are extracted once per SIFT setting and
   matches are added to the same database, so a later attempt redoes only what it changes.
   The first attempt uses the resolved settings; while the best model so far registers fewer
   than ``sfm.good_ratio`` of the frames (``auto``: all of a capture of up to
   ``EXHAUSTIVE_MAX_FRAMES``, 95 % of a longer video) or its camera is implausible, the next one adds one
   change (:data:`LADDER`): the SIMPLE_RADIAL camera, relaxed initial-pair thresholds, more
   pairs (exhaustive), finer features (upsampled or more), the global mapper. At most
   ``sfm.attempts`` attempts: the stage is bounded by a count, not by the clock, so its result
   does not depend on the machine's speed. The best model is kept (a plausible camera first,
   then most frames registered, then the lower reprojection error); every attempt is listed in
   ``sfm.json``.
3. Loop detection (sequential matching) retrieves earlier views a path returns to with a
   vocabulary tree; COLMAP downloads its pretrained trees from the internet, impossible
   offline, so unless ``sfm.vocab_tree_path`` names a local file a small tree is built from the
   capture's own descriptors.
4. Undistortion of the kept model to the pinhole camera COLMAP's undistorter picks (a focal
   length and size with no blank pixels: every pixel of the undistorted frames comes from
   inside what the lens saw, so training and scoring never see invented border pixels; the
   fraction that does not, ~0, is reported). Only registered frames are written.

``sfm.threads``: COLMAP's CPU threads (-1: all cores). Multi-threaded bundle adjustment and
matching are not repeatable run to run; with 1 thread (and the CPU) they are, and ``sfm.json``
says ``"repeatable": true``.

Outputs: ``<out>/{database.db, sparse/0/{cameras,images,points3D}.{bin,txt}, points3D.ply, sfm.json}``
(the kept attempt's database and model in COLMAP's binary and text formats; the sparse points
as a binary PLY with colours) and the undistorted frames in ``--undistorted``. When every
attempt falls short, the stage fails with a diagnosis chosen from the numbers (features per
frame, verified pairs), naming the attempts made, and leaves no output behind.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from pipeline import PipelineError
from pipeline.io import atomic_dir, write_json
from pipeline.records import (
    CAMERA_FOCAL_DISAGREE,
    CAMERA_IMPLAUSIBLE,
    IMAGE_FEW_FEATURES,
    IMAGE_NO_MATCH,
    IMAGE_NO_POSE,
    IMAGE_SEPARATE_MODEL,
    FrameRecord,
    FramesRecord,
    SfmRecord,
)

STAGE = "sfm"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# Camera models whose undistortion is the identity: their frames are copied byte for byte.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")

# Diagnosis thresholds (COLMAP needs roughly 100+ good matches for an initial pair).
FEW_FEATURES = 150  # median SIFT features per frame below this: "too few features"
LOW_CONTRAST = 6.0  # grey-level standard deviation below this: a flat, blank frame
BLURRY = 20.0  # variance of the Laplacian below this (with contrast): blurred
MIN_PAIR_INLIERS = 15  # a verified pair needs this many inliers (COLMAP's min_num_matches)

# Loop detection (sequential matching): every LOOP_PERIOD-th frame retrieves its LOOP_NUM_IMAGES
# most similar frames, using at most LOOP_MAX_FEATURES features each. The vocabulary built from
# the capture has up to VOCAB_WORDS words clustered from up to VOCAB_MAX_DESCRIPTORS descriptors
# (a few seconds on 2 cores; COLMAP's pretrained trees have 32K-1M words for large collections).
LOOP_PERIOD = 10  # COLMAP's default period
LOOP_NUM_IMAGES = 10
LOOP_MAX_FEATURES = 1024
VOCAB_WORDS = 1024
VOCAB_MAX_DESCRIPTORS = 40_000

# `auto` settings. first_octave: PROBE_FRAMES evenly spaced frames are extracted at full size
# (first octave 0); below UPSAMPLE_BELOW median features the first octave is upsampled (-1).
# Measured at full size: the kitchen photos (779x520) give 871 and register 12/25 (24/25
# upsampled); a 854x480 walk-around video 1,067, 6/29 (27/29 upsampled); the colosseum video
# (640x360) 1,038; the synthetic 960x540 orbit of bench/bench_capture.py 1,474, 100/100 as it is.
PROBE_FRAMES = 8
UPSAMPLE_BELOW = 1250
# matcher: exhaustive up to this many video frames, sequential + loop detection above: the
# crossover of bench/bench_matching.py on the 2-core machine (640x360 frames, upsampled SIFT:
# exhaustive took 0.82x the time of sequential + loop detection at 30 frames, 1.23x at 40,
# 2.4x at 60; the vocabulary tree and retrieval are a fixed cost of the sequential matcher).
EXHAUSTIVE_MAX_FRAMES = 35
# The ladder's "more pairs" step is exhaustive up to this many frames (some 4x the time of
# sequential matching), else it doubles the sequential overlap and adds the quadratic one
# (exhaustive on 150 frames is 11,175 pairs).
EXHAUSTIVE_LADDER_MAX_FRAMES = 2 * EXHAUSTIVE_MAX_FRAMES

# sfm.good_ratio: auto on captures of more than EXHAUSTIVE_MAX_FRAMES frames (see choose_good_ratio).
LONG_VIDEO_GOOD_RATIO = 0.95

# A model whose camera has these is not accepted: focal lengths that disagree (real sensors
# have square pixels), or COLMAP's own bounds (focal 0.1-10x the longer side, |distortion| <= 1).
MAX_FOCAL_ASPECT = 1.2
BOGUS_FOCAL_RATIO = (0.1, 10.0)
BOGUS_EXTRA_PARAM = 1.0

# Incremental mapping, where bundle adjustment dominates: a global adjustment each time the
# model grows by 30 % (COLMAP: 10 %; the final global adjustment still runs). On the 100-frame
# capture bench (bench/bench_capture.py's frames, pycolmap 4.2.1) mapping took 45.1 s instead of
# 62.1 s, 100/100 registered either way, 0.574 against 0.573 px. Each adjustment is also run
# once, not repeated after re-triangulating and filtering (COLMAP: up to 5 global and 2 local
# rounds, until the model stops changing): on the same frames 24.5 and 22.6 s instead of 30.4
# and 30.7 s (two rounds, interleaved), 100/100 either way, 0.572 against 0.573 px.
MAPPER_BA = {
    "ba_global_frames_ratio": 1.3,
    "ba_global_points_ratio": 1.3,
    "ba_global_max_refinements": 1,
    "ba_local_max_refinements": 1,
}
# Long captures (more than LONG_CAPTURE frames) also cap each global adjustment at 20 iterations
# (10 for the local ones). On the colosseum (150 frames; with the ratios above) the same 150
# frames register with the same reprojection error (0.411 px) in 915 s instead of 1,391 s on the
# busy 2-core machine. Shorter captures keep COLMAP's iterations: capped ones left the camera of
# the 24-frame forward_ground capture unconverged (fx 457, fy 204 px; 281/274 uncapped).
LONG_CAPTURE = 100
MAPPER_SPEED = {"ba_global_max_num_iterations": 20, "ba_local_max_num_iterations": 10}

# Relaxed initial pair and registration (COLMAP's defaults: 100 inliers, 16 deg triangulation
# angle, forward motion <= 0.95, 30 inliers to register a frame): for wide baselines between
# few frames, and for a camera moving forward (its parallax is small near the direction of motion).
RELAXED_MAPPER = {
    "init_min_num_inliers": 50,
    "init_min_tri_angle": 8.0,
    "init_max_forward_motion": 0.99,
    "abs_pose_min_num_inliers": 15,
}


# ----------------------------------------------------------------------------- helpers


def list_images(images_dir: Path) -> list[str]:
    return sorted(
        p.name
        for p in images_dir.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
    )


def pinhole_intrinsics(camera) -> dict:
    """K and size of a pinhole camera, as the transforms JSON writes them."""
    return {
        "fl_x": float(camera.focal_length_x),
        "fl_y": float(camera.focal_length_y),
        "cx": float(camera.principal_point_x),
        "cy": float(camera.principal_point_y),
        "w": int(camera.width),
        "h": int(camera.height),
    }


def pinhole_camera(camera):
    """The pinhole camera the frames of ``camera`` are undistorted to: COLMAP's own choice
    (``undistort_camera`` with no blank pixels, as its image_undistorter), whose focal length
    and size keep every pixel inside what the lens saw, so no pixel is invented. A pinhole
    camera stays as it is."""
    import pycolmap

    if camera.model.name in PINHOLE_MODELS:
        return camera
    options = pycolmap.UndistortCameraOptions()
    options.blank_pixels = 0.0
    return pycolmap.undistort_camera(options, camera)


def undistortion_maps(camera, pinhole) -> tuple[np.ndarray, np.ndarray, float]:
    """cv2.remap maps (H, W) float32 (the ``pinhole`` camera's size) from the pinhole image
    back into the distorted frame of ``camera``.

    Works for any COLMAP model (``img_from_cam`` applies its distortion). COLMAP puts pixel
    centres at +0.5, OpenCV's remap at integers: hence the -0.5. Also returns the fraction
    of pinhole pixels whose source lies outside the frame (0 for :func:`pinhole_camera`'s
    choice, to rounding at the very edge).
    """
    k = pinhole_intrinsics(pinhole)
    w, h = k["w"], k["h"]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - k["cx"]) / k["fl_x"], (v - k["cy"]) / k["fl_y"], np.ones_like(u)], -1)
    src = camera.img_from_cam(rays.reshape(-1, 3), check_cheirality=False).reshape(h, w, 2) - 0.5
    w_in, h_in = int(camera.width), int(camera.height)
    outside = (src[..., 0] < -0.5) | (src[..., 0] > w_in - 0.5) | (src[..., 1] < -0.5) | (src[..., 1] > h_in - 0.5)
    return src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), float(outside.mean())


def choose_matcher(setting: str, source_kind: str | None, n_frames: int = 0) -> tuple[str, str]:
    """(matcher, why). ``auto``: exhaustive for photos (their order means nothing) and for short
    videos (cheap on few frames, and it links frames far apart in time); sequential with loop
    detection for videos longer than EXHAUSTIVE_MAX_FRAMES."""
    if setting != "auto":
        return setting, "as configured"
    if source_kind != "video":
        return "exhaustive", "photos: their order means nothing"
    if n_frames <= EXHAUSTIVE_MAX_FRAMES:
        return "exhaustive", (
            f"{n_frames} video frames <= {EXHAUSTIVE_MAX_FRAMES}: every pair costs no more "
            "than sequential matching (bench/bench_matching.py)"
        )
    return "sequential", f"{n_frames} video frames > {EXHAUSTIVE_MAX_FRAMES}: consecutive frames and loop closures"


def choose_first_octave(setting, probe_median: float | None) -> tuple[int, str]:
    """(first_octave, why). ``auto``: -1 (SIFT on the frames upsampled 2x, COLMAP's stock
    setting) when the frames at full size give fewer than UPSAMPLE_BELOW features
    (``probe_median``: median over a few frames), else 0 (about 3x cheaper)."""
    if setting != "auto":
        return int(setting), "as configured"
    if probe_median is not None and probe_median < UPSAMPLE_BELOW:
        return -1, (
            f"{probe_median:.0f} median features at full size < {UPSAMPLE_BELOW}: small or plain "
            "frames, first octave upsampled"
        )
    return 0, f"{probe_median:.0f} median features at full size >= {UPSAMPLE_BELOW}: enough without upsampling"


def choose_mapper(setting: str, n_frames: int) -> tuple[str, str]:
    """(mapper, why). ``auto``: COLMAP's incremental mapper up to LONG_CAPTURE frames, GLOMAP's
    global one beyond, where incremental bundle adjustment takes most of the stage's time."""
    if setting != "auto":
        return setting, "as configured"
    if n_frames > LONG_CAPTURE:
        return "global", f"{n_frames} frames > {LONG_CAPTURE}: global mapping (incremental BA grows with every frame)"
    return "incremental", f"{n_frames} frames <= {LONG_CAPTURE}: incremental mapping"


def choose_good_ratio(setting, n_frames: int) -> tuple[float, str]:
    """(good_ratio, why). ``auto``: every frame of a capture of up to EXHAUSTIVE_MAX_FRAMES
    frames (photos, a short clip: each sees what its neighbours do not, and a further attempt on
    so few frames takes seconds; kitchen: 24 of 25 photos after attempt 3, all 25 with attempt
    4's 4,096 features, 24 s more), LONG_VIDEO_GOOD_RATIO of a longer one (a dropped frame's
    neighbours are a fraction of a second away, and each attempt on 150 frames takes minutes)."""
    if setting != "auto":
        return float(setting), "as configured"
    if n_frames <= EXHAUSTIVE_MAX_FRAMES:
        return 1.0, f"{n_frames} frames <= {EXHAUSTIVE_MAX_FRAMES}: every frame (each covers views the others miss)"
    return LONG_VIDEO_GOOD_RATIO, (
        f"{n_frames} frames > {EXHAUSTIVE_MAX_FRAMES}: {LONG_VIDEO_GOOD_RATIO:.0%} (neighbours cover a dropped frame)"
    )


def choose_camera_model(setting: str, n_frames: int) -> tuple[str, str]:
    """(COLMAP camera model, why). ``auto``: OPENCV up to LONG_CAPTURE frames, where its two
    focal lengths drifting apart flag a wrong model (the ladder's next step is SIMPLE_RADIAL);
    SIMPLE_RADIAL (COLMAP's own default) beyond, where the many frames of a long video pin one
    focal length and one distortion term down and OPENCV's extra freedom only costs a failed
    attempt (colosseum, 150 frames: OPENCV + global mapping rejected after 253 s, fx 619 px
    against fy 1,128 px; SIMPLE_RADIAL then registered all 150)."""
    if setting != "auto":
        return setting, "as configured"
    if n_frames > LONG_CAPTURE:
        return "SIMPLE_RADIAL", f"{n_frames} frames > {LONG_CAPTURE}: SIMPLE_RADIAL (many frames constrain it)"
    return "OPENCV", f"{n_frames} frames <= {LONG_CAPTURE}: OPENCV (disagreeing focal lengths flag a wrong model)"


def camera_problem(camera) -> str | None:
    """Why a reconstructed camera cannot be right, or None: focal lengths that disagree
    (forward motion or a flat scene leave them unconstrained) or COLMAP's bogus bounds."""
    check = camera_check(camera)
    return None if check is None else check[1]


def camera_check(camera) -> tuple[str, str] | None:
    """(reason code of pipeline.records.CAMERA_PROBLEMS, sentence) of :func:`camera_problem`, or None."""
    fx, fy = float(camera.focal_length_x), float(camera.focal_length_y)
    if max(fx, fy) > MAX_FOCAL_ASPECT * min(fx, fy):
        return CAMERA_FOCAL_DISAGREE, f"its focal lengths disagree (fx {fx:.0f} px, fy {fy:.0f} px)"
    if camera.has_bogus_params(BOGUS_FOCAL_RATIO[0], BOGUS_FOCAL_RATIO[1], BOGUS_EXTRA_PARAM):
        return CAMERA_IMPLAUSIBLE, (
            f"its parameters are implausible ({camera.model.name} " + ", ".join(f"{p:.3g}" for p in camera.params) + ")"
        )
    return None


# Reason codes of a failed reconstruction (:func:`diagnosis`; the stage's error carries it as
# ``reason_code``): nearly blank frames, blurred frames, too few features otherwise, too little
# overlap, or frames that match but do not chain into one model.
DIAGNOSES = ("blank_frames", "blurred_frames", "few_features", "little_overlap", "no_single_model")


def diagnose(
    n_images: int,
    n_registered: int,
    features: list[int],
    verified_pairs: list[int],
    contrast: list[float] | None = None,
    sharp: list[float] | None = None,
    tried: frozenset[str] = frozenset(),
) -> tuple[str, str]:
    """(what went wrong, what to try), chosen from the numbers of a failed reconstruction.

    ``features``/``verified_pairs``: per frame, SIFT features and verified image pairs;
    ``contrast``/``sharp``: per frame grey std and Laplacian variance (from frames.json);
    ``tried``: what the ladder already did ("upsampled", "exhaustive", "global"), not suggested again.
    """
    return diagnosis(n_images, n_registered, features, verified_pairs, contrast, sharp, tried)[1:]


def diagnosis(
    n_images: int,
    n_registered: int,
    features: list[int],
    verified_pairs: list[int],
    contrast: list[float] | None = None,
    sharp: list[float] | None = None,
    tried: frozenset[str] = frozenset(),
) -> tuple[str, str, str]:
    """(reason code of DIAGNOSES, what went wrong, what to try): :func:`diagnose` with its code."""
    med_features = float(np.median(features)) if features else 0.0
    connected = float(np.mean([p > 0 for p in verified_pairs])) if verified_pairs else 0.0
    med_contrast = float(np.median(contrast)) if contrast else None
    med_sharp = float(np.median(sharp)) if sharp else None
    if med_features < FEW_FEATURES:
        if med_contrast is not None and med_contrast < LOW_CONTRAST:
            return (
                "blank_frames",
                f"too few features: the frames are nearly blank (median {med_features:.0f} SIFT features "
                f"per frame, grey-level contrast {med_contrast:.1f})",
                "film a textured subject in even, bright light; avoid plain walls, sky, glossy or "
                "transparent surfaces, and keep the lens clean",
            )
        if med_sharp is not None and med_sharp < BLURRY:
            return (
                "blurred_frames",
                f"too few features because the frames are blurred (median {med_features:.0f} SIFT "
                f"features per frame, sharpness {med_sharp:.1f})",
                "move the camera more slowly, add light (a shorter exposure blurs less) and keep the subject in focus",
            )
        return (
            "few_features",
            f"too few features (median {med_features:.0f} SIFT features per frame)",
            "film a textured subject in even light; avoid blank or shiny surfaces"
            + ("" if "upsampled" in tried else "; or lower sfm.first_octave to -1 to find finer detail"),
        )
    if connected < 0.5:
        blur = (
            f" or motion blur (median sharpness {med_sharp:.1f})"
            if med_sharp is not None and med_sharp < BLURRY
            else ""
        )
        return (
            "little_overlap",
            f"too little overlap between frames{blur}: {connected:.0%} of the frames share a verified "
            f"match with any other frame, although they have features (median {med_features:.0f})",
            "extract more frames (raise frames.target), move more slowly so that consecutive views "
            "overlap" + ("" if "exhaustive" in tried else ", or set sfm.matcher: exhaustive"),
        )
    others = [
        s for s, t in (("sfm.mapper: global", "global"), ("sfm.matcher: exhaustive", "exhaustive")) if t not in tried
    ]
    return (
        "no_single_model",
        f"the frames match ({connected:.0%} have a verified pair) but COLMAP could not chain them into "
        f"one model: too little parallax (turning on the spot) or repeated texture",
        "walk around the subject instead of panning from one place, add frames from in between"
        + (", or try " + " or ".join(others) if others else ""),
    )


def build_vocab_tree(db_path: Path, out_path: Path, threads: int = -1) -> dict | None:
    """A small vocabulary tree (visual index) built from this capture's own SIFT descriptors.

    COLMAP's loop detection retrieves similar frames with a vocabulary tree; its pretrained
    trees are downloaded from the internet, impossible offline. A capture revisits its own
    scene, so a tree clustered from its own descriptors finds those revisits. Returns
    ``{"words", "descriptors"}``, or None when there are too few descriptors to cluster.
    """
    import pycolmap

    db = pycolmap.Database.open(db_path)
    try:
        descs = [db.read_descriptors(im.image_id) for im in db.read_all_images()]
    finally:
        db.close()
    descs = [d for d in descs if len(d.data)]
    if not descs:
        return None
    rng = np.random.default_rng(0)  # a fixed subsample: the same tree every run
    per_image = max(1, VOCAB_MAX_DESCRIPTORS // len(descs))
    sample = np.concatenate([d.data[np.sort(rng.permutation(len(d.data))[:per_image])] for d in descs])
    words = int(min(VOCAB_WORDS, len(sample) // 40))
    if words < 16:
        return None
    index = pycolmap.VisualIndex.create(sample.shape[1], 64)
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words, options.num_iterations, options.num_rounds = words, 20, 1
    options.num_threads = threads
    index.build(options, pycolmap.FeatureDescriptors(descs[0].type, sample).to_float())
    index.write(str(out_path))
    return {"words": words, "descriptors": int(len(sample))}


def _configure_loop_detection(pairing, settings: dict, db_path: Path, work: Path, threads: int) -> dict:
    """Turn on loop detection in ``pairing`` (SequentialPairingOptions) if possible; returns
    what was done, for sfm.json."""
    if not settings["loop_detection"]:
        return {
            "loop_detection": False,
            "note": f"sfm.loop_detection is off: only the sequential overlap of {settings['sequential_overlap']} "
            "frames links the frames; a path that returns to an earlier view does not close",
        }
    vocab = settings["vocab_tree_path"]
    if vocab:
        if not Path(vocab).is_file():
            raise PipelineError(
                STAGE,
                f"sfm.vocab_tree_path {vocab} does not exist: download a COLMAP "
                "vocabulary tree there, or set it to null to build one from the capture",
            )
        info = {"vocab_tree": str(vocab)}
    else:
        vocab = work / "vocab_tree.bin"
        built = build_vocab_tree(db_path, vocab, threads)
        if built is None:
            return {
                "loop_detection": False,
                "note": "too few features to build a vocabulary tree: loop detection is off",
            }
        info = {"vocab_tree": "built from this capture's features (no pretrained tree offline)", **built}
    pairing.loop_detection = True
    pairing.vocab_tree_path = str(vocab)
    pairing.loop_detection_period = LOOP_PERIOD
    pairing.loop_detection_num_images = LOOP_NUM_IMAGES
    pairing.loop_detection_max_num_features = LOOP_MAX_FEATURES
    return {"loop_detection": True, "loop_period": LOOP_PERIOD, "loop_num_images": LOOP_NUM_IMAGES, **info}


def _read_frames_report(path: Path | None) -> FramesRecord | None:
    """extract_frames' frames.json, checked; None when there is none (the frames came from elsewhere)."""
    if path is None or not Path(path).exists():
        return None
    return FramesRecord.read(path, STAGE)


def _focal_prior(frames: FramesRecord | None) -> tuple[float | None, str]:
    """(initial focal length in px, why) from extract_frames' report: the photos' EXIF focal
    length (see pipeline.video.focal_prior), else None and COLMAP's own start."""
    summary = frames.summary if frames is not None else {}
    if "focal_prior" in summary:
        return summary.get("focal_prior_px"), summary["focal_prior"]
    kind = frames.kind if frames is not None else None
    return None, (
        f"{'a video carries' if kind == 'video' else 'no frames.json with'} no focal length: "
        "COLMAP starts from 1.2 x the longer side"
    )


def _match_stats(db, image_ids: dict[int, str]) -> tuple[dict[str, int], list[int]]:
    """Verified pairs per image name and the inlier count of every verified pair."""
    import pycolmap

    pair_ids, geometries = db.read_two_view_geometries()
    per_image = {name: 0 for name in image_ids.values()}
    inliers = []
    for pair_id, geom in zip(pair_ids, geometries):
        n = len(geom.inlier_matches)
        if n < MIN_PAIR_INLIERS:
            continue
        inliers.append(n)
        for image_id in pycolmap.pair_id_to_image_pair(pair_id):
            if image_id in image_ids:
                per_image[image_ids[image_id]] += 1
    return per_image, inliers


def _image_reprojection_error(rec, image) -> float | None:
    """Mean reprojection error (px) of one registered image's triangulated observations."""
    obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
    if not obs:
        return None
    xy = np.array([o[0] for o in obs])
    xyz = np.array([o[1] for o in obs])
    w2c = image.cam_from_world().matrix()
    cam = xyz @ w2c[:, :3].T + w2c[:, 3]
    proj = image.camera.img_from_cam(cam, check_cheirality=False)
    return float(np.linalg.norm(proj - xy, axis=1).mean())


def _pick_largest(models: dict) -> tuple[object | None, list[int]]:
    sizes = {k: m.num_reg_images() for k, m in models.items()}
    if not sizes:
        return None, []
    best = max(sizes, key=lambda k: (sizes[k], -k))
    return models[best], sorted(sizes.values(), reverse=True)


@contextlib.contextmanager
def _phase(seconds: dict[str, float], name: str):
    """Time one phase, adding to ``seconds[name]``, with a progress line before and after."""
    print(f"[{STAGE}] {name} ...", flush=True)
    t0 = time.perf_counter()
    yield
    spent = time.perf_counter() - t0
    seconds[name] = round(seconds.get(name, 0.0) + spent, 3)
    print(f"[{STAGE}] {name}: {spent:.1f} s", flush=True)


# ----------------------------------------------------------------------------- the attempts


@dataclasses.dataclass(frozen=True)
class Attempt:
    """The settings of one try at a model; ``change`` says what differs from the one before."""

    change: str
    first_octave: int
    max_num_features: int
    matcher: str  # sequential | exhaustive
    overlap: int
    quadratic: bool
    camera_model: str
    mapper: str  # incremental | global
    relaxed: bool = False  # RELAXED_MAPPER thresholds (incremental)
    change_code: str = "as_configured"  # ``change`` as a code of pipeline.records.ATTEMPT_CHANGES

    @property
    def features_key(self) -> tuple[int, int]:
        """Attempts with the same key share one database (their features)."""
        return self.first_octave, self.max_num_features

    def describe(self) -> str:
        pairs = (
            f"sequential (overlap {self.overlap}{', quadratic' if self.quadratic else ''})"
            if self.matcher == "sequential"
            else "exhaustive"
        )
        return (
            f"first_octave {self.first_octave}, {self.max_num_features} features, {pairs}, "
            f"{self.camera_model}, {self.mapper}{' (relaxed thresholds)' if self.relaxed else ''}"
        )

    def as_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in ("change", "change_code")}


# Each ladder step: (the previous attempt, the frame count, the previous outcome) -> the next
# attempt, or None when the change does not apply (already made, or it cannot change anything).


def _simpler_camera(a: Attempt, n_frames: int, last: Outcome) -> Attempt | None:
    if a.camera_model in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):
        return None
    return dataclasses.replace(
        a,
        camera_model="SIMPLE_RADIAL",
        change_code="simple_radial",
        change="SIMPLE_RADIAL camera (one focal length, one distortion term)",
    )


def _relaxed_thresholds(a: Attempt, n_frames: int, last: Outcome) -> Attempt | None:
    if a.relaxed or a.mapper != "incremental":
        return None
    return dataclasses.replace(
        a, relaxed=True, change_code="relaxed_thresholds", change="relaxed initial-pair and registration thresholds"
    )


def _more_pairs(a: Attempt, n_frames: int, last: Outcome) -> Attempt | None:
    if a.matcher == "exhaustive":
        return None
    if n_frames <= EXHAUSTIVE_LADDER_MAX_FRAMES:
        return dataclasses.replace(
            a, matcher="exhaustive", change_code="exhaustive", change="exhaustive matching (every pair)"
        )
    return dataclasses.replace(
        a,
        overlap=2 * a.overlap,
        quadratic=True,
        change_code="wider_sequential",
        change=f"wider sequential matching (overlap {2 * a.overlap}, quadratic)",
    )


def _finer_features(a: Attempt, n_frames: int, last: Outcome) -> Attempt | None:
    if a.first_octave > -1:
        return dataclasses.replace(
            a, first_octave=-1, change_code="upsampled", change="upsampled SIFT (first_octave -1)"
        )
    # More features only help when the extraction was cut off at the cap.
    capped = np.median(list(last.features.values()) or [0]) >= 0.9 * a.max_num_features
    if capped and a.max_num_features < 16384:
        return dataclasses.replace(
            a,
            max_num_features=2 * a.max_num_features,
            change_code="more_features",
            change=f"more SIFT features ({2 * a.max_num_features})",
        )
    return None


def _other_mapper(a: Attempt, n_frames: int, last: Outcome) -> Attempt | None:
    if a.mapper == "global":
        return dataclasses.replace(
            a, mapper="incremental", change_code="incremental_mapper", change="incremental mapper (COLMAP)"
        )
    return dataclasses.replace(
        a, mapper="global", relaxed=False, change_code="global_mapper", change="global mapper (GLOMAP)"
    )


# Cheapest first: the first two only map again, the third adds pairs, the fourth extracts again.
LADDER = (_simpler_camera, _relaxed_thresholds, _more_pairs, _finer_features, _other_mapper)


@dataclasses.dataclass
class Outcome:
    """What one attempt gave: the largest model (or None), its sizes and statistics."""

    attempt: Attempt
    rec: object | None
    models: list[int]
    registered: set[str]
    seconds: dict[str, float]
    features: dict[str, int]
    pairs_per_image: dict[str, int]
    pair_inliers: list[int]
    matching: dict
    database: Path
    problem: str | None = None  # why its camera cannot be right (camera_problem)
    problem_code: str | None = None  # the same as a code (camera_check)
    error: float = float("inf")  # mean reprojection error (px) of the model
    camera: dict | None = None  # its camera model and parameters

    def rank(self) -> tuple:
        """Better models rank higher: a plausible camera, more frames, a lower reprojection error."""
        return self.problem is None and bool(self.models), len(self.registered), -self.error


class Workspace:
    """The databases of one run, one per SIFT setting: features are extracted once per setting
    and matches only added, so an attempt that changes only the mapping reuses both."""

    def __init__(
        self,
        root: Path,
        images_dir: Path,
        names: list[str],
        settings: dict,
        threads: int,
        device,
        focal_prior: float | None = None,
    ):
        self.root, self.images_dir, self.names = root, images_dir, names
        self.settings, self.threads, self.device = settings, threads, device
        self.focal_prior = focal_prior  # px, from the photos' EXIF (frames.json), or None
        self.matched: dict[tuple, set] = {}  # features_key -> pairings matched so far
        self.matching: dict[tuple, dict] = {}  # features_key -> what the matching did (sfm.json)

    def folder(self, attempt: Attempt) -> Path:
        fo, n = attempt.features_key
        return self.root / f"features_o{fo}_n{n}"

    def database(self, attempt: Attempt, seconds: dict) -> Path:
        """The attempt's database with its features and matches, made or completed as needed."""
        folder = self.folder(attempt)
        db_path = folder / "database.db"
        if attempt.features_key not in self.matched:
            folder.mkdir(parents=True)
            with _phase(seconds, "features"):
                extract_features(db_path, self.images_dir, self.names, attempt, self.threads, self.device)
            self.matched[attempt.features_key] = set()
        self._match(attempt, db_path, seconds)
        set_camera_model(db_path, attempt.camera_model, self.focal_prior)
        return db_path

    def _match(self, attempt: Attempt, db_path: Path, seconds: dict) -> None:
        import pycolmap

        done = self.matched[attempt.features_key]
        pairing_key = (
            ("exhaustive",) if attempt.matcher == "exhaustive" else ("sequential", attempt.overlap, attempt.quadratic)
        )
        if pairing_key in done or ("exhaustive",) in done:
            return  # COLMAP skips pairs already matched anyway
        options = pycolmap.FeatureMatchingOptions()
        options.num_threads = self.threads
        info = {"method": attempt.matcher}
        with _phase(seconds, f"matching ({attempt.matcher})"):
            if attempt.matcher == "sequential":
                pairing = pycolmap.SequentialPairingOptions(
                    overlap=attempt.overlap, quadratic_overlap=attempt.quadratic
                )
                info.update(_configure_loop_detection(pairing, self.settings, db_path, db_path.parent, self.threads))
                info.update(overlap=attempt.overlap, quadratic=attempt.quadratic)
                pycolmap.match_sequential(
                    db_path, matching_options=options, pairing_options=pairing, device=self.device
                )
            else:
                pycolmap.match_exhaustive(db_path, matching_options=options, device=self.device)
        done.add(pairing_key)
        self.matching[attempt.features_key] = info


def extract_features(db_path: Path, images_dir: Path, names: list[str], attempt: Attempt, threads: int, device) -> None:
    """SIFT features of ``names`` into a new database, one camera shared by all frames."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = attempt.max_num_features
    extraction.sift.first_octave = attempt.first_octave
    extraction.num_threads = threads
    pycolmap.extract_features(
        db_path,
        images_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=pycolmap.ImageReaderOptions(camera_model=attempt.camera_model),
        extraction_options=extraction,
        device=device,
    )


def set_camera_model(db_path: Path, model: str, focal_prior: float | None = None) -> None:
    """Start the database's camera(s) afresh as ``model`` (same size and initial focal length,
    or ``focal_prior`` px marked as a prior: COLMAP then starts from calibrated two-view
    geometry), so that the next mapping estimates that model; the features and matches stay."""
    import pycolmap

    db = pycolmap.Database.open(db_path)
    try:
        for cam in db.read_all_cameras():
            if cam.model.name == model and (focal_prior is None or cam.has_prior_focal_length):
                continue
            focal = cam.mean_focal_length() if focal_prior is None else focal_prior
            fresh = pycolmap.Camera.create_from_model_name(cam.camera_id, model, focal, cam.width, cam.height)
            fresh.has_prior_focal_length = cam.has_prior_focal_length or focal_prior is not None
            db.update_camera(fresh)
    finally:
        db.close()


def probe_features(tmp: Path, images_dir: Path, names: list[str], max_num_features: int, threads: int, device) -> float:
    """Median SIFT features at full size (first octave 0) of PROBE_FRAMES evenly spaced frames."""
    import pycolmap

    picked = [names[i] for i in np.unique(np.linspace(0, len(names) - 1, PROBE_FRAMES).round().astype(int))]
    db_path = tmp / "probe.db"
    probe = Attempt("probe", 0, max_num_features, "exhaustive", 0, False, "SIMPLE_PINHOLE", "incremental")
    extract_features(db_path, images_dir, picked, probe, threads, device)
    db = pycolmap.Database.open(db_path)
    try:
        counts = [db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()]
    finally:
        db.close()
    db_path.unlink()
    return float(np.median(counts)) if counts else 0.0


def map_frames(
    db_path: Path,
    images_dir: Path,
    models_dir: Path,
    attempt: Attempt,
    seed: int,
    threads: int,
    n_frames: int,
    progress: bool,
) -> dict:
    """COLMAP's incremental (seeded) or global mapper on the database; ``{index: Reconstruction}``."""
    import pycolmap

    from pipeline.progress import bar as progress_bar

    if attempt.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = seed
        options.num_threads = threads
        return pycolmap.global_mapping(db_path, images_dir, models_dir, options=options)
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = seed
    options.num_threads = threads
    for key, value in {**MAPPER_BA, **(MAPPER_SPEED if n_frames > LONG_CAPTURE else {})}.items():
        setattr(options, key, value)
    if attempt.relaxed:
        for key, value in RELAXED_MAPPER.items():
            setattr(options.mapper, key, value)
    registering = progress_bar(total=n_frames, desc=f"{STAGE}: registered", unit="frame", disable=not progress)
    try:
        return pycolmap.incremental_mapping(
            db_path,
            images_dir,
            models_dir,
            options=options,
            initial_image_pair_callback=lambda: registering.update(2),
            next_image_callback=lambda: registering.update(1),
        )
    finally:
        registering.close()


def try_attempt(attempt: Attempt, workspace: Workspace, seconds: dict, seed: int, progress: bool) -> Outcome:
    """Run one attempt (extracting and matching only what its database lacks); time it into
    the attempt's own seconds and the stage's ``seconds``."""
    import pycolmap

    own: dict[str, float] = {}
    db_path = workspace.database(attempt, own)
    db = pycolmap.Database.open(db_path)
    try:
        ids = {im.image_id: im.name for im in db.read_all_images()}
        features = {name: int(db.num_keypoints_for_image(i)) for i, name in ids.items()}
        pairs_per_image, pair_inliers = _match_stats(db, ids)
    finally:
        db.close()
    models_dir = workspace.root / "models"
    models_dir.mkdir()
    with _phase(own, f"mapping ({attempt.mapper})"):
        models = map_frames(
            db_path, workspace.images_dir, models_dir, attempt, seed, workspace.threads, len(workspace.names), progress
        )
    shutil.rmtree(models_dir)
    rec, sizes = _pick_largest(models)
    registered = {im.name for im in rec.images.values() if im.has_pose} if rec is not None else set()
    for name, s in own.items():
        seconds[name] = round(seconds.get(name, 0.0) + s, 3)
    outcome = Outcome(
        attempt,
        rec,
        sizes,
        registered,
        own,
        features,
        pairs_per_image,
        pair_inliers,
        dict(workspace.matching.get(attempt.features_key, {})),
        db_path,
    )
    if rec is not None:
        cam = next(iter(rec.cameras.values()))
        outcome.problem_code, outcome.problem = camera_check(cam) or (None, None)
        outcome.error = float(rec.compute_mean_reprojection_error())
        outcome.camera = {"model": cam.model.name, "params": [round(float(p), 6) for p in cam.params]}
    return outcome


def attempt_record(i: int, outcome: Outcome, total: int, kept: bool) -> dict:
    """One attempt as sfm.json lists it."""
    a = outcome.attempt
    spent = sum(outcome.seconds.values())
    summary = (
        f"{i}. {a.change}: {len(outcome.registered)}/{total} in {spent:.0f} s"
        + (f", models {outcome.models}" if len(outcome.models) > 1 else "")
        + (f"; rejected: {outcome.problem}" if outcome.problem else "")
    )
    return {
        "attempt": i,
        "change": a.change,
        "change_code": a.change_code,
        "settings": a.as_dict(),
        "described": a.describe(),
        "seconds": outcome.seconds,
        "registered": len(outcome.registered),
        "total": total,
        "models": outcome.models,
        "mean_reprojection_error_px": round(outcome.error, 4) if np.isfinite(outcome.error) else None,
        "camera": outcome.camera,
        "camera_problem": outcome.problem,
        "camera_problem_code": outcome.problem_code,
        "kept": kept,
        "summary": summary,
    }


def next_attempt(previous: Attempt, steps: list, n_frames: int, last: Outcome) -> Attempt | None:
    """The next ladder step that applies, added to ``previous`` (steps taken are popped)."""
    while steps:
        attempt = steps.pop(0)(previous, n_frames, last)
        if attempt is not None:
            return attempt
    return None


def good_enough(outcome: Outcome, n_frames: int, good_ratio: float) -> bool:
    return outcome.problem is None and len(outcome.registered) >= good_ratio * n_frames


def run_ladder(
    first: Attempt, workspace: Workspace, seconds: dict, settings: dict, good_ratio: float, progress: bool
) -> tuple[Outcome, list[Outcome]]:
    """Try ``first``, then one ladder step more each time, until an outcome registers
    ``good_ratio`` of the frames (the resolved ``sfm.good_ratio``) or ``sfm.attempts`` are
    spent; returns (the best outcome, all of them in order)."""
    n = len(workspace.names)
    steps, tried = list(LADDER), []
    attempt, best = first, None
    while attempt is not None:
        print(f"[{STAGE}] attempt {len(tried) + 1}: {attempt.change} ({attempt.describe()})", flush=True)
        outcome = try_attempt(attempt, workspace, seconds, settings["seed"], progress)
        tried.append(outcome)
        print(
            f"[{STAGE}] attempt {len(tried)}: registered {len(outcome.registered)}/{n}, models {outcome.models}"
            + (f"; rejected: {outcome.problem}" if outcome.problem else ""),
            flush=True,
        )
        if best is None or outcome.rank() > best.rank():
            if best is not None:
                best.rec = None  # keep only the best model in memory
            best = outcome
        else:
            outcome.rec = None
        if good_enough(best, n, good_ratio) or len(tried) >= settings["attempts"]:
            break
        attempt = next_attempt(attempt, steps, n, outcome)
    return best, tried


# ----------------------------------------------------------------------------- the stage


def _first_attempt(
    settings: dict, tmp: Path, images_dir: Path, names: list[str], source_kind: str | None, threads: int, device
) -> tuple[Attempt, dict]:
    """The resolved settings of attempt 1 and what each ``auto`` became (for sfm.json)."""
    matcher, matcher_why = choose_matcher(settings["matcher"], source_kind, len(names))
    probe = None
    if settings["first_octave"] == "auto":
        probe = probe_features(tmp, images_dir, names, settings["max_num_features"], threads, device)
    first_octave, octave_why = choose_first_octave(settings["first_octave"], probe)
    mapper, mapper_why = choose_mapper(settings["mapper"], len(names))
    camera_model, camera_why = choose_camera_model(settings["camera_model"], len(names))
    good_ratio, good_why = choose_good_ratio(settings["good_ratio"], len(names))
    first = Attempt(
        "as configured",
        first_octave,
        settings["max_num_features"],
        matcher,
        settings["sequential_overlap"],
        settings["quadratic_overlap"],
        camera_model,
        mapper,
    )
    resolved = {
        "first_octave": {"setting": settings["first_octave"], "value": first_octave, "why": octave_why},
        "matcher": {"setting": settings["matcher"], "value": matcher, "why": matcher_why},
        "mapper": {"setting": settings["mapper"], "value": mapper, "why": mapper_why},
        "camera_model": {"setting": settings["camera_model"], "value": camera_model, "why": camera_why},
        "good_ratio": {"setting": settings["good_ratio"], "value": good_ratio, "why": good_why},
    }
    if probe is not None:
        resolved["first_octave"]["probe_median_features"] = probe
    return first, resolved


def _failure(
    images_dir: Path,
    names: list[str],
    best: Outcome,
    tried: list[Outcome],
    settings: dict,
    by_file: dict[str, FrameRecord],
) -> PipelineError:
    """The error when no attempt is good enough: the numbers, a diagnosis, the attempts. The
    error's ``reason_code`` is the diagnosis's (one of DIAGNOSES)."""
    last = tried[-1]  # the widest settings: its statistics say most
    done = frozenset(
        t
        for o in tried
        for t, hit in (
            ("upsampled", o.attempt.first_octave < 0),
            ("exhaustive", o.attempt.matcher == "exhaustive"),
            ("global", o.attempt.mapper == "global"),
        )
        if hit
    )
    code, what, todo = diagnosis(
        len(names),
        len(best.registered),
        [last.features.get(n, 0) for n in names],
        [last.pairs_per_image.get(n, 0) for n in names],
        [by_file[n].contrast for n in names if n in by_file and by_file[n].contrast is not None] or None,
        [by_file[n].sharpness for n in names if n in by_file and by_file[n].sharpness is not None] or None,
        done,
    )
    ratio = len(best.registered) / len(names)
    camera = (
        f" but {best.problem}, so its poses cannot be trusted"
        if best.problem and ratio >= settings["min_registered_ratio"]
        else ""
    )
    listing = "; ".join(attempt_record(i, o, len(names), False)["summary"] for i, o in enumerate(tried, 1))
    error = PipelineError(
        STAGE,
        f"COLMAP registered {len(best.registered)} of the {len(names)} frames in {images_dir} "
        f"({ratio:.0%}; sfm.min_registered_ratio is {settings['min_registered_ratio']:.0%}){camera}. "
        f"Likely cause: {what}. What to try: {todo}. "
        f"(median features per frame {np.median(list(last.features.values()) or [0]):.0f}, "
        f"verified pairs {len(last.pair_inliers)}, median inliers per pair "
        f"{np.median(last.pair_inliers) if last.pair_inliers else 0:.0f}, models {best.models}.) "
        f"Tried {len(tried)} attempt{'s' if len(tried) > 1 else ''} (sfm.attempts is {settings['attempts']}): "
        f"{listing}",
    )
    error.reason_code = code
    return error


def write_model(rec, tmp: Path, seconds: dict) -> None:
    with _phase(seconds, "writing model"):
        sparse = tmp / "sparse" / "0"
        sparse.mkdir(parents=True)
        rec.write_binary(sparse)
        # The same model as text (cameras.txt, images.txt, points3D.txt, ...): what COLMAP's
        # GUI, instant-ngp's colmap2nerf.py and most other tools read; readers prefer the .bin.
        rec.write_text(sparse)
        rec.export_PLY(tmp / "points3D.ply")


def undistort_frames(
    camera,
    pinhole,
    images_dir: Path,
    undistorted_dir: Path,
    registered: set[str],
    threads: int,
    seconds: dict,
    progress: bool,
) -> float:
    """Write the registered frames undistorted to ``pinhole`` (:func:`pinhole_camera`);
    returns the fraction of pixels that map from outside the frame."""
    from pipeline.progress import bar as progress_bar

    with _phase(seconds, "undistortion"):
        blank = 0.0
        with atomic_dir(undistorted_dir) as und:
            if camera.model.name in PINHOLE_MODELS:
                for name in sorted(registered):
                    shutil.copyfile(images_dir / name, und / name)
                return blank
            map_x, map_y, blank = undistortion_maps(camera, pinhole)

            def undistort(name: str) -> None:
                image = cv2.imread(str(images_dir / name), cv2.IMREAD_UNCHANGED)
                flat = cv2.remap(image, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
                cv2.imwrite(str(und / name), flat, [cv2.IMWRITE_PNG_COMPRESSION, 3])

            # OpenCV releases the GIL: threads overlap PNG decoding, remapping and encoding.
            workers = threads if threads > 0 else (os.cpu_count() or 1)
            with ThreadPoolExecutor(max_workers=workers) as pool:
                for _ in progress_bar(
                    pool.map(undistort, sorted(registered)),
                    total=len(registered),
                    desc=f"{STAGE}: undistort",
                    disable=not progress,
                ):
                    pass
    return blank


def _why_not_registered(features: int, verified_pairs: int, models: list[int]) -> tuple[str, str]:
    """(reason code of pipeline.records.IMAGE_REASONS, sentence) for a frame the model left out."""
    if features < FEW_FEATURES:
        return IMAGE_FEW_FEATURES, f"not registered: too few features ({features})"
    if verified_pairs == 0:
        return IMAGE_NO_MATCH, "not registered: no verified match with any other frame"
    if len(models) > 1:
        return IMAGE_SEPARATE_MODEL, "not registered: matched, but in a smaller separate model"
    return IMAGE_NO_POSE, "not registered: matched, but its pose could not be estimated"


def image_entries(rec, names: list[str], best: Outcome) -> list[dict]:
    """Per frame: features, verified pairs, and either its points and error or why it is missing."""
    registered = best.registered
    errors = {im.name: _image_reprojection_error(rec, im) for im in rec.images.values() if im.has_pose}
    points = {im.name: int(im.num_points3D) for im in rec.images.values() if im.has_pose}
    entries = []
    for name in names:
        entry = {
            "name": name,
            "registered": name in registered,
            "features": best.features.get(name, 0),
            "verified_pairs": best.pairs_per_image.get(name, 0),
        }
        if name in registered:
            err = errors.get(name)
            entry.update(points3D=points[name], reprojection_error_px=None if err is None else round(err, 4))
        else:
            code, why = _why_not_registered(entry["features"], entry["verified_pairs"], best.models)
            entry.update(status=why, reason_code=code)
        entries.append(entry)
    return entries


def run_sfm(
    images_dir: str | Path,
    out_dir: str | Path,
    undistorted_dir: str | Path,
    settings: dict,
    frames_report: str | Path | None = None,
    progress: bool = True,
    threads: int | None = None,
) -> dict:
    """COLMAP on the frames of ``images_dir``; returns the report also written as ``sfm.json``.

    ``settings`` is the ``sfm`` config section. ``frames_report`` (frames.json of
    extract_frames) tells video from photos, and gives contrast/sharpness for the diagnosis.
    ``threads``: CPU threads for COLMAP; None: ``sfm.threads`` (-1: all cores).
    """
    images_dir, out_dir, undistorted_dir = Path(images_dir), Path(out_dir), Path(undistorted_dir)
    names = _frame_names(images_dir)
    frames = _read_frames_report(frames_report)
    run = _configure_colmap(images_dir, undistorted_dir, names, settings, frames, threads)
    with atomic_dir(out_dir) as tmp:
        with _phase(run.seconds, "settings (auto)"):
            first, resolved = _first_attempt(settings, tmp, images_dir, names, run.source_kind, run.threads, run.device)
        prior = _focal_prior(frames)
        workspace = Workspace(tmp / "work", images_dir, names, settings, run.threads, run.device, prior[0])
        good_ratio = resolved["good_ratio"]["value"]
        best, tried = run_ladder(first, workspace, run.seconds, settings, good_ratio, progress)
        _require_good(run, best, tried)
        camera, pinhole, blank = _keep_best(run, best, workspace, tmp, progress)
        report = _sfm_report(run, resolved, prior, best, tried, camera, pinhole, blank)
        SfmRecord.from_json(report, out_dir / "sfm.json", STAGE, writing=True)
        write_json(tmp / "sfm.json", report)
    _print_outcome(report, len(tried), out_dir)
    return report


@dataclasses.dataclass
class _Run:
    """What one run of the stage was given and set up: its frames, settings, COLMAP threads
    and device, and the clocks sfm.json reports."""

    images_dir: Path
    undistorted_dir: Path
    names: list[str]
    settings: dict
    frames: FramesRecord | None  # extract_frames' report, if given
    threads: int
    device: object  # pycolmap.Device
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)  # phase -> wall seconds
    # CPU seconds of all threads at the start: on a busy machine the wall time says less.
    cpu0: float = dataclasses.field(default_factory=time.process_time)

    @property
    def source_kind(self) -> str | None:
        return self.frames.kind if self.frames is not None else None

    @property
    def repeatable(self) -> bool:
        return self.threads == 1


def _frame_names(images_dir: Path) -> list[str]:
    if not images_dir.is_dir():
        raise PipelineError(STAGE, f"frame folder {images_dir} does not exist: run extract_frames first")
    names = list_images(images_dir)
    if len(names) < 2:
        raise PipelineError(
            STAGE,
            f"{images_dir} holds {len(names)} frames; SfM needs many overlapping "
            "views: run extract_frames on a longer video or more photos",
        )
    return names


def _configure_colmap(
    images_dir: Path,
    undistorted_dir: Path,
    names: list[str],
    settings: dict,
    frames: FramesRecord | None,
    threads: int | None,
) -> _Run:
    """COLMAP's logging, threads, device and seed for this run."""
    import pycolmap

    if not settings["verbose"]:
        pycolmap.logging.minloglevel = 2  # COLMAP's INFO/WARNING lines; errors still show
    threads = settings["threads"] if threads is None else threads
    # One CPU thread is repeatable; a GPU's SIFT and matching need not be.
    device = pycolmap.Device.cpu if threads == 1 else pycolmap.Device.auto
    pycolmap.set_random_seed(settings["seed"])
    return _Run(images_dir, undistorted_dir, names, settings, frames, threads, device)


def _require_good(run: _Run, best: Outcome, tried: list[Outcome]) -> None:
    """Fail (with a diagnosis) unless the best model is plausible and registers enough frames."""
    ratio = len(best.registered) / len(run.names)
    if best.rec is None or best.problem or ratio < run.settings["min_registered_ratio"]:
        by_file = run.frames.by_file() if run.frames is not None else {}
        raise _failure(run.images_dir, run.names, best, tried, run.settings, by_file)


def _keep_best(run: _Run, best: Outcome, workspace: Workspace, tmp: Path, progress: bool):
    """Move the best attempt's database into ``tmp``, write its model and the undistorted
    frames; returns (its camera, the pinhole camera undistorted to, the border fraction)."""
    # The kept attempt's database (and vocabulary tree) are the ones the model came from.
    for item in best.database.parent.iterdir():
        item.rename(tmp / item.name)
    shutil.rmtree(workspace.root)
    write_model(best.rec, tmp, run.seconds)
    camera = next(iter(best.rec.cameras.values()))
    pinhole = pinhole_camera(camera)
    blank = undistort_frames(
        camera, pinhole, run.images_dir, run.undistorted_dir, best.registered, run.threads, run.seconds, progress
    )
    return camera, pinhole, blank


def _repeatable_note(threads: int) -> str:
    if threads == 1:
        return "one COLMAP thread on the CPU: the same frames and settings give the same poses"
    return (
        f"{'all cores' if threads < 0 else f'{threads} threads'}: multi-threaded matching and bundle "
        "adjustment vary slightly run to run (sfm.threads: 1 repeats exactly)"
    )


def _sfm_report(
    run: _Run,
    resolved: dict,
    prior: tuple[float | None, str],
    best: Outcome,
    tried: list[Outcome],
    camera,
    pinhole,
    blank: float,
) -> dict:
    """sfm.json (the keys of pipeline.records.SfmRecord)."""
    rec, names = best.rec, run.names
    return {
        "stage": STAGE,
        "images_dir": str(run.images_dir),
        "undistorted_dir": str(run.undistorted_dir),
        "source_kind": run.source_kind,
        "settings": dict(run.settings),
        "auto": resolved,
        "threads": run.threads,
        "repeatable": run.repeatable,
        "repeatable_note": _repeatable_note(run.threads),
        "registered": len(best.registered),
        "total": len(names),
        "registered_ratio": round(len(best.registered) / len(names), 4),
        "dropped": [n for n in names if n not in best.registered],
        "models": best.models,
        "points3D": int(rec.num_points3D()),
        "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
        "attempt_kept": tried.index(best) + 1,
        "attempts": [attempt_record(i, o, len(names), o is best) for i, o in enumerate(tried, 1)],
        "matching": {
            **best.matching,
            "verified_pairs": len(best.pair_inliers),
            "median_inliers": float(np.median(best.pair_inliers)) if best.pair_inliers else 0.0,
        },
        "camera": {
            "model": camera.model.name,
            "width": int(camera.width),
            "height": int(camera.height),
            "params": [float(p) for p in camera.params],
            "params_info": camera.params_info,
        },
        "focal_prior": {"px": prior[0], "why": prior[1]},
        "undistorted_camera": {
            "camera_model": "PINHOLE",
            **pinhole_intrinsics(pinhole),
            "border_fraction": round(blank, 5),
        },
        "timings_s": run.seconds,
        "cpu_s": round(time.process_time() - run.cpu0, 1),
        "images": image_entries(rec, names, best),
    }


def _print_outcome(report: dict, attempts: int, out_dir: Path) -> None:
    dropped, total = report["dropped"], report["total"]
    if dropped:
        shown = ", ".join(dropped[:20]) + (f" ... ({len(dropped)} in all)" if len(dropped) > 20 else "")
        print(f"[{STAGE}] warning: {len(dropped)} of {total} frames not registered, continuing without them: {shown}")
    print(
        f"[{STAGE}] registered {report['registered']}/{total} frames (attempt {report['attempt_kept']} of "
        f"{attempts}), {report['points3D']} points, mean reprojection error "
        f"{report['mean_reprojection_error_px']:.3f} px -> {out_dir}"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    parser.add_argument("--images", required=True, help="frame folder, e.g. data/<scene>/images")
    parser.add_argument(
        "--frames-json",
        default=None,
        help="frames.json of extract_frames (video or photos; contrast for the diagnosis)",
    )
    parser.add_argument("--out", required=True, help="COLMAP folder to write, e.g. data/<scene>/colmap")
    parser.add_argument(
        "--undistorted", required=True, help="folder for the undistorted frames, e.g. data/<scene>/images_undistorted"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU threads for COLMAP, overriding sfm.threads (-1: all cores; 1: repeatable)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    settings = settings_from_args(args)["sfm"]
    run_sfm(args.images, args.out, args.undistorted, settings, args.frames_json, not args.no_progress, args.threads)
