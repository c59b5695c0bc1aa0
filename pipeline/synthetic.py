"""A synthetic capture with known cameras: the test bed of the video -> poses stages.

The scene is built here, from nothing downloaded: a few boxes and spheres standing on a
disc, all with a procedural solid texture (random-coloured cells times value noise, so SIFT
finds plenty of corners), lit by one fixed directional light. Beyond the disc the tests'
scenes are plain white (bounded like the Lego one); the demo's (:data:`ROOM_STILL_LIFE`)
stands on a table inside a textured room, so that, as in a phone video, every pixel shows
something. Views are ray cast with numpy, one image at a time, from cameras on an orbit
around the world +z axis (world z is up); the demo's camera is hand-held (:func:`handheld_cameras`),
its lens has mild barrel distortion and its exposure and white balance drift (:func:`exposure`).

Cameras are OpenGL camera-to-world 4×4 matrices (the project's convention, see
:mod:`pipeline.cameras`); K uses the pixel-corner origin of :func:`pipeline.cameras.project`.

Stage ``demo_video`` renders the orbit into ``data/demo/video.mp4`` with its ground truth
(``ground_truth.json``) beside it.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from pipeline import PipelineError
from pipeline.cameras import focal_from_fov, intrinsics_matrix

STAGE = "demo_video"

WORLD_UP = np.array([0.0, 0.0, 1.0])
LOOK_AT = np.array([0.0, 0.0, 0.3])  # the orbit looks at this point, a little above the disc
DISC_RADIUS = 2.0
LIGHT_DIR = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
AMBIENT = 0.4


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw_deg: float  # rotation about world z


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float


BOXES = (
    Box((0.55, -0.35, 0.35), (0.35, 0.35, 0.35), 20.0),
    Box((-0.65, 0.5, 0.25), (0.5, 0.25, 0.25), -35.0),
    Box((0.15, 0.9, 0.5), (0.2, 0.2, 0.5), 45.0),
)
SPHERES = (
    Sphere((-0.45, -0.75, 0.4), 0.4),
    Sphere((0.95, 0.65, 0.3), 0.3),
)


@dataclass(frozen=True)
class Texture:
    """The procedural texture: cells of ``cell_size + cell_step * (object % 3)`` world units,
    each cell's colour times ``floor + detail * noise``. The defaults are the demo's rich
    texture; large cells with little detail leave SIFT few corners (a bare real scene)."""

    cell_size: float = 0.09
    cell_step: float = 0.02
    floor: float = 0.3
    detail: float = 0.7


@dataclass(frozen=True)
class Room:
    """The inside of an axis-aligned box around the scene: floor, four walls and a ceiling,
    textured like the rest (cells of ``cell_size``) so that SfM finds corners there too."""

    half_x: float = 7.0
    half_y: float = 6.0
    floor_z: float = -1.0  # the table top (the disc) is at z = 0
    ceiling_z: float = 4.0
    cell_size: float = 0.35


@dataclass(frozen=True)
class Scene:
    """What is rendered: a textured ground (a disc of ``ground_radius``; inf: to the horizon),
    the boxes and spheres on it, their texture, and optionally a room around it all (None:
    white beyond). The default is the tests' still life."""

    boxes: tuple[Box, ...] = BOXES
    spheres: tuple[Sphere, ...] = SPHERES
    ground_radius: float = DISC_RADIUS
    texture: Texture = Texture()
    room: Room | None = None

    def objects_box(self) -> list[list[float]]:
        """[low, high] corners of a box around the boxes and spheres: where the subject is."""
        extents = [(b.center, (math.hypot(b.half[0], b.half[1]),) * 2 + (b.half[2],)) for b in self.boxes]
        extents += [(s.center, (s.radius,) * 3) for s in self.spheres]
        centres, halves = np.array([e[0] for e in extents]), np.array([e[1] for e in extents])
        return [(centres - halves).min(0).tolist(), (centres + halves).max(0).tolist()]


STILL_LIFE = Scene()
# The demo: the still life on a table in a room, background in every pixel.
ROOM_STILL_LIFE = Scene(room=Room())


# ----------------------------------------------------------------------------- cameras


def look_at_c2w(eye: np.ndarray, target: np.ndarray = LOOK_AT, up: np.ndarray = WORLD_UP) -> np.ndarray:
    """OpenGL camera-to-world 4×4 of a camera at ``eye`` looking at ``target`` (-z looks forward)."""
    back = eye - target
    back = back / np.linalg.norm(back)
    right = np.cross(up, back)
    right = right / np.linalg.norm(right)
    cam_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, back, eye
    return c2w


def orbit_cameras(
    count: int, radius: float = 4.0, elevation_deg: float = 25.0, wobble_deg: float = 5.0, arc_deg: float = 360.0
) -> np.ndarray:
    """``count`` OpenGL c2w matrices (count, 4, 4) evenly along an orbit around world +z.

    The elevation wobbles by ±``wobble_deg`` (two periods per orbit) like a hand-held
    capture, which also gives SfM some vertical baseline. A full orbit (``arc_deg`` 360)
    does not repeat its first view.
    """
    step = arc_deg / count if arc_deg >= 360.0 else arc_deg / max(count - 1, 1)
    out = np.empty((count, 4, 4))
    for i in range(count):
        az = math.radians(i * step)
        el = math.radians(elevation_deg + wobble_deg * math.sin(2.0 * az))
        eye = LOOK_AT + radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out[i] = look_at_c2w(eye)
    return out


def handheld_cameras(
    count: int,
    radius: float = 4.0,
    elevation_deg: float = 25.0,
    wobble_deg: float = 5.0,
    shake: float = 0.05,
    roll_deg: float = 2.0,
    seed: int = 0,
) -> np.ndarray:
    """:func:`orbit_cameras` (count, 4, 4) as a hand holds them: each camera is displaced by up to
    ``shake`` × ``radius`` and aims at a point up to ``shake`` × ``radius`` off the target, and it
    rolls by up to ±``roll_deg``, all varying smoothly from frame to frame (sums of sines of
    unrelated periods, phases from ``seed``), as a walking hand does."""
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2.0 * math.pi, (7, 3))
    periods = np.array([3.1, 5.3, 7.7])  # wiggles per orbit, no common factor

    def wiggle(i: int, row: int) -> float:
        x = 2.0 * math.pi * i / count
        return float(np.mean(np.sin(periods * x + phases[row])))

    out = orbit_cameras(count, radius, elevation_deg, wobble_deg)
    for i in range(count):
        eye = out[i, :3, 3] + shake * radius * np.array([wiggle(i, 0), wiggle(i, 1), wiggle(i, 2)])
        target = LOOK_AT + shake * radius * np.array([wiggle(i, 3), wiggle(i, 4), 0.5 * wiggle(i, 5)])
        c2w = look_at_c2w(eye, target)
        roll = math.radians(roll_deg * wiggle(i, 6))
        c, r = math.cos(roll), math.sin(roll)
        c2w[:3, :2] = c2w[:3, :2] @ np.array([[c, r], [-r, c]])  # turn x and y about the viewing axis
        out[i] = c2w
    return out


def exposure(count: int, gain_stops: float = 0.3, white_balance: float = 0.05) -> np.ndarray:
    """(count, 3) per-frame colour gains of a phone camera's auto exposure and white balance: the
    brightness drifts by up to ±``gain_stops`` stops and red against blue by ±``white_balance``,
    slowly (one and two periods over the capture)."""
    x = 2.0 * np.pi * np.arange(count) / count
    gain = 2.0 ** (gain_stops * np.sin(x + 0.7))
    tint = white_balance * np.sin(2.0 * x + 1.9)
    return gain[:, None] * np.stack([1.0 + tint, np.ones(count), 1.0 - tint], axis=1)


def intrinsics_for(width: int, height: int, fov_x_deg: float) -> np.ndarray:
    """Pinhole K (3×3) with square pixels and the principal point at the image centre."""
    f = focal_from_fov(width, math.radians(fov_x_deg))
    return intrinsics_matrix(f, f, width / 2.0, height / 2.0)


# ----------------------------------------------------------------------------- texture


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point (murmur3 finaliser)."""
    with np.errstate(over="ignore"):
        h = (
            (ix.astype(np.uint32) * np.uint32(73856093))
            ^ (iy.astype(np.uint32) * np.uint32(19349663))
            ^ (iz.astype(np.uint32) * np.uint32(83492791))
            ^ np.uint32((seed * 2654435761) & 0xFFFFFFFF)
        )
        h ^= h >> np.uint32(16)
        h *= np.uint32(0x85EBCA6B)
        h ^= h >> np.uint32(13)
        h *= np.uint32(0xC2B2AE35)
        h ^= h >> np.uint32(16)
    return h.astype(np.float64) / 4294967296.0


def _value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at points p (N, 3): trilinear blend of lattice values."""
    i0 = np.floor(p).astype(np.int64)
    f = p - i0
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no visible lattice creases
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                out += wx * wy * wz * _hash01(i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed)
    return out


def albedo(p: np.ndarray, obj: np.ndarray, seed: int, texture: Texture = Texture()) -> np.ndarray:
    """Solid texture colour (N, 3) in [0, 1] at world points p (N, 3) of objects ``obj`` (N,).

    Random-coloured cells (sharp corners for SIFT) modulated by two octaves of value
    noise (texture inside the cells). Each object gets its own cell size and colours.
    """
    # Offset off the lattice: faces at z = 0 or x = const must not sit on a cell boundary,
    # where rounding would flip the cell colour pixel by pixel.
    p = p + np.array([0.0731, 0.0417, 0.0593])
    cell_size = texture.cell_size + texture.cell_step * (obj % 3)
    cells = np.floor(p / cell_size[:, None]).astype(np.int64)
    key = seed * 131 + obj * 7919
    colour = np.stack([_hash01(cells[:, 0], cells[:, 1], cells[:, 2], key * 3 + c) for c in range(3)], axis=1)
    colour = 0.1 + 0.85 * colour
    detail = 0.55 * _value_noise(p * 12.0, seed + 17) + 0.45 * _value_noise(p * 31.0, seed + 29)
    return colour * (texture.floor + texture.detail * detail)[:, None]


# ----------------------------------------------------------------------------- ray casting


def _rowmul(a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``a @ M`` for a (N, 3) and M (3, k), spelled out: numpy's matmul with an inner size of 3
    is many times slower (BLAS call overhead, thread contention on a busy machine)."""
    return a[:, 0:1] * M[0] + a[:, 1:2] * M[1] + a[:, 2:3] * M[2]


# Each intersector takes one ray origin o (3,) shared by all rays and unit directions d (N, 3),
# and returns the hit distance t (N,), inf where missed, and the surface normal (N, 3).


def _intersect_disc(o: np.ndarray, d: np.ndarray, radius: float = DISC_RADIUS):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[:, 2]
    hit = np.isfinite(t) & (t > 1e-6)
    t = np.where(hit, t, 0.0)
    x, y = o[0] + t * d[:, 0], o[1] + t * d[:, 1]
    hit &= x * x + y * y <= radius**2
    return np.where(hit, t, np.inf), np.broadcast_to(WORLD_UP, d.shape)


def _intersect_sphere(o: np.ndarray, d: np.ndarray, s: Sphere):
    c = np.asarray(s.center)
    oc = o - c
    b = _rowmul(d, oc[:, None])[:, 0]
    disc = b * b - (oc @ oc - s.radius**2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    t = np.where((disc >= 0) & (t > 1e-6), t, np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    return t, (p - c) / s.radius


def _intersect_box(o: np.ndarray, d: np.ndarray, b: Box):
    """Slab test in the box's own frame (rotated by yaw about z)."""
    yaw = math.radians(b.yaw_deg)
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    ol = (o - np.asarray(b.center)) @ R  # world -> box frame (R is box -> world)
    dl = _rowmul(d, R)
    half = np.asarray(b.half)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-half - ol) * inv
        t2 = (half - ol) * inv
    tmin = np.fmin(t1, t2)  # fmin/fmax ignore the NaN of 0 * inf (a ray in a face's plane)
    tmax = np.fmax(t1, t2)
    axis = np.argmax(np.nan_to_num(tmin, nan=-np.inf), axis=1)
    rows = np.arange(len(d))
    t_near = tmin[rows, axis]
    t_far = np.min(np.nan_to_num(tmax, nan=np.inf), axis=1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    n_local = np.zeros_like(dl)
    n_local[rows, axis] = -np.sign(dl[rows, axis])
    return np.where(hit, t_near, np.inf), _rowmul(n_local, R.T)


def _intersect_room(o: np.ndarray, d: np.ndarray, room: Room):
    """Where rays from inside the room leave it (a slab test's far side); the normal faces in."""
    lo = np.array([-room.half_x, -room.half_y, room.floor_z])
    hi = np.array([room.half_x, room.half_y, room.ceiling_z])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_exit = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
    axis = np.argmin(t_exit, axis=1)
    rows = np.arange(len(d))
    normal = np.zeros_like(d)
    normal[rows, axis] = -np.sign(d[rows, axis])
    return t_exit[rows, axis], normal


def pixel_directions(
    K: np.ndarray, width: int, height: int, distortion: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """(H·W, 3) OpenCV camera-frame directions (z = 1) of the pixel centres of a camera with
    intrinsics K and radial distortion (k1, k2) (OpenCV's, as COLMAP's OPENCV model)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    xy = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], -1).reshape(-1, 2)
    k1, k2 = distortion
    if k1 or k2:
        # The pixel shows the point whose undistorted coordinates x satisfy x · (1 + k1 r² + k2 r⁴)
        # = the pixel's; a fixed-point iteration converges for mild distortion (|k| r² << 1).
        distorted = xy.copy()
        for _ in range(30):
            r2 = np.sum(xy * xy, axis=1, keepdims=True)
            xy = distorted / (1.0 + k1 * r2 + k2 * r2 * r2)
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def render_view(
    c2w: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    seed: int = 0,
    scene: Scene = STILL_LIFE,
    distortion: tuple[float, float] = (0.0, 0.0),
    gain: np.ndarray | None = None,
) -> np.ndarray:
    """Render one view: uint8 RGB image (height, width, 3) of ``scene`` from an OpenGL c2w,
    through a lens with radial ``distortion`` (k1, k2), with colour ``gain`` (3,) (exposure)."""
    dirs_cv = pixel_directions(K, width, height, distortion)
    c2w_cv = c2w[:3, :3] * np.array([1.0, -1.0, -1.0])  # OpenGL -> OpenCV camera axes
    d = _rowmul(dirs_cv, c2w_cv.T)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = c2w[:3, 3]

    best_t = np.full(len(d), np.inf)
    normal = np.zeros_like(d)
    obj = np.full(len(d), -1, dtype=np.int64)
    shapes = [_intersect_disc(o, d, scene.ground_radius)]
    shapes += [_intersect_sphere(o, d, s) for s in scene.spheres]
    shapes += [_intersect_box(o, d, b) for b in scene.boxes]
    if scene.room is not None:
        shapes.append(_intersect_room(o, d, scene.room))
    for k, (t, n) in enumerate(shapes):
        closer = t < best_t
        best_t = np.where(closer, t, best_t)
        normal[closer] = n[closer]
        obj[closer] = k

    rgb = np.ones_like(d)  # white beyond the disc (no room)
    hit = obj >= 0
    p = o + best_t[hit, None] * d[hit]
    shade = AMBIENT + (1.0 - AMBIENT) * np.clip(_rowmul(normal[hit], LIGHT_DIR[:, None])[:, 0], 0.0, 1.0)
    rgb[hit] = albedo(p, obj[hit], seed, scene.texture) * shade[:, None]
    if scene.room is not None:
        walls = obj[hit] == len(shapes) - 1
        # Coarser cells on the walls: a room's surfaces are larger than the objects on the table.
        wall = albedo(p[walls], obj[hit][walls], seed, Texture(cell_size=scene.room.cell_size, cell_step=0.0))
        wall = 0.6 * wall.mean(axis=1, keepdims=True) + 0.4 * wall  # muted, so the still life stands out
        rgb[np.flatnonzero(hit)[walls]] = wall * shade[walls, None]
    if gain is not None:
        rgb = rgb * gain
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)


def render_orbit(
    count: int,
    width: int,
    height: int,
    fov_x_deg: float = 50.0,
    radius: float = 4.0,
    elevation_deg: float = 25.0,
    wobble_deg: float = 5.0,
    arc_deg: float = 360.0,
    seed: int = 0,
    scene: Scene = STILL_LIFE,
    supersample: int = 1,
) -> tuple[dict, Iterator[np.ndarray]]:
    """Ground truth of an orbit and a generator of its views (uint8 (H, W, 3) each), rendered lazily.

    ``supersample`` > 1 renders each view that many times larger and area-averages it down, as
    a camera's sensor (or a downscaled photo) does: detail finer than a pixel blends in."""
    K = intrinsics_for(width, height, fov_x_deg)
    c2ws = orbit_cameras(count, radius, elevation_deg, wobble_deg, arc_deg)
    truth = ground_truth(
        c2ws,
        K,
        width,
        height,
        orbit={
            "count": count,
            "radius": radius,
            "elevation_deg": elevation_deg,
            "wobble_deg": wobble_deg,
            "arc_deg": arc_deg,
            "fov_x_deg": fov_x_deg,
            "seed": seed,
            "look_at": LOOK_AT.tolist(),
        },
        objects_box=scene.objects_box(),
    )
    if supersample == 1:
        return truth, (render_view(c, K, width, height, seed, scene) for c in c2ws)
    return truth, (_downsampled(c, width, height, fov_x_deg, seed, scene, supersample) for c in c2ws)


def _downsampled(
    c2w: np.ndarray, width: int, height: int, fov_x_deg: float, seed: int, scene: Scene, factor: int
) -> np.ndarray:
    """A view rendered ``factor`` times larger, area-averaged to (height, width, 3). With pixel
    corners at 0, whole blocks of factor x factor pixels average into one: K scales exactly."""
    import cv2

    big = render_view(
        c2w, intrinsics_for(factor * width, factor * height, fov_x_deg), factor * width, factor * height, seed, scene
    )
    return cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)


# ----------------------------------------------------------------------------- failure modes
# Three captures on which SfM with fixed, tuned-for-the-demo settings fails the way real
# footage does (the sfm tests run each through the stage):
#   low_res_sparse  small frames of a bare still life: few SIFT corners at full-size octaves
#   wide_baseline   a few frames far apart around the still life (one a second, walking)
#   forward_ground  a camera moving forward over a textured ground (a drone or a walk
#                   down a street): little parallax near the direction of motion

BARE_STILL_LIFE = Scene(texture=Texture(cell_size=0.3, cell_step=0.1, floor=0.5, detail=0.5))
GROUND = Scene(
    boxes=(
        Box((3.0, 1.2, 0.3), (0.3, 0.3, 0.3), 30.0),
        Box((5.5, -1.0, 0.4), (0.4, 0.25, 0.4), -20.0),
        Box((8.0, 1.0, 0.25), (0.25, 0.5, 0.25), 10.0),
        Box((10.5, -1.6, 0.6), (0.4, 0.4, 0.6), 5.0),
        Box((12.0, 1.8, 0.5), (0.5, 0.3, 0.5), 40.0),
    ),
    spheres=(Sphere((6.5, 0.6, 0.3), 0.3),),
    ground_radius=20.0,
)


def forward_cameras(
    count: int,
    length: float = 4.0,
    height: float = 1.2,
    pitch_deg: float = 20.0,
    sway: float = 0.1,
    yaw_deg: float = 8.0,
    nod_deg: float = 4.0,
) -> np.ndarray:
    """``count`` OpenGL c2w (count, 4, 4) moving ``length`` along world +x at ``height`` above
    the ground, looking forward and ``pitch_deg`` down. Like a drone or a walker the camera
    sways sideways (±``sway``), turns (±``yaw_deg``) and nods (±``nod_deg``) a little, once
    along the path."""
    out = np.empty((count, 4, 4))
    for i in range(count):
        phase = 2.0 * math.pi * i / max(count - 1, 1)
        eye = np.array([length * i / max(count - 1, 1), sway * math.sin(phase), height])
        yaw, pitch = math.radians(yaw_deg * math.sin(phase)), math.radians(pitch_deg + nod_deg * math.cos(phase))
        ahead = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
        out[i] = look_at_c2w(eye, eye + ahead)
    return out


def render_forward(
    count: int,
    width: int,
    height: int,
    fov_x_deg: float = 60.0,
    length: float = 4.0,
    camera_height: float = 1.2,
    pitch_deg: float = 20.0,
    seed: int = 0,
    scene: Scene = GROUND,
) -> tuple[dict, Iterator[np.ndarray]]:
    """Ground truth of a forward path over ``scene`` and a generator of its views."""
    K = intrinsics_for(width, height, fov_x_deg)
    c2ws = forward_cameras(count, length, camera_height, pitch_deg)
    truth = ground_truth(
        c2ws,
        K,
        width,
        height,
        path={
            "count": count,
            "length": length,
            "height": camera_height,
            "pitch_deg": pitch_deg,
            "fov_x_deg": fov_x_deg,
            "seed": seed,
        },
        objects_box=scene.objects_box(),
    )
    return truth, (render_view(c, K, width, height, seed, scene) for c in c2ws)


# name -> (generator, its arguments): each a small capture that fails the old fixed settings.
FAILURE_MODES = {
    "low_res_sparse": (
        render_orbit,
        {"count": 32, "width": 320, "height": 180, "scene": BARE_STILL_LIFE, "supersample": 2},
    ),
    "wide_baseline": (render_orbit, {"count": 14, "width": 480, "height": 270}),
    "forward_ground": (render_forward, {"count": 24, "width": 320, "height": 180}),
}


def render_failure_mode(name: str) -> tuple[dict, Iterator[np.ndarray]]:
    """Ground truth and views of one of :data:`FAILURE_MODES`."""
    render, kwargs = FAILURE_MODES[name]
    truth, views = render(**kwargs)
    truth["failure_mode"] = name
    return truth, views


def ground_truth(c2ws: np.ndarray, K: np.ndarray, width: int, height: int, **extra) -> dict:
    """The JSON-able ground truth: intrinsics and per-view OpenGL c2w matrices."""
    return {
        "convention": "OpenGL camera-to-world (x right, y up, z back); world z up; "
        "K with pixel (0,0) at the top-left corner",
        "w": width,
        "h": height,
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "K": K.tolist(),
        "frames": [{"index": i, "transform_matrix": c.tolist()} for i, c in enumerate(c2ws)],
        **extra,
    }


# ----------------------------------------------------------------------------- writers


def write_video(
    frames,
    path: str | Path,
    width: int,
    height: int,
    fps: float = 24.0,
    crf: int = 18,
    extra_output_params: list[str] | None = None,
) -> int:
    """Encode uint8 RGB frames (H, W, 3) as H.264 (libx264, constant quality ``crf``); returns the count.

    ``+faststart`` puts the index at the front, as phones do, so a cut-off file still
    decodes up to the cut.
    """
    import imageio_ffmpeg

    if width % 2 or height % 2:
        raise PipelineError(STAGE, f"video size must be even for yuv420p, got {width}x{height}")
    writer = imageio_ffmpeg.write_frames(
        str(path),
        (width, height),
        fps=fps,
        codec="libx264",
        quality=None,
        macro_block_size=1,
        output_params=["-crf", str(crf), "-preset", "medium", "-movflags", "+faststart", *(extra_output_params or [])],
    )
    writer.send(None)  # start ffmpeg
    n = 0
    try:
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
            n += 1
    finally:
        writer.close()
    return n


def render_demo(settings: dict, workers: int = 1) -> tuple[dict, Iterator[np.ndarray]]:
    """Ground truth and views of the demo capture of ``settings`` (the ``demo`` config section):
    the still life on a table in a room (``room: false``: white beyond the disc), filmed along
    one hand-held orbit through a lens with radial distortion (``k1``, ``k2``) and with drifting
    exposure and white balance. The truth holds the pinhole K, the distortion and each frame's
    colour gain. The views come in order, rendered by ``workers`` processes."""
    n, w, h = settings["frames"], settings["width"], settings["height"]
    K = intrinsics_for(w, h, settings["fov_x_deg"])
    c2ws = handheld_cameras(
        n,
        settings["radius"],
        settings["elevation_deg"],
        settings["wobble_deg"],
        settings["shake"],
        settings["roll_deg"],
        settings["seed"],
    )
    gains = exposure(n, settings["exposure_stops"], settings["white_balance"])
    distortion = (settings["k1"], settings["k2"])
    scene = ROOM_STILL_LIFE if settings["room"] else STILL_LIFE
    truth = ground_truth(
        c2ws,
        K,
        w,
        h,
        k1=settings["k1"],
        k2=settings["k2"],
        orbit={
            "count": n,
            "radius": settings["radius"],
            "elevation_deg": settings["elevation_deg"],
            "wobble_deg": settings["wobble_deg"],
            "shake": settings["shake"],
            "roll_deg": settings["roll_deg"],
            "arc_deg": 360.0,
            "fov_x_deg": settings["fov_x_deg"],
            "seed": settings["seed"],
            "look_at": LOOK_AT.tolist(),
            "room": bool(settings["room"]),
        },
        objects_box=scene.objects_box(),
    )
    for f, g in zip(truth["frames"], gains):
        f["colour_gain"] = g.tolist()
    jobs = [(c, K, w, h, settings["seed"], scene, distortion, g) for c, g in zip(c2ws, gains)]
    return truth, render_views(jobs, workers)


def render_views(jobs: list[tuple], workers: int = 1) -> Iterator[np.ndarray]:
    """:func:`render_view` of each argument tuple of ``jobs``, in order. With ``workers`` > 1
    the views are rendered by that many processes (the numpy ray tracer uses one core); each
    view depends on its arguments only, so the pixels are the same for any count."""
    arguments = zip(*jobs)  # one iterable per parameter of render_view, as map() takes them
    if workers <= 1:
        yield from map(render_view, *arguments)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: the parent may hold torch's thread pool, which a forked child can deadlock on.
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield from pool.map(render_view, *arguments)


def write_demo(
    video: str | Path, truth_path: str | Path, settings: dict, progress: bool = True, workers: int = 1
) -> dict:
    """Render the demo capture of ``settings`` (:func:`render_demo`, by ``workers`` processes)
    into ``video``.

    Both files are written atomically; returns the ground truth written to ``truth_path``.
    """
    from pipeline.io import atomic_file, write_json
    from pipeline.progress import bar as progress_bar

    truth, views = render_demo(settings, workers)
    truth["fps"] = settings["fps"]
    for f in truth["frames"]:
        f["time_s"] = f["index"] / settings["fps"]
    video = Path(video)
    # The temporary name hides the extension ffmpeg picks the container from: name it.
    container = {".mov": "mov"}.get(video.suffix.lower(), "mp4")
    with atomic_file(video) as tmp:
        views = progress_bar(views, total=settings["frames"], desc=f"{STAGE}: render", disable=not progress)
        write_video(
            views,
            tmp,
            settings["width"],
            settings["height"],
            settings["fps"],
            settings["crf"],
            extra_output_params=["-f", container],
        )
    write_json(truth_path, truth)
    return truth


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    parser.add_argument("--out", required=True, help="video file to write, e.g. data/demo/video.mp4")
    parser.add_argument(
        "--truth", default=None, help="ground-truth cameras JSON (default: ground_truth.json beside the video)"
    )
    parser.add_argument("--threads", type=int, default=1, help="processes rendering the frames (default: 1)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    settings = settings_from_args(args)["demo"]
    out = Path(args.out)
    truth = Path(args.truth) if args.truth else out.with_name("ground_truth.json")
    write_demo(out, truth, settings, workers=max(1, args.threads))
    print(f"[{STAGE}] wrote {out} ({settings['frames']} frames, {settings['width']}x{settings['height']}) and {truth}")
