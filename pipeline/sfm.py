"""Stage ``sfm``: frames -> COLMAP sparse model (pycolmap 4): one shared camera's intrinsics, poses.

Phases (each timed in ``sfm.json``):

1. SIFT features, one camera shared by all frames (``CameraMode.SINGLE``) of model
   ``sfm.camera_model``; CPU or GPU as available.
2. Matching. ``sfm.matcher: auto`` matches video frames sequentially (each frame with the
   next ``sequential_overlap`` frames, plus 2, 4, 8, ... ahead with ``quadratic_overlap``)
   with loop detection, and photos exhaustively (their order means nothing). Loop detection
   retrieves earlier views a path returns to (closing an orbit) with a vocabulary tree;
   COLMAP downloads its pretrained trees from the internet, impossible offline, so unless
   ``sfm.vocab_tree_path`` names a local file a small tree is built from the capture's own
   descriptors. ``sfm.loop_detection: false`` leaves just the overlap; ``sfm.json`` says which.
3. Mapping: incremental (seeded) or global (GLOMAP). When the frames split into several
   models, the one with most registered frames is kept.
4. Undistortion to a pinhole camera with the same focal length, principal point and image
   size (so the pixel grid, and the K in the JSON, stay those of the frames; pixels that map
   from outside the frame repeat the border, and their fraction is reported). Only
   registered frames are written.

Outputs: ``<out>/{database.db, sparse/0/{cameras,images,points3D}.{bin,txt}, points3D.ply, sfm.json}``
(the model in COLMAP's binary and text formats; the sparse points as a binary PLY with colours)
and the undistorted frames in ``--undistorted``. When too few frames register, the stage fails
with a diagnosis chosen from the numbers (features per frame, verified pairs) and leaves no
output behind.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from pipeline import PipelineError
from pipeline.io import atomic_dir, write_json

STAGE = "sfm"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# Camera models whose undistortion is the identity: their frames are copied byte for byte.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")

# Diagnosis thresholds (COLMAP needs roughly 100+ good matches for an initial pair).
FEW_FEATURES = 150          # median SIFT features per frame below this: "too few features"
LOW_CONTRAST = 6.0          # grey-level standard deviation below this: a flat, blank frame
BLURRY = 20.0               # variance of the Laplacian below this (with contrast): blurred
MIN_PAIR_INLIERS = 15       # a verified pair needs this many inliers (COLMAP's min_num_matches)

# Loop detection (sequential matching): every LOOP_PERIOD-th frame retrieves its LOOP_NUM_IMAGES
# most similar frames, using at most LOOP_MAX_FEATURES features each. The vocabulary built from
# the capture has up to VOCAB_WORDS words clustered from up to VOCAB_MAX_DESCRIPTORS descriptors
# (a few seconds on 2 cores; COLMAP's pretrained trees have 32K-1M words for large collections).
LOOP_PERIOD = 10          # COLMAP's default period
LOOP_NUM_IMAGES = 10
LOOP_MAX_FEATURES = 1024
VOCAB_WORDS = 1024
VOCAB_MAX_DESCRIPTORS = 40_000


# ----------------------------------------------------------------------------- helpers

def list_images(images_dir: Path) -> list[str]:
    return sorted(p.name for p in images_dir.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def pinhole_intrinsics(camera) -> dict:
    """The pinhole camera frames are undistorted to: same focal, principal point and size."""
    return {"fl_x": float(camera.focal_length_x), "fl_y": float(camera.focal_length_y),
            "cx": float(camera.principal_point_x), "cy": float(camera.principal_point_y),
            "w": int(camera.width), "h": int(camera.height)}


def undistortion_maps(camera) -> tuple[np.ndarray, np.ndarray, float]:
    """cv2.remap maps (H, W) float32 from the pinhole image back into the distorted frame.

    Works for any COLMAP model (``img_from_cam`` applies its distortion). COLMAP puts pixel
    centres at +0.5, OpenCV's remap at integers: hence the -0.5. Also returns the fraction
    of pinhole pixels whose source lies outside the frame.
    """
    k = pinhole_intrinsics(camera)
    w, h = k["w"], k["h"]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - k["cx"]) / k["fl_x"], (v - k["cy"]) / k["fl_y"], np.ones_like(u)], -1)
    src = camera.img_from_cam(rays.reshape(-1, 3), check_cheirality=False).reshape(h, w, 2) - 0.5
    outside = (src[..., 0] < -0.5) | (src[..., 0] > w - 0.5) | (src[..., 1] < -0.5) | (src[..., 1] > h - 0.5)
    return src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), float(outside.mean())


def choose_matcher(setting: str, source_kind: str | None) -> str:
    """``auto``: sequential for video frames (their order is time), exhaustive otherwise."""
    if setting != "auto":
        return setting
    return "sequential" if source_kind == "video" else "exhaustive"


def diagnose(n_images: int, n_registered: int, features: list[int], verified_pairs: list[int],
             contrast: list[float] | None = None, sharp: list[float] | None = None) -> tuple[str, str]:
    """(what went wrong, what to try), chosen from the numbers of a failed reconstruction.

    ``features``/``verified_pairs``: per frame, SIFT features and verified image pairs;
    ``contrast``/``sharp``: per frame grey std and Laplacian variance (from frames.json).
    """
    med_features = float(np.median(features)) if features else 0.0
    connected = float(np.mean([p > 0 for p in verified_pairs])) if verified_pairs else 0.0
    med_contrast = float(np.median(contrast)) if contrast else None
    med_sharp = float(np.median(sharp)) if sharp else None
    if med_features < FEW_FEATURES:
        if med_contrast is not None and med_contrast < LOW_CONTRAST:
            return (f"too few features: the frames are nearly blank (median {med_features:.0f} SIFT features "
                    f"per frame, grey-level contrast {med_contrast:.1f})",
                    "film a textured subject in even, bright light; avoid plain walls, sky, glossy or "
                    "transparent surfaces, and keep the lens clean")
        if med_sharp is not None and med_sharp < BLURRY:
            return (f"too few features because the frames are blurred (median {med_features:.0f} SIFT "
                    f"features per frame, sharpness {med_sharp:.1f})",
                    "move the camera more slowly, add light (a shorter exposure blurs less) and keep the "
                    "subject in focus")
        return (f"too few features (median {med_features:.0f} SIFT features per frame)",
                "film a textured subject in even light; avoid blank or shiny surfaces; or lower "
                "sfm.first_octave to -1 to find finer detail")
    if connected < 0.5:
        blur = (f" or motion blur (median sharpness {med_sharp:.1f})"
                if med_sharp is not None and med_sharp < BLURRY else "")
        return (f"too little overlap between frames{blur}: {connected:.0%} of the frames share a verified "
                f"match with any other frame, although they have features (median {med_features:.0f})",
                "extract more frames (raise frames.target), move more slowly so that consecutive views "
                "overlap, or set sfm.matcher: exhaustive")
    return (f"the frames match ({connected:.0%} have a verified pair) but COLMAP could not chain them into "
            f"one model: too little parallax (turning on the spot) or repeated texture",
            "walk around the subject instead of panning from one place, add frames from in between, or "
            "try sfm.mapper: global or sfm.matcher: exhaustive")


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
    rng = np.random.default_rng(0)           # a fixed subsample: the same tree every run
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
        return {"loop_detection": False,
                "note": f"sfm.loop_detection is off: only the sequential overlap of {settings['sequential_overlap']} "
                        "frames links the frames; a path that returns to an earlier view does not close"}
    vocab = settings["vocab_tree_path"]
    if vocab:
        if not Path(vocab).is_file():
            raise PipelineError(STAGE, f"sfm.vocab_tree_path {vocab} does not exist: download a COLMAP "
                                       "vocabulary tree there, or set it to null to build one from the capture")
        info = {"vocab_tree": str(vocab)}
    else:
        vocab = work / "vocab_tree.bin"
        built = build_vocab_tree(db_path, vocab, threads)
        if built is None:
            return {"loop_detection": False,
                    "note": "too few features to build a vocabulary tree: loop detection is off"}
        info = {"vocab_tree": "built from this capture's features (no pretrained tree offline)", **built}
    pairing.loop_detection = True
    pairing.vocab_tree_path = str(vocab)
    pairing.loop_detection_period = LOOP_PERIOD
    pairing.loop_detection_num_images = LOOP_NUM_IMAGES
    pairing.loop_detection_max_num_features = LOOP_MAX_FEATURES
    return {"loop_detection": True, "loop_period": LOOP_PERIOD, "loop_num_images": LOOP_NUM_IMAGES, **info}


def _read_frames_report(path: Path | None) -> dict:
    if path is None or not Path(path).exists():
        return {}
    return json.loads(Path(path).read_text())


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
    """Time one phase into ``seconds[name]``, with a progress line before and after."""
    print(f"[{STAGE}] {name} ...", flush=True)
    t0 = time.perf_counter()
    yield
    seconds[name] = round(time.perf_counter() - t0, 3)
    print(f"[{STAGE}] {name}: {seconds[name]:.1f} s", flush=True)


# ----------------------------------------------------------------------------- the stage

def run_sfm(images_dir: str | Path, out_dir: str | Path, undistorted_dir: str | Path, settings: dict,
            frames_report: str | Path | None = None, progress: bool = True, threads: int = -1) -> dict:
    """COLMAP on the frames of ``images_dir``; returns the report also written as ``sfm.json``.

    ``settings`` is the ``sfm`` config section. ``frames_report`` (frames.json of
    extract_frames) tells video from photos, and gives contrast/sharpness for the diagnosis.
    ``threads``: CPU threads for COLMAP (-1: all cores).
    """
    import pycolmap
    from pipeline.progress import bar as progress_bar

    images_dir, out_dir, undistorted_dir = Path(images_dir), Path(out_dir), Path(undistorted_dir)
    if not images_dir.is_dir():
        raise PipelineError(STAGE, f"frame folder {images_dir} does not exist: run extract_frames first")
    names = list_images(images_dir)
    if len(names) < 2:
        raise PipelineError(STAGE, f"{images_dir} holds {len(names)} frames; SfM needs many overlapping "
                                   "views: run extract_frames on a longer video or more photos")
    report_in = _read_frames_report(frames_report)
    source_kind = report_in.get("source", {}).get("kind")
    by_file = {f["file"]: f for f in report_in.get("frames", []) if f.get("file")}
    if not settings["verbose"]:
        pycolmap.logging.minloglevel = 2  # COLMAP's INFO/WARNING lines; errors still show
    pycolmap.set_random_seed(settings["seed"])
    seconds: dict[str, float] = {}

    with atomic_dir(out_dir) as tmp:
        db_path = tmp / "database.db"

        with _phase(seconds, "features"):
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.sift.max_num_features = settings["max_num_features"]
            extraction.sift.first_octave = settings["first_octave"]
            extraction.num_threads = threads
            pycolmap.extract_features(
                db_path, images_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=pycolmap.ImageReaderOptions(camera_model=settings["camera_model"]),
                extraction_options=extraction, device=pycolmap.Device.auto)

        matcher = choose_matcher(settings["matcher"], source_kind)
        matching = {"method": matcher}
        match_options = pycolmap.FeatureMatchingOptions()
        match_options.num_threads = threads
        with _phase(seconds, f"matching ({matcher})"):
            if matcher == "sequential":
                pairing = pycolmap.SequentialPairingOptions(
                    overlap=settings["sequential_overlap"], quadratic_overlap=settings["quadratic_overlap"])
                matching.update(_configure_loop_detection(pairing, settings, db_path, tmp, threads))
                matching.update(overlap=settings["sequential_overlap"], quadratic=settings["quadratic_overlap"])
                pycolmap.match_sequential(db_path, matching_options=match_options, pairing_options=pairing,
                                          device=pycolmap.Device.auto)
            else:
                pycolmap.match_exhaustive(db_path, matching_options=match_options, device=pycolmap.Device.auto)

        db = pycolmap.Database.open(db_path)
        try:
            ids = {im.image_id: im.name for im in db.read_all_images()}
            features = {name: int(db.num_keypoints_for_image(i)) for i, name in ids.items()}
            pairs_per_image, pair_inliers = _match_stats(db, ids)
        finally:
            db.close()

        models_dir = tmp / "models"
        models_dir.mkdir()
        with _phase(seconds, f"mapping ({settings['mapper']})"):
            if settings["mapper"] == "incremental":
                options = pycolmap.IncrementalPipelineOptions()
                options.random_seed = settings["seed"]
                options.num_threads = threads
                registering = progress_bar(total=len(names), desc=f"{STAGE}: registered", unit="frame",
                                           disable=not progress)
                models = pycolmap.incremental_mapping(db_path, images_dir, models_dir, options=options,
                                                      initial_image_pair_callback=lambda: registering.update(2),
                                                      next_image_callback=lambda: registering.update(1))
                registering.close()
            else:
                options = pycolmap.GlobalPipelineOptions()
                options.random_seed = settings["seed"]
                options.num_threads = threads
                models = pycolmap.global_mapping(db_path, images_dir, models_dir, options=options)
        rec, model_sizes = _pick_largest(models)
        shutil.rmtree(models_dir)

        registered = set()
        if rec is not None:
            registered = {im.name for im in rec.images.values() if im.has_pose}
        ratio = len(registered) / len(names)
        if ratio < settings["min_registered_ratio"]:
            what, todo = diagnose(
                len(names), len(registered), [features.get(n, 0) for n in names],
                [pairs_per_image.get(n, 0) for n in names],
                [by_file[n]["contrast"] for n in names if n in by_file and "contrast" in by_file[n]] or None,
                [by_file[n]["sharpness"] for n in names if n in by_file and "sharpness" in by_file[n]] or None)
            raise PipelineError(
                STAGE, f"COLMAP registered {len(registered)} of the {len(names)} frames in {images_dir} "
                       f"({ratio:.0%}; sfm.min_registered_ratio is {settings['min_registered_ratio']:.0%}). "
                       f"Likely cause: {what}. What to try: {todo}. "
                       f"(median features per frame {np.median(list(features.values()) or [0]):.0f}, "
                       f"verified pairs {len(pair_inliers)}, median inliers per pair "
                       f"{np.median(pair_inliers) if pair_inliers else 0:.0f}, models {model_sizes})")

        with _phase(seconds, "writing model"):
            sparse = tmp / "sparse" / "0"
            sparse.mkdir(parents=True)
            rec.write_binary(sparse)
            # The same model as text (cameras.txt, images.txt, points3D.txt, ...): what COLMAP's
            # GUI, instant-ngp's colmap2nerf.py and most other tools read; readers prefer the .bin.
            rec.write_text(sparse)
            rec.export_PLY(tmp / "points3D.ply")

        camera = next(iter(rec.cameras.values()))
        pinhole = pinhole_intrinsics(camera)
        with _phase(seconds, "undistortion"):
            blank = 0.0
            with atomic_dir(undistorted_dir) as und:
                if camera.model.name in PINHOLE_MODELS:
                    for name in sorted(registered):
                        shutil.copyfile(images_dir / name, und / name)
                else:
                    map_x, map_y, blank = undistortion_maps(camera)

                    def undistort(name: str) -> None:
                        image = cv2.imread(str(images_dir / name), cv2.IMREAD_UNCHANGED)
                        flat = cv2.remap(image, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
                        cv2.imwrite(str(und / name), flat, [cv2.IMWRITE_PNG_COMPRESSION, 3])

                    # OpenCV releases the GIL: threads overlap PNG decoding, remapping and encoding.
                    workers = threads if threads > 0 else (os.cpu_count() or 1)
                    with ThreadPoolExecutor(max_workers=workers) as pool:
                        for _ in progress_bar(pool.map(undistort, sorted(registered)), total=len(registered),
                                      desc=f"{STAGE}: undistort", disable=not progress):
                            pass

        per_image = []
        errors = {}
        for im in rec.images.values():
            if im.has_pose:
                errors[im.name] = _image_reprojection_error(rec, im)
        reg_points = {im.name: int(im.num_points3D) for im in rec.images.values() if im.has_pose}
        for name in names:
            entry = {"name": name, "registered": name in registered, "features": features.get(name, 0),
                     "verified_pairs": pairs_per_image.get(name, 0)}
            if name in registered:
                err = errors.get(name)
                entry.update(points3D=reg_points[name], reprojection_error_px=None if err is None else round(err, 4))
            else:
                entry["status"] = "not registered: " + (
                    f"too few features ({entry['features']})" if entry["features"] < FEW_FEATURES
                    else "no verified match with any other frame" if entry["verified_pairs"] == 0
                    else "matched, but in a smaller separate model" if len(model_sizes) > 1
                    else "matched, but its pose could not be estimated")
            per_image.append(entry)
        dropped = [n for n in names if n not in registered]

        report = {
            "stage": STAGE,
            "images_dir": str(images_dir),
            "undistorted_dir": str(undistorted_dir),
            "source_kind": source_kind,
            "settings": dict(settings),
            "registered": len(registered),
            "total": len(names),
            "registered_ratio": round(ratio, 4),
            "dropped": dropped,
            "models": model_sizes,
            "points3D": int(rec.num_points3D()),
            "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
            "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
            "matching": {**matching, "verified_pairs": len(pair_inliers),
                         "median_inliers": float(np.median(pair_inliers)) if pair_inliers else 0.0},
            "camera": {"model": camera.model.name, "width": int(camera.width), "height": int(camera.height),
                       "params": [float(p) for p in camera.params], "params_info": camera.params_info},
            "undistorted_camera": {"camera_model": "PINHOLE", **pinhole,
                                   "border_fraction": round(blank, 5)},
            "timings_s": seconds,
            "images": per_image,
        }
        write_json(tmp / "sfm.json", report)

    if dropped:
        shown = ", ".join(dropped[:20]) + (f" ... ({len(dropped)} in all)" if len(dropped) > 20 else "")
        print(f"[{STAGE}] warning: {len(dropped)} of {len(names)} frames not registered, continuing without "
              f"them: {shown}")
    print(f"[{STAGE}] registered {len(registered)}/{len(names)} frames, {report['points3D']} points, mean "
          f"reprojection error {report['mean_reprojection_error_px']:.3f} px -> {out_dir}")
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    parser.add_argument("--images", required=True, help="frame folder, e.g. data/<scene>/images")
    parser.add_argument("--frames-json", default=None,
                        help="frames.json of extract_frames (video or photos; contrast for the diagnosis)")
    parser.add_argument("--out", required=True, help="COLMAP folder to write, e.g. data/<scene>/colmap")
    parser.add_argument("--undistorted", required=True,
                        help="folder for the undistorted frames, e.g. data/<scene>/images_undistorted")
    parser.add_argument("--threads", type=int, default=-1, help="CPU threads for COLMAP (-1: all cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    settings = settings_from_args(args)["sfm"]
    run_sfm(args.images, args.out, args.undistorted, settings, args.frames_json, not args.no_progress, args.threads)
