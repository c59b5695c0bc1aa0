"""Atomic file and folder writes: a crashed stage leaves nothing a later stage would trust.

A write goes to a temporary beside the target (``.<target>.<random>.partial``), which is
flushed to disk (``fsync``) and then renamed onto the target; the folder holding it is flushed
after the rename, so after a power cut the target is either the old one or the whole new one.

Test hook: with ``VIDEO2NERF_PAUSE_BEFORE_RENAME=GLOB`` in the environment, a write whose
target's name matches GLOB (``fnmatch``; ``*`` matches every write) stops just before its final
rename: it writes the temporary's path into the marker ``.<target>.paused`` beside the target
and sleeps ``PAUSE_SECONDS``, so a test can SIGKILL it exactly there (tests/test_kill_each_stage.py).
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

# Temporaries of this module are named .<target>.<random>.partial, and a folder being replaced
# is parked in .<target>.<random>.old until the new one is in place; only those are cleared.
PARTIAL = ".partial"
OLD = ".old"
PAUSE_ENV = "VIDEO2NERF_PAUSE_BEFORE_RENAME"
PAUSE_SECONDS = 600.0
# The one entry of a parked .old folder (the replaced target, renamed to this).
_PARKED = "x"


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
        elif (old.fullmatch(stale.name) and stale.is_dir() and not stale.is_symlink()
              and {p.name for p in stale.iterdir()} <= {_PARKED}):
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
    for folder, dirs, files in os.walk(root, topdown=False):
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
    rows = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                     ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        rows[axis] = xyz[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rows[channel] = rgb[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(rows)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with atomic_file(path) as tmp:
        tmp.write_bytes(header.encode("ascii") + rows.tobytes())


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text)
