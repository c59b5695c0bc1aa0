"""Stage ``view``: look around a trained scene in the browser.

``python -m pipeline view results/<scene>`` serves a local web page (viser, the library
nerfstudio's viewer is built on: a three.js client shipped inside its wheel, so it works
offline, and a Python API for the scene and the GUI) showing

* the training cameras as frustums with their photos, and the capture's sparse SfM points;
* the radiance field rendered from the camera the user drags, as the page's background
  (with depth, so frustums and points sit in it correctly).

Rendering is progressive: each client has a thread that renders its view at 1/8 of the
target size first, then 1/4, 1/2 and full size while the camera rests. A camera move cancels
the render in progress between two chunks of rays and starts over coarse, so a CPU shows a
coarse image while the user drags and the sharp one once they stop; a GPU gets through all
levels in a blink. One render runs at a time (clients take turns): the CPU cores are shared.

The server binds 127.0.0.1 unless ``--host`` says otherwise.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline import PipelineError
from pipeline.cameras import (
    c2w_opencv_to_opengl,
    c2w_opengl_to_opencv,
    focal_from_fov,
    fov_from_focal,
    intrinsics_matrix,
)
from pipeline.checkpoint import load_state, model_from_state, pick_device
from pipeline.dataset import load_split
from pipeline.io import read_ply, to_uint8
from pipeline.render import RenderCancelled, render_image

STAGE = "view"
LEVELS = (8, 4, 2, 1)  # divisors of the target size, coarse first
THUMBNAIL_HEIGHT = 96  # px of the photos shown in the frustums
MAX_POINTS = 200_000  # sparse points sent to the browser at most
# What a page shows at first (the GUI toggles each): the rendered field, the training cameras, the
# SfM points, and the export stage's mesh and dense points when results/export/<scene> exists.
DEFAULT_LAYERS = {"field": True, "cameras": True, "sparse points": True, "mesh": False, "dense points": False}
NEAR_FLOOR = 0.01  # the nearest a ray starts, x the content radius (a camera inside the content)
# Where a new tab's camera starts: (x the first training camera's place, + this x its distance up).
START_BOUNDED, START_UNBOUNDED = (1.5, 0.5), (1.0, 0.15)


@dataclass
class ViewCamera:
    """A camera to render: OpenGL camera-to-world (4, 4) and the vertical field of view (radians)
    and aspect (width / height) of the browser's canvas."""

    c2w: np.ndarray
    fov_y: float
    aspect: float


@dataclass
class ViewerScene:
    """What the viewer shows: the model, its training cameras (OpenGL c2w (N, 4, 4), vertical
    fov, aspect, (N, h, w, 3) uint8 thumbnails, names), a capture's sparse points (positions,
    colours) or None, the export stage's ``mesh.glb`` (bytes) and ``points.ply`` (positions,
    colours) if there is an export, whether the scene is unbounded (a capture), and how to render:
    ``radius`` (the content lies within it of the centre, see :func:`view_bounds`),
    background, samples, chunk, device."""

    model: torch.nn.Module
    name: str
    c2w: np.ndarray
    fov_y: float
    aspect: float
    thumbnails: np.ndarray
    names: list[str]
    sparse: tuple[np.ndarray, np.ndarray] | None
    mesh_glb: bytes | None
    dense: tuple[np.ndarray, np.ndarray] | None
    radius: float
    unbounded: bool
    background: float
    samples: int
    chunk: int
    device: torch.device


def resolve_inputs(target: str | Path | None, model: str | Path | None, data: str | Path | None) -> tuple[Path, Path]:
    """(model.pt, dataset folder) from ``results/<scene>`` (the workflow's layout:
    ``results/train/<scene>/model.pt`` and ``data/<scene>``) and/or explicit paths."""
    if target is not None:
        target = Path(target)
        if target.suffix == ".pt":
            model = model or target
        else:
            scene = target.name
            model = model or target.parent / "train" / scene / "model.pt"
            data = data or target.parent.parent / "data" / scene
    if model is None or data is None:
        raise PipelineError(STAGE, "say what to show: results/<scene>, or --model model.pt --data data/<scene>")
    model, data = Path(model), Path(data)
    if not model.is_file():
        raise PipelineError(
            STAGE,
            f"{model} does not exist: train the scene first (snakemake -c2 results/{data.name}) or pass --model",
        )
    if not data.is_dir():
        raise PipelineError(STAGE, f"{data} is not a folder: pass --data, the dataset the model was trained on")
    return model, data


def export_folder(target: str | Path | None, export: str | Path | None) -> Path | None:
    """The export stage's folder to show beside the field: ``export``, or for ``results/<scene>``
    ``results/export/<scene>`` if it has been made (None: nothing to show)."""
    if export is not None:
        if not (Path(export) / "mesh.glb").is_file():
            raise PipelineError(STAGE, f"{export} has no mesh.glb: run snakemake -c2 results/export/<scene> first")
        return Path(export)
    if target is None or Path(target).suffix == ".pt":
        return None
    folder = Path(target).parent / "export" / Path(target).name
    return folder if (folder / "mesh.glb").is_file() else None


def load_scene(model_path: Path, data_dir: Path, settings: dict, export_dir: Path | None = None) -> ViewerScene:
    """The model on its device (eval mode), the training cameras, the sparse points and, from
    ``export_dir``, the exported mesh and dense points."""
    device = pick_device(settings["device"])
    model = model_from_state(load_state(model_path), model_path).to(device).eval()
    split = load_split(
        data_dir, "train", settings["downscale"], settings["background"], settings["near"], settings["far"]
    )
    from pipeline.transforms import NERFSTUDIO_PLY

    # The training cameras see content from near to far: within this of the centre.
    distance = float(np.median(np.linalg.norm(split.c2w[:, :3, 3].double().numpy(), axis=1)))
    radius = max(distance - split.near, split.far - distance)
    return ViewerScene(
        model=model,
        name=data_dir.name,
        c2w=split.c2w.double().numpy(),
        fov_y=fov_from_focal(split.height, float(split.K[0, 1, 1])),
        aspect=split.width / split.height,
        thumbnails=thumbnails(split.images),
        names=[Path(n).stem for n in split.names],
        sparse=read_points(data_dir / NERFSTUDIO_PLY),  # a capture's SfM points (to_transforms)
        mesh_glb=(export_dir / "mesh.glb").read_bytes() if export_dir else None,
        dense=read_points(export_dir / "points.ply") if export_dir else None,
        radius=radius,
        unbounded=split.unbounded,
        background=1.0 if settings["background"] == "white" else 0.0,
        samples=settings["evaluate"]["samples"],
        chunk=settings["evaluate"]["chunk"],
        device=device,
    )


def thumbnails(images: torch.Tensor) -> np.ndarray:
    """(N, H, W, 3) float images -> (N, h, w, 3) uint8 of height THUMBNAIL_HEIGHT (never enlarged)."""
    height = min(THUMBNAIL_HEIGHT, images.shape[1])
    width = max(1, round(images.shape[2] * height / images.shape[1]))
    small = torch.nn.functional.interpolate(images.permute(0, 3, 1, 2), size=(height, width), mode="area")
    return to_uint8(small.permute(0, 2, 3, 1).numpy())


def read_points(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """Positions (P, 3) and uint8 colours (P, 3) of a PLY point cloud (grey where it has none),
    every k-th point if there are more than MAX_POINTS; None if the file does not exist."""
    if not path.is_file():
        return None
    xyz, rgb = read_ply(path, STAGE)
    step = max(1, math.ceil(len(xyz) / MAX_POINTS))
    rgb = np.full((len(xyz), 3), 200, np.uint8) if rgb is None else rgb
    return xyz[::step], rgb[::step]


# --- cameras: viser's (OpenCV axes, quaternion) <-> ours (OpenGL camera-to-world) ------------
def viser_pose(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL camera-to-world (4, 4) -> viser's (wxyz (4,), position (3,)), OpenCV axes."""
    import viser.transforms as vtf

    cv = c2w_opengl_to_opencv(c2w)
    return vtf.SO3.from_matrix(cv[:3, :3]).wxyz, cv[:3, 3]


def c2w_from_viser(wxyz, position) -> np.ndarray:
    """viser's camera (wxyz, position; OpenCV axes) -> OpenGL camera-to-world (4, 4)."""
    import viser.transforms as vtf

    cv = np.eye(4)
    cv[:3, :3] = vtf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    cv[:3, 3] = position
    return c2w_opencv_to_opengl(cv)


def view_size(aspect: float, long_side: int, divisor: int) -> tuple[int, int]:
    """(H, W) of a render whose longer side is ``long_side`` / ``divisor`` (at least 1 px)."""
    side = max(1, round(long_side / divisor))
    if aspect >= 1.0:
        return max(1, round(side / aspect)), side
    return side, max(1, round(side * aspect))


def view_bounds(scene: ViewerScene, camera: ViewCamera) -> tuple[float, float]:
    """Ray bounds (near, far) for a camera anywhere: the dataset's near/far hold for its own
    cameras only (a camera further out than ``far`` would see nothing). They say the content lies
    within ``radius`` of the scene centre (see :func:`load_scene`), so a camera at distance d
    gets [d - radius, d + radius], the near end kept in front of the camera."""
    d = float(np.linalg.norm(camera.c2w[:3, 3]))
    return max(d - scene.radius, NEAR_FLOOR * scene.radius), d + scene.radius


def render_view(scene: ViewerScene, camera: ViewCamera, long_side: int, divisor: int, cancel=None) -> dict:
    """Render ``camera`` at (long_side / divisor) px: ``rgb`` (H, W, 3) uint8 and ``depth``
    (H, W) float32, the camera-z distance of the surface (far where the ray found none)."""
    H, W = view_size(camera.aspect, long_side, divisor)
    f = focal_from_fov(H, camera.fov_y)
    K = torch.from_numpy(intrinsics_matrix(f, f, W / 2.0, H / 2.0)).float()
    near, far = view_bounds(scene, camera)
    with torch.no_grad():
        out = render_image(
            scene.model,
            H,
            W,
            K,
            torch.from_numpy(camera.c2w).float(),
            near,
            far,
            num_samples=scene.samples,
            background=scene.background,
            chunk=scene.chunk,
            device=scene.device,
            cancel=cancel,
        )
    acc = out["acc"].numpy()
    # Directions have unit depth, so the expected t is the camera-z depth; normalised by the
    # opacity, and pushed to the far end where the ray met (almost) nothing.
    depth = np.where(acc > 0.5, out["depth"].numpy() / np.maximum(acc, 1e-6), far * 10.0)
    rgb = to_uint8(out["rgb"].numpy())
    return {"rgb": rgb, "depth": depth.astype(np.float32)}


# --- the server ---------------------------------------------------------------------------
@dataclass
class FrameRecord:
    """One frame sent to a browser: its size, level (index into LEVELS) and render seconds."""

    height: int
    width: int
    level: int
    seconds: float


class ClientView:
    """The progressive render loop of one browser tab (see the module docstring)."""

    def __init__(self, viewer: Viewer, client):
        self.viewer, self.client = viewer, client
        self._wake = threading.Condition()
        self._camera: ViewCamera | None = None
        self._version = 0
        self._closed = False
        self._status = client.gui.add_markdown(
            "render: waiting for the camera" if viewer.layers["field"] else "render: off"
        )
        self._thread = threading.Thread(target=self._loop, name=f"view-{client.client_id}", daemon=True)
        self._thread.start()

    def camera_moved(self, camera: ViewCamera | None = None) -> None:
        """A new camera (None: the same camera, re-render, e.g. after a setting changed)."""
        with self._wake:
            if camera is not None:
                self._camera = camera
            self._version += 1
            self._wake.notify()

    def show_status(self, text: str) -> None:
        self._status.content = text

    def close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify()

    def _next(self, version: int, level: int) -> tuple[ViewCamera, int, int] | None:
        """Wait until there is something to render: (camera, version, level), or None once closed."""
        with self._wake:
            while not self._closed and (
                self._camera is None
                or not self.viewer.layers["field"]
                or (self._version == version and level >= len(LEVELS))
            ):
                self._wake.wait()
            if self._closed:
                return None
            if self._version != version:
                version, level = self._version, 0
            return self._camera, version, level

    def _loop(self) -> None:
        version, level = -1, len(LEVELS)
        while (job := self._next(version, level)) is not None:
            camera, version, level = job
            t0 = time.perf_counter()
            try:
                with self.viewer.render_lock:
                    frame = render_view(
                        self.viewer.scene,
                        camera,
                        self.viewer.long_side,
                        LEVELS[level],
                        cancel=lambda v=version: self._version != v or self._closed,
                    )
            except RenderCancelled:
                continue
            seconds = time.perf_counter() - t0
            self.client.scene.set_background_image(frame["rgb"], format="jpeg", jpeg_quality=90, depth=frame["depth"])
            H, W = frame["rgb"].shape[:2]
            self.viewer.sent(FrameRecord(H, W, level, seconds), frame["rgb"])
            self.show_status(f"render: {W}×{H} px in {seconds:.2f} s (level {level + 1} of {len(LEVELS)})")
            level += 1


class Viewer:
    """A running viewer of ``scene`` at http://host:port (see :func:`serve`)."""

    def __init__(self, scene: ViewerScene, host: str, port: int, long_side: int, layers: dict[str, bool]):
        import viser

        self.scene, self.long_side = scene, long_side
        self.layers = {**DEFAULT_LAYERS, **layers}
        self.render_lock = threading.Lock()
        self.clients: dict[int, ClientView] = {}
        self.frames: list[FrameRecord] = []  # every frame sent so far, to any tab
        self.last_rgb: np.ndarray | None = None  # the latest of them, (H, W, 3) uint8
        self.server = viser.ViserServer(host=host, port=port, label=f"video2nerf: {scene.name}", verbose=False)
        self.host = host
        self._add_scene()
        self._add_gui()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.server.get_port()}"

    def sent(self, record: FrameRecord, rgb: np.ndarray) -> None:
        """Note a frame sent to a browser (``frames``, ``last_rgb``: for status and tests)."""
        self.frames.append(record)
        self.last_rgb = rgb

    def stop(self) -> None:
        for view in list(self.clients.values()):
            view.close()
        self.server.stop()

    def _add_scene(self) -> None:
        s, api = self.scene, self.server.scene
        api.set_up_direction("+z")  # to_transforms and Lego both put the world's up on +z
        centres = s.c2w[:, :3, 3]
        # Frustums about 1/20 of the cameras' distance from the scene centre.
        scale = 0.05 * float(np.median(np.linalg.norm(centres, axis=1))) or 0.1
        self.frustums = []  # (the "cameras" layer)
        for i, c2w in enumerate(s.c2w):
            wxyz, position = viser_pose(c2w)
            self.frustums.append(
                api.add_camera_frustum(
                    f"/cameras/{s.names[i]}",
                    fov=s.fov_y,
                    aspect=s.aspect,
                    scale=scale,
                    thickness=1.5,
                    thickness_units="screen",  # thin at any zoom, not a fixed share of the frustum
                    image=s.thumbnails[i],
                    format="jpeg",
                    wxyz=wxyz,
                    position=position,
                    color=(255, 140, 0),
                )
            )
        # Scene nodes of each layer the GUI toggles (the field is the background image instead).
        self.nodes: dict[str, list] = {"cameras": self.frustums, "sparse points": [], "mesh": [], "dense points": []}
        if s.sparse is not None:
            xyz, rgb = s.sparse
            self.nodes["sparse points"].append(
                api.add_point_cloud("/sparse_points", xyz.astype(np.float32), rgb, point_size=0.2 * scale)
            )
        if s.mesh_glb is not None:
            self.nodes["mesh"].append(api.add_glb("/export/mesh", s.mesh_glb))  # the export's own GLB file
        if s.dense is not None:
            xyz, rgb = s.dense
            self.nodes["dense points"].append(
                api.add_point_cloud("/export/points", xyz.astype(np.float32), rgb, point_size=0.04 * scale)
            )
        for name, handles in self.nodes.items():
            for handle in handles:
                handle.visible = self.layers[name]
        # A new tab looks at the scene centre (the object, or a capture's focus). An object is seen
        # from behind and above the first training camera, so the frustums sit below it, not
        # around it; a capture's room from just above the first camera.
        first = self.server.initial_camera
        distance = float(np.linalg.norm(centres[0]))
        back, rise = START_UNBOUNDED if s.unbounded else START_BOUNDED
        first.position = back * centres[0] + np.array([0.0, 0.0, rise * distance])
        first.look_at = (0.0, 0.0, 0.0)
        first.fov = s.fov_y

    def _add_gui(self) -> None:
        gui = self.server.gui
        gui.add_markdown(
            f"**{self.scene.name}**: {len(self.scene.names)} training cameras"
            + (f", {len(self.scene.sparse[0]):,} sparse points" if self.scene.sparse is not None else "")
        )
        size = gui.add_slider("resolution (px)", min=64, max=2048, step=16, initial_value=self.long_side)
        field = gui.add_checkbox("radiance field", initial_value=self.layers["field"])
        toggles = {
            name: gui.add_checkbox(name, initial_value=self.layers[name] and bool(handles), disabled=not handles)
            for name, handles in self.nodes.items()
        }
        goto = gui.add_dropdown("go to camera", options=("-", *self.scene.names), initial_value="-")

        @size.on_update
        def _(_event) -> None:
            self.long_side = int(size.value)
            for view in list(self.clients.values()):
                view.camera_moved()

        @field.on_update
        def _(_event) -> None:
            self.layers["field"] = field.value
            for view in list(self.clients.values()):
                if field.value:
                    view.camera_moved()
                else:
                    view.client.scene.set_background_image(None)
                    view.show_status("render: off (radiance field unticked)")

        for name, box in toggles.items():

            @box.on_update
            def _(_event, name=name, box=box) -> None:
                self.layers[name] = box.value
                for handle in self.nodes[name]:
                    handle.visible = box.value

        @goto.on_update
        def _(event) -> None:
            if goto.value == "-" or event.client is None:
                return
            c2w = self.scene.c2w[self.scene.names.index(goto.value)]
            wxyz, position = viser_pose(c2w)
            with event.client.atomic():
                event.client.camera.wxyz = wxyz
                event.client.camera.position = position
                event.client.camera.fov = self.scene.fov_y

    def _connect(self, client) -> None:
        view = ClientView(self, client)
        self.clients[client.client_id] = view

        def moved(camera) -> None:  # a viser CameraHandle
            view.camera_moved(ViewCamera(c2w_from_viser(camera.wxyz, camera.position), camera.fov, camera.aspect))

        client.camera.on_update(moved)
        moved(client.camera)  # the first camera message may have arrived before this handler

    def _disconnect(self, client) -> None:
        view = self.clients.pop(client.client_id, None)
        if view is not None:
            view.close()


def serve(
    scene: ViewerScene, host: str = "127.0.0.1", port: int = 8080, long_side: int = 640, **layers: bool
) -> Viewer:
    """Start the viewer (in background threads) and return it; :meth:`Viewer.stop` ends it.
    ``layers`` switch what a new page shows (keys of DEFAULT_LAYERS, spaces as underscores)."""
    return Viewer(scene, host, port, long_side, {k.replace("_", " "): v for k, v in layers.items()})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.cli import add_config_arguments

    parser.add_argument("target", nargs="?", help="results/<scene> (or a model.pt with --data)")
    parser.add_argument("--model", default=None, help="model.pt (default: results/train/<scene>/model.pt)")
    parser.add_argument("--data", default=None, help="the dataset it was trained on (default: data/<scene>)")
    parser.add_argument(
        "--export", default=None, help="export folder to show too (default: results/export/<scene> if made)"
    )
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)"
    )
    parser.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    parser.add_argument(
        "--resolution", type=int, default=None, help="longer side of the sharpest render in px (CPU 640, GPU 1280)"
    )
    parser.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> None:
    from pipeline.cli import settings_from_args

    if args.threads:
        torch.set_num_threads(args.threads)
    model_path, data_dir = resolve_inputs(args.target, args.model, args.data)
    scene = load_scene(model_path, data_dir, settings_from_args(args), export_folder(args.target, args.export))
    long_side = args.resolution or (1280 if scene.device.type == "cuda" else 640)
    viewer = serve(scene, args.host, args.port, long_side)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"[{STAGE}] note: listening on {args.host}: other machines on the network can open it")
    print(f"[{STAGE}] {scene.name}: open {viewer.url} in a browser (Ctrl-C stops)", flush=True)
    try:
        deadline = None if args.seconds is None else time.monotonic() + args.seconds
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
