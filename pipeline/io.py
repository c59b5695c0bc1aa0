"""Atomic file and folder writes: a crashed stage leaves nothing a later stage would trust.

A write goes to a temporary beside the target (``.<target>.<random>.partial``), which is
flushed to disk (``fsync``) and then renamed onto the target; the folder holding it is flushed
after the rename, so after a power cut the target is either the old one or the whole new one.

Test hook: with ``VIDEO2NERF_PAUSE_BEFORE_RENAME=GLOB`` in the environment, a write whose
target's name matches GLOB (``fnmatch``; ``*`` matches every write) stops just before its final
rename: it writes the temporary's path into the marker ``.<target>.paused`` beside the target
and sleeps ``PAUSE_SECONDS``, so a test can SIGKILL it exactly there (tests/test_kill_each_stage.py).

Also the one file format several stages share: PLY point clouds (:func:`write_ply_points`,
:func:`read_ply`).
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from pipeline import PipelineError

# Temporaries of this module are named .<target>.<random>.partial, and a folder being replaced
# is parked in .<target>.<random>.old until the new one is in place; only those are cleared.
PARTIAL = ".partial"
OLD = ".old"
PAUSE_ENV = "VIDEO2NERF_PAUSE_BEFORE_RENAME"
PAUSE_SECONDS = 600.0
# The one entry of a parked .old folder (the replaced target, renamed to this).
_PARKED = "x"


def to_uint8(img) -> np.ndarray:
    """Colours in [0, 1] (an array or a CPU tensor, any shape) -> uint8, clipped and rounded.

    >>> to_uint8(np.array([-0.1, 0.5, 1.2], np.float32))
    array([  0, 128, 255], dtype=uint8)
    """
    return (np.clip(np.asarray(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _ours(path: Path, suffix: str) -> re.Pattern:
    """The names of this module's ``suffix`` temporaries of ``path``: tempfile's random part
    has no dot, so res.json's temporaries are not taken for res's.

    >>> bool(_ours(Path("out/res"), PARTIAL).fullmatch(".res.k3x9_q2a.partial"))
    True
    >>> bool(_ours(Path("out/res"), PARTIAL).fullmatch(".res.json.k3x9_q2a.partial"))
    False
    """
    return re.compile(rf"\.{re.escape(path.name)}\.[^./]+{re.escape(suffix)}")


def _clear_stale(path: Path) -> None:
    """Remove what a killed earlier write of ``path`` left behind (SIGKILL skips cleanup):
    its temporaries, and folders parked for replacement (a crash between atomic_dir's two
    renames), but only parked folders that hold nothing but the parked target."""
    partial, old = _ours(path, PARTIAL), _ours(path, OLD)
    for stale in path.parent.iterdir():
        if partial.fullmatch(stale.name):
            _remove(stale)
        elif (
            old.fullmatch(stale.name)
            and stale.is_dir()
            and not stale.is_symlink()
            and {p.name for p in stale.iterdir()} <= {_PARKED}
        ):
            shutil.rmtree(stale, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _tmp_name(path: Path) -> Path:
    # Same folder as the target so that the final rename never crosses file systems.
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=PARTIAL, dir=path.parent)
    os.close(fd)
    # mkstemp makes 0600 files; outputs get the usual permissions (0666 less the umask).
    os.chmod(name, 0o666 & ~_umask())
    return Path(name)


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's data, or a folder's entries, to disk. A folder on a file system that
    cannot sync folders (EINVAL on some network mounts) is skipped; files always sync."""
    is_dir = os.path.isdir(path)
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if is_dir else 0))
    try:
        os.fsync(fd)
    except OSError:
        if not is_dir:
            raise
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file and folder under ``root`` (files first, then the folders naming them)."""
    for folder, _dirs, files in os.walk(root, topdown=False):
        for name in files:
            if not os.path.islink(os.path.join(folder, name)):
                fsync_path(os.path.join(folder, name))
        fsync_path(folder)


def _pause_before_rename(path: Path, tmp: Path) -> None:
    """The test hook of the module docstring: no-op unless PAUSE_ENV matches ``path``'s name."""
    pattern = os.environ.get(PAUSE_ENV)
    if not pattern or not fnmatch.fnmatchcase(path.name, pattern):
        return
    marker = path.parent / f".{path.name}.paused"
    staging = marker.with_name(marker.name + ".tmp")
    staging.write_text(f"{tmp}\n")
    os.replace(staging, marker)  # whole when seen: a test reads it after the kill
    time.sleep(PAUSE_SECONDS)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _clear_stale(path)
    tmp = _tmp_name(path)
    try:
        yield tmp
        fsync_path(tmp)  # the data is on disk before the name points at it
        _pause_before_rename(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_path(path.parent)  # ... and the rename itself survives a power cut


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; it replaces ``path`` only on success.

    Replacing an existing folder takes two renames (POSIX cannot swap folders in one): the old
    one is parked in ``.<name>.<random>.old``, then the new one moved in. A crash between the
    two leaves no ``path`` (so Snakemake reruns the stage) and the parked folder, which the
    next write of ``path`` clears.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _clear_stale(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=PARTIAL, dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700 folders
    try:
        yield tmp
        fsync_tree(tmp)
        _pause_before_rename(path, tmp)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=OLD, dir=path.parent))
            os.replace(path, old / _PARKED)
            os.replace(tmp, path)
            fsync_path(path.parent)  # the new folder is in place on disk before the old one goes
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
            fsync_path(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# A list of numbers only, as json.dumps(indent=2) spreads it over one line per number.
_NUMBER_LIST = re.compile(r"\[\s+(-?[\d.eE+-]+(?:,\s+-?[\d.eE+-]+)*)\s+\]")


def dumps(obj) -> str:
    """``obj`` as indented JSON with every list of numbers on one line (a matrix row, a sparse
    point), so that files with thousands of them stay small and readable."""
    text = json.dumps(obj, indent=2, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text) + "\n"


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON (:func:`dumps`), atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(dumps(obj))


def write_json_files(items: list[tuple[str | os.PathLike, object]]) -> None:
    """Write several JSON files as one: all are serialised to temporaries first, then renamed in
    order, so the last one's presence means every one is complete (put the one later stages
    look for last)."""
    with contextlib.ExitStack() as stack:
        # ExitStack leaves contexts in reverse order of entry: enter the last item first, so
        # the renames happen in the order given.
        for path, obj in reversed(items):
            tmp = stack.enter_context(atomic_file(path))
            tmp.write_text(dumps(obj))


def write_ply_points(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """A binary little-endian PLY of points (N, 3) float with colours (N, 3) uint8, atomically:
    the vertex layout (x y z, red green blue) that Open3D, MeshLab and Blender read."""
    xyz, rgb = np.asarray(xyz, np.float32).reshape(-1, 3), np.asarray(rgb, np.uint8).reshape(-1, 3)
    rows = np.empty(
        len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    for i, axis in enumerate("xyz"):
        rows[axis] = xyz[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rows[channel] = rgb[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(rows)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with atomic_file(path) as tmp:
        tmp.write_bytes(header.encode("ascii") + rows.tobytes())


# PLY scalar property types -> numpy dtype codes (byte order added per file).
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def read_ply(path: str | os.PathLike, stage: str = "io") -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices of a PLY file: positions (N, 3) float64 and colours (N, 3) uint8 or None.

    Reads ASCII and binary (little/big endian) files whose ``vertex`` element has scalar
    properties (what COLMAP's ``export_PLY``, :func:`write_ply_points` and most point-cloud
    tools write); other elements after the vertices are ignored. A file it cannot read raises
    PipelineError of ``stage`` (the caller's stage).
    """
    path = Path(path)
    data = path.read_bytes()
    fmt, count, props, body_start = _ply_header(data, path, stage)
    columns = _ply_columns(data, body_start, fmt, count, props, path, stage)
    names = [n for n, _ in props]
    xyz = np.stack([np.asarray(columns[a], dtype=np.float64) for a in ("x", "y", "z")], axis=1)
    rgb = None
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([np.asarray(columns[c]) for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    return xyz, rgb


def _ply_header(data: bytes, path: Path, stage: str) -> tuple[str | None, int, list[tuple[str, str]], int]:
    """(format, vertex count, vertex properties as (name, dtype code), offset of the body)."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PipelineError(stage, f"{path} is not a PLY file (no 'ply' ... 'end_header' header)")
    body_start = data.index(b"\n", end) + 1
    fmt, count, props, in_vertex, seen_vertex = None, 0, [], False, False
    for line in data[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            in_vertex = words[1] == "vertex"
            if in_vertex:
                count, seen_vertex = int(words[2]), True
            elif not seen_vertex:
                raise PipelineError(stage, f"{path}: element {words[1]} before the vertices is not supported")
        elif words[0] == "property" and in_vertex:
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise PipelineError(stage, f"{path}: vertex property {' '.join(words[1:])} is not supported")
            props.append((words[2], _PLY_TYPES[words[1]]))
    if fmt is None or not {"x", "y", "z"} <= {n for n, _ in props}:
        raise PipelineError(stage, f"{path}: the header names no format or no x, y, z vertex properties")
    return fmt, count, props, body_start


def _ply_columns(
    data: bytes, body_start: int, fmt: str, count: int, props: list[tuple[str, str]], path: Path, stage: str
):
    """The vertex columns of the file ``data`` by property name (a structured array, or for
    ASCII a dict of (N,) arrays); the body starts at ``body_start``."""
    names = [n for n, _ in props]
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii").split("\n")[:count]
        table = np.array([[float(v) for v in r.split()[: len(props)]] for r in rows if r.strip()])
        if len(table) != count:
            raise PipelineError(stage, f"{path}: {len(table)} vertex rows, the header says {count}")
        return {n: table[:, k] for k, n in enumerate(names)}
    if fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, order + t) for n, t in props])
        if len(data) - body_start < dtype.itemsize * count:
            raise PipelineError(stage, f"{path} is truncated: {count} vertices announced")
        return np.frombuffer(data, dtype=dtype, count=count, offset=body_start)
    raise PipelineError(stage, f"{path}: unknown PLY format {fmt!r}")


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text)
