"""Helpers for the capture tests: synthetic captures with ground truth, and pose comparisons.

Everything is generated in code (pipeline.synthetic); nothing is downloaded.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from pipeline import config, synthetic, video
from pipeline.cameras import c2w_opengl_to_opencv, project
from pipeline.geometry import camera_similarity, rotation_angle_deg


def default_settings() -> dict:
    return config.resolve()


def write_orbit_video(path: Path, count: int, width: int, height: int, fps: float = 24.0, **orbit) -> dict:
    """An H.264 video of the synthetic orbit; returns its ground truth."""
    truth, views = synthetic.render_orbit(count, width, height, **orbit)
    synthetic.write_video(views, path, width, height, fps=fps)
    truth["fps"] = fps
    return truth


def write_failure_mode_video(path: Path, name: str, fps: float = 1.0) -> dict:
    """An H.264 video of one of synthetic.FAILURE_MODES (one frame a second, like a walk with
    a photo taken every second); returns its ground truth."""
    truth, views = synthetic.render_failure_mode(name)
    synthetic.write_video(views, path, truth["w"], truth["h"], fps=fps)
    truth["fps"] = fps
    return truth


def write_orbit_photos(folder: Path, count: int, width: int, height: int, prefix: str = "IMG_", **orbit) -> dict:
    """The orbit's views as JPEG 'photos' named ``<prefix><i>.jpg``; returns the ground truth."""
    folder.mkdir(parents=True, exist_ok=True)
    truth, views = synthetic.render_orbit(count, width, height, **orbit)
    for i, view in enumerate(views):
        cv2.imwrite(str(folder / f"{prefix}{i:03d}.jpg"), view[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    return truth


def known_reconstruction(
    c2ws: np.ndarray, K: np.ndarray, width: int, height: int, points: np.ndarray, names: list[str]
):
    """A pycolmap Reconstruction with exactly these cameras (OpenGL c2w), PINHOLE K and points."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", float(K[0, 0]), width, height)
    cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    rec.add_camera_with_trivial_rig(cam)
    for i, (c2w, name) in enumerate(zip(c2ws, names)):
        w2c = np.linalg.inv(c2w_opengl_to_opencv(c2w))[:3]
        uv = cam.img_from_cam(points @ w2c[:, :3].T + w2c[:, 3])
        image = pycolmap.Image(name=name, keypoints=uv, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(w2c))
    for j, p in enumerate(points):
        track = pycolmap.Track()
        for i in range(len(c2ws)):
            track.add_element(i + 1, j)
        rec.add_point3D(p, track)
    return rec


def sfm_record(K: np.ndarray, width: int, height: int, names: list[str], dropped=()) -> dict:
    """A complete sfm.json (every key of pipeline.records.SfmRecord) for a hand-built PINHOLE
    model (K, width × height) that registered ``names`` and not ``dropped``: what
    to_transforms reads from it is exact, the rest plausible filler."""
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    n, total = len(names), len(names) + len(dropped)
    images = [
        {
            "name": name,
            "registered": True,
            "features": 0,
            "verified_pairs": 0,
            "points3D": 0,
            "reprojection_error_px": 0.0,
        }
        for name in names
    ]
    images += [
        {
            "name": name,
            "registered": False,
            "features": 0,
            "verified_pairs": 0,
            "status": "not registered: no verified match with any other frame",
            "reason_code": "no_match",
        }
        for name in dropped
    ]
    attempt = {
        "attempt": 1,
        "change": "as configured",
        "change_code": "as_configured",
        "settings": {},
        "described": "hand-built",
        "seconds": {},
        "registered": n,
        "total": total,
        "models": [n],
        "mean_reprojection_error_px": 0.0,
        "camera": None,
        "camera_problem": None,
        "camera_problem_code": None,
        "kept": True,
        "summary": f"1. hand-built: {n}/{total}",
    }
    return {
        "stage": "sfm",
        "images_dir": "images",
        "undistorted_dir": "images_undistorted",
        "source_kind": None,
        "settings": {},
        "auto": {},
        "threads": 1,
        "repeatable": True,
        "repeatable_note": "hand-built",
        "registered": n,
        "total": total,
        "registered_ratio": n / total,
        "dropped": list(dropped),
        "models": [n],
        "points3D": 0,
        "mean_reprojection_error_px": 0.0,
        "mean_track_length": 0.0,
        "attempt_kept": 1,
        "attempts": [attempt],
        "matching": {"method": "exhaustive", "verified_pairs": 0, "median_inliers": 0.0},
        "camera": {
            "model": "PINHOLE",
            "width": width,
            "height": height,
            "params": [fx, fy, cx, cy],
            "params_info": "fx, fy, cx, cy",
        },
        "focal_prior": {"px": None, "why": "hand-built"},
        "undistorted_camera": {
            "camera_model": "PINHOLE",
            "fl_x": fx,
            "fl_y": fy,
            "cx": cx,
            "cy": cy,
            "w": width,
            "h": height,
            "border_fraction": 0.0,
        },
        "timings_s": {},
        "cpu_s": 0.0,
        "images": images,
    }


def frame_truth(dataset_dir: Path, frames_json: Path, truth: dict, split_names=("train", "test")):
    """Pairs (transforms frame, ground-truth c2w) for every frame of the given splits, in capture order."""
    report = json.loads(frames_json.read_text())
    source = {f["file"]: f["index"] for f in report["frames"] if f.get("kept")}
    pairs = []
    for split in split_names:
        meta = json.loads((dataset_dir / f"transforms_{split}.json").read_text())
        for fr in meta["frames"]:
            index = source[Path(fr["file_path"]).name]
            pairs.append(
                (index, np.array(fr["transform_matrix"]), np.array(truth["frames"][index]["transform_matrix"]))
            )
    return meta, [pair[1:] for pair in sorted(pairs, key=lambda pair: pair[0])]  # in capture order


def pose_accuracy(dataset_dir: Path, frames_json: Path, truth: dict, frame_scale: float, camera: dict) -> dict:
    """Recovered (normalised) cameras against the ground truth after a Sim(3) alignment.

    ``frame_scale``: written frame size / video size (the truth's K is at video size).
    ``camera``: the camera SfM estimated for the frames (its report's ``camera``).
    The alignment takes the cameras' orientations and centres (:func:`camera_similarity`: well
    posed on a straight path too). Returns the errors, and the pixel errors of 3D points around
    the subject: where the recovered camera projects each into its (undistorted) image, against
    where the point truly is in that image.
    """
    meta, pairs = frame_truth(dataset_dir, frames_json, truth)
    est = np.stack([p[0] for p in pairs])
    gt = np.stack([p[1] for p in pairs])
    s, R, t = camera_similarity(est, gt)
    aligned = est.copy()
    aligned[:, :3, :3] = np.einsum("ij,njk->nik", R, est[:, :3, :3])
    aligned[:, :3, 3] = s * est[:, :3, 3] @ R.T + t
    rot_err = np.array([rotation_angle_deg(a[:3, :3], g[:3, :3]) for a, g in zip(aligned, gt)])
    # Rotation between consecutive cameras: independent of any alignment.
    rel_err = np.array(
        [
            rotation_angle_deg(a0[:3, :3].T @ a1[:3, :3], g0[:3, :3].T @ g1[:3, :3])
            for a0, a1, g0, g1 in zip(est[:-1], est[1:], gt[:-1], gt[1:])
        ]
    )
    centre_err = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    f_true = truth["fl_x"] * frame_scale
    f_est = 0.5 * (meta["fl_x"] + meta["fl_y"])

    K_true = np.array(truth["K"]) * np.array([[frame_scale], [frame_scale], [1.0]])
    K_est = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1.0]])
    # The recovered camera's image is the frame undistorted, and cropped to what the frame
    # covers (575×322 of a 576×324 frame: its principal point half a pixel and a pixel off the
    # frame's). A point truly shows there where the frame shows it, its true pixel, undistorted
    # by the camera SfM estimated for the frames: the undistortion maps the whole image so.
    # (Comparing with the true pixel in the frame itself read the crop as a 1.1 px error.)
    frame_camera = pycolmap.Camera(
        model=camera["model"], width=camera["width"], height=camera["height"], params=camera["params"]
    )
    # Points where the subject is (the truth's box around the objects), scored in each camera
    # that sees them: in front of it and inside its frame.
    low, high = truth["objects_box"]
    points = np.random.default_rng(0).uniform(low, high, (200, 3))
    size = np.array([truth["w"], truth["h"]]) * frame_scale
    pixel_err = []
    for a, g in zip(aligned, gt):
        in_front = (points - g[:3, 3]) @ -g[:3, 2] > 0.1  # OpenGL: the camera looks along −z
        true_px = project(points[in_front], g, K_true)
        seen = ((true_px >= 0) & (true_px < size)).all(axis=1)
        normalised = frame_camera.cam_from_img(true_px[seen].astype(np.float64))  # (N, 2), x/z and y/z
        true_there = normalised * [meta["fl_x"], meta["fl_y"]] + [meta["cx"], meta["cy"]]
        pixel_err.append(np.linalg.norm(true_there - project(points[in_front][seen], a, K_est), axis=1))
    pixel_err = np.concatenate(pixel_err)
    # Centre errors relative to the capture's size: the orbit radius or the path length.
    radius = truth["orbit"]["radius"] if "orbit" in truth else truth["path"]["length"]
    return {
        "n": len(pairs),
        "median_rotation_deg": float(np.median(rot_err)),
        "max_rotation_deg": float(rot_err.max()),
        "median_relative_rotation_deg": float(np.median(rel_err)) if len(rel_err) else 0.0,
        "median_centre_err_rel": float(np.median(centre_err) / radius),
        "max_centre_err_rel": float(centre_err.max() / radius),
        "focal_err_rel": float(abs(f_est - f_true) / f_true),
        "median_pixel_err": float(np.median(pixel_err)),
        "p95_pixel_err": float(np.percentile(pixel_err, 95)),
    }


def write_hlg_copy(sdr: Path, out: Path) -> None:
    """``sdr`` re-encoded as an iPhone-style HDR clip: HEVC Main 10, BT.2020 primaries and HLG
    transfer (100 nits as the SDR white), tagged so in the container, by imageio-ffmpeg's ffmpeg."""
    chain = "zscale=tin=bt709:pin=bt709:min=bt709:t=arib-std-b67:p=bt2020:m=bt2020nc:npl=100,format=yuv420p10le"
    subprocess.run(
        [
            video.ffmpeg_exe(),
            "-hide_banner",
            "-loglevel",
            "error",
            "-y",
            "-i",
            str(sdr),
            "-vf",
            chain,
            "-c:v",
            "libx265",
            "-crf",
            "12",
            "-tag:v",
            "hvc1",
            "-x265-params",
            "colorprim=bt2020:transfer=arib-std-b67:colormatrix=bt2020nc:log-level=error",
            str(out),
        ],
        check=True,
    )
