"""Camera paths of the novel-view video (``evaluate.path``).

* ``orbit``: a circle around the scene's vertical axis at the cameras' median distance, at
  ``evaluate.video_elevation_deg`` (what a turntable or a Lego-style capture looks like).
* ``capture``: a smooth path along the capture itself, through every registered camera in
  capture order (file names): positions on an interpolating cubic spline through evenly
  spaced keyframes of the capture, rotations on a rotation spline through the same keyframes
  (``scipy.interpolate.CubicSpline``, ``scipy.spatial.transform.RotationSpline``), frames evenly
  spaced in distance travelled. It stays at the capture's own height and distance, so a walk at
  eye level or a drone pass is seen from where cameras were, not from above.
* a file: a nerfstudio ``camera_path.json`` (what its viewer's "render" panel exports):
  ``camera_path`` entries with ``camera_to_world`` (16 numbers, row-major 4×4, OpenGL camera
  axes), ``fov`` (vertical, degrees) and ``aspect``; ``fps`` if present. The poses are read in
  this scene's world coordinates (those of its transforms JSON).
* ``auto`` (the default): ``capture`` for captures (unbounded scenes), ``orbit`` otherwise.

Every path function returns (F, 4, 4) OpenGL camera-to-world poses and (F, 3, 3) intrinsics.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from pipeline import PipelineError
from pipeline.cameras import focal_from_fov, orbit_poses

STAGE = "render_video"
PATHS = ("auto", "orbit", "capture")
KEYFRAMES = 12  # keyframes of the capture path: fewer smooth more of a hand-held capture's jitter


def choose_path(setting: str, unbounded: bool) -> str:
    """``auto`` -> ``capture`` for unbounded scenes (captures), else ``orbit``; others as they are."""
    if setting == "auto":
        return "capture" if unbounded else "orbit"
    return setting


def orbit(centres: np.ndarray, K: np.ndarray, frames: int, elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Circle at the median distance of camera ``centres`` (N, 3) from the origin, around +z."""
    radius = float(np.median(np.linalg.norm(centres, axis=1)))
    poses = orbit_poses(frames, radius, elevation_deg)
    return poses, np.repeat(K[None], len(poses), axis=0)


def along_capture(
    c2w: np.ndarray, K: np.ndarray, frames: int, keyframes: int = KEYFRAMES
) -> tuple[np.ndarray, np.ndarray]:
    """A smooth path through the capture's cameras ``c2w`` (N, 4, 4), in capture order.

    Keyframes: ``keyframes`` cameras evenly spaced in index, first and last included (all of
    them when there are fewer). The spline parameter is the distance travelled between
    keyframes, so the video moves at an even speed; where the cameras barely move (a camera
    turning on the spot) the parameter falls back to the keyframe index.

    >>> from pipeline.cameras import look_at
    >>> line = np.stack([look_at([x, -4.0, 1.0], [x, 0.0, 0.0]) for x in range(5)])
    >>> poses, _ = along_capture(line, np.eye(3), 9)
    >>> np.round(poses[:, 0, 3], 3).tolist()
    [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    """
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    c2w = np.asarray(c2w, dtype=np.float64)
    if len(c2w) < 2:
        raise PipelineError(
            STAGE, "evaluate.path capture needs at least 2 registered cameras; use evaluate.path: orbit"
        )
    picks = np.unique(np.round(np.linspace(0, len(c2w) - 1, min(keyframes, len(c2w)))).astype(int))
    keys = c2w[picks]
    steps = np.linalg.norm(np.diff(keys[:, :3, 3], axis=0), axis=1)
    if np.any(steps < 1e-6 * max(float(steps.max()), 1e-12)):
        steps = np.ones_like(steps)  # keyframes at one spot: even in index instead
    s = np.concatenate([[0.0], np.cumsum(steps)])
    s /= s[-1]
    positions = CubicSpline(s, keys[:, :3, 3], bc_type="natural")
    rotations = RotationSpline(s, Rotation.from_matrix(keys[:, :3, :3]))
    u = np.linspace(0.0, 1.0, frames)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = rotations(u).as_matrix()
    poses[:, :3, 3] = positions(u)
    return poses, np.repeat(np.asarray(K)[None], frames, axis=0)


def read_camera_path(path: str | Path, height: int) -> tuple[np.ndarray, np.ndarray, int, float | None]:
    """A nerfstudio ``camera_path.json``: poses (F, 4, 4), intrinsics (F, 3, 3) at ``height`` px,
    the width (from ``render_width``/``render_height``, else the first entry's aspect) and fps
    (None if absent). Refuses a malformed file, naming it and the entry."""
    path = Path(path)
    where = f"evaluate.path {path}"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise PipelineError(STAGE, f"{where} does not exist: give orbit, capture, auto or a camera_path.json") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(STAGE, f"{where} is not valid JSON: {exc}") from None
    entries = meta.get("camera_path") if isinstance(meta, dict) else None
    if not isinstance(entries, list) or not entries:
        raise PipelineError(STAGE, f"{where} has no 'camera_path' list (nerfstudio's camera path format)")
    poses, fovs, aspects = [], [], []
    for i, entry in enumerate(entries):
        try:
            c2w = np.asarray(entry["camera_to_world"], dtype=np.float64).reshape(4, 4)
            fov = float(entry["fov"])
            aspect = float(entry.get("aspect", 0.0))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise PipelineError(
                STAGE, f"{where}: camera_path[{i}] needs camera_to_world (16 numbers) and fov (vertical, degrees)"
            ) from None
        if not (np.all(np.isfinite(c2w)) and 0.0 < fov < 180.0):
            raise PipelineError(
                STAGE, f"{where}: camera_path[{i}] has a non-finite pose or a fov outside (0, 180) degrees"
            )
        poses.append(c2w)
        fovs.append(fov)
        aspects.append(aspect)
    try:
        aspect = float(meta["render_width"]) / float(meta["render_height"])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        aspect = aspects[0]
    if not aspect > 0.0:
        raise PipelineError(STAGE, f"{where}: no render_width/render_height and no aspect in camera_path[0]")
    width = max(2, int(round(height * aspect)))
    Ks = [
        np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        for f in (focal_from_fov(height, math.radians(fov)) for fov in fovs)
    ]
    fps = meta.get("fps")
    return np.stack(poses), np.stack(Ks), width, float(fps) if isinstance(fps, (int, float)) and fps > 0 else None
