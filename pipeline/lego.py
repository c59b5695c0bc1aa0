"""The ``prepare_lego`` stage: a NeRF-synthetic (Lego-style) dataset from a folder, archive or URL.

The output is the release's own layout and nothing else::

    out_dir/transforms_{train,val,test}.json   copied byte for byte
    out_dir/{train,val,test}/*.png             the RGBA images those JSONs reference
    out_dir/prepare.json                       where it came from, sizes, frames per split
    out_dir/checksums.sha256                   SHA-256 of every file above (``sha256sum -c`` reads it)

Depth and normal maps (``test/r_*_depth_*.png`` in the release) and any other file the JSONs
do not reference are skipped. Images can be downscaled to a square ``resolution`` with area
interpolation; ``camera_angle_x`` is a field of view, so the JSONs stay valid unchanged.

Everything is built in a temporary folder beside ``out_dir`` and renamed into place only when
complete: after any failure there is no partial dataset at ``out_dir`` and no temporary file.
"""

from __future__ import annotations

import argparse
import hashlib
import http.client
import json
import math
import os
import posixpath
import re
import shutil
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path, PurePosixPath

from pipeline import PipelineError, __version__
from pipeline.io import atomic_dir, write_json
from pipeline.progress import bar as progress_bar

STAGE = "prepare_lego"

LEGO_URL = "http://cseweb.ucsd.edu/~viscomp/projects/LF/papers/ECCV20/nerf/nerf_example_data.zip"
"""The classic public release of the NeRF example data; it holds ``nerf_synthetic/lego/`` (800×800).

Its sha256 is not known here (this project was written offline), so no digest is built in:
a download is verified only when the config gives ``lego_sha256``.
"""

SPLITS = ("train", "val", "test")
CHECKSUMS = "checksums.sha256"
DOWNLOAD_TIMEOUT_S = 30
_CHUNK = 1 << 20
_CONFIG_HINT = (
    "set the config key `lego_source` to a local folder or archive, e.g. "
    "`snakemake results/lego --config lego_source=/path/to/nerf_synthetic/lego`"
)


def prepare_lego(
    source: str,
    out_dir: str | os.PathLike,
    *,
    sha256: str | None = None,
    resolution: int | None = None,
    scene_subdir: str = "lego",
) -> dict:
    """Write a Lego-style dataset from ``source`` to ``out_dir``; return (and save) a summary.

    Args:
        source: one of
            - a folder: the dataset itself (holding ``transforms_train.json``) or a parent
              holding ``<scene_subdir>/`` (e.g. the release's ``nerf_synthetic/``);
            - a ``.zip``, ``.tar``, ``.tar.gz``/``.tgz`` archive (the type is read from the
              content) holding such a dataset folder at any depth;
            - an ``http(s)://`` URL of such an archive, downloaded beside ``out_dir``.
        out_dir: the dataset folder to create; an existing one is replaced.
        sha256: expected hex digest of the archive (downloaded or local); None or "" skips
            the check. A folder has no single digest, so for a folder it cannot be checked
            and is an error rather than silently ignored.
        resolution: square output size in pixels; None keeps the source size. Must not
            exceed the source size.
        scene_subdir: which scene to take when the source holds several (``nerf_synthetic/``
            holds eight).

    Returns:
        ``{"stage", "source", "dataset", "sha256", "resolution", "frames", "splits"}`` with
        ``frames`` = frames per split and ``splits[s] = {"frames", "size", "source_size"}``
        (sizes as ``[width, height]``); the same dict is written to ``out_dir/prepare.json``.

    Raises:
        PipelineError: unreachable URL, checksum mismatch, unsafe archive member, missing
            or unreadable image, inconsistent sizes, or an impossible ``resolution``.
    """
    source = str(source)
    out = Path(out_dir)
    sha256 = _normalise_sha256(sha256)
    _check_resolution(resolution)
    out.parent.mkdir(parents=True, exist_ok=True)
    scratch: list[Path] = []  # temporary files and folders beside out_dir, removed in `finally`
    try:
        dataset, inner, digest = _open_source(source, out, sha256, scene_subdir, scratch)
        _refuse_overlap(dataset, out)
        return _write_dataset(dataset, out, source, inner, digest, resolution)
    finally:
        _remove_scratch(scratch)


def _check_resolution(resolution) -> None:
    if resolution is not None and (isinstance(resolution, bool) or not isinstance(resolution, int) or resolution <= 0):
        raise PipelineError(STAGE, f"resolution must be a positive integer (pixels) or None, got {resolution!r}.")


def _open_source(
    source: str, out: Path, sha256: str | None, scene_subdir: str, scratch: list[Path]
) -> tuple[Path, str, str | None]:
    """(the dataset folder, its path inside the source, the archive's sha256: None for a folder)."""
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*://", source):
        return _from_url(source, out, sha256, scene_subdir, scratch)
    path = Path(source).expanduser()
    if path.is_dir():
        return _from_folder(path, source, sha256, scene_subdir)
    if path.is_file():
        digest = _sha256_file(path)
        _verify(digest, sha256, source)
        return (*_from_archive(path, source, out, scene_subdir, scratch), digest)
    raise PipelineError(STAGE, f"source {source} does not exist; {_CONFIG_HINT}.")


def _from_url(
    source: str, out: Path, sha256: str | None, scene_subdir: str, scratch: list[Path]
) -> tuple[Path, str, str]:
    if not source.lower().startswith(("http://", "https://")):
        raise PipelineError(
            STAGE, f"unsupported URL scheme in lego_source {source!r}: use http(s)://, or {_CONFIG_HINT}."
        )
    archive = _tmp_beside(out, "download", scratch, folder=False)
    digest = _download(source, archive)
    _verify(digest, sha256, source)
    return (*_from_archive(archive, source, out, scene_subdir, scratch), digest)


def _from_folder(path: Path, source: str, sha256: str | None, scene_subdir: str) -> tuple[Path, str, None]:
    if sha256 is not None:
        raise PipelineError(
            STAGE,
            f"sha256 was given but {source} is a folder; a checksum can only be "
            "verified for an archive or URL. Unset `lego_sha256` or point "
            "`lego_source` at the archive.",
        )
    dataset = _find_in_folder(path, scene_subdir, source)
    return dataset, (str(dataset.relative_to(path)) if dataset != path else "."), None


def _write_dataset(
    dataset: Path, out: Path, source: str, inner: str, digest: str | None, resolution: int | None
) -> dict:
    """Build the output in a temporary folder renamed onto ``out`` when whole; returns the summary."""
    with atomic_dir(out) as tmp:
        splits = {s: _copy_split(dataset, tmp, s, resolution) for s in SPLITS}
        summary = {
            "stage": STAGE,
            "source": source,
            "dataset": inner,
            "sha256": digest,
            "resolution": resolution,
            "frames": {s: splits[s]["frames"] for s in SPLITS},
            "splits": splits,
        }
        write_json(tmp / "prepare.json", summary)
        write_checksums(tmp, CHECKSUMS)
    return summary


def _remove_scratch(scratch: list[Path]) -> None:
    for p in scratch:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# Sources


def write_checksums(folder: Path, name: str) -> None:
    """``folder/name``: one ``<sha256>  <relative path>`` line per file under ``folder``, sorted
    by path (the format of ``sha256sum``). The workflow's train and evaluate rules take it as
    input, so they rerun when an image changes even if the JSONs do not."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != name)
    lines = [f"{_sha256_file(p)}  {p.relative_to(folder).as_posix()}\n" for p in files]
    (folder / name).write_text("".join(lines))


def source_fingerprint(source: str) -> str | None:
    """A digest of what a local ``source`` holds now: the path, size and modification time of
    the archive or of every file under the folder (no contents are read, so it is cheap enough
    for every DAG build). None for a URL (``lego_sha256`` pins what it serves) or a missing
    path (prepare_lego then says it does not exist). prepare_lego's rule passes it as a param:
    a file changed or added anywhere in the source reruns the rule."""
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*://", source):
        return None
    path = Path(source).expanduser()
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file())
    elif path.is_file():
        files = [path]
    else:
        return None
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        h.update(f"{f.relative_to(path) if f != path else f.name}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _normalise_sha256(sha256: str | None) -> str | None:
    if sha256 is None:
        return None
    s = str(sha256).strip().lower()
    if s.startswith("sha256:"):
        s = s[len("sha256:") :]
    if not s:
        return None
    if not re.fullmatch(r"[0-9a-f]{64}", s):
        raise PipelineError(STAGE, f"sha256 {sha256!r} is not a sha256 digest (64 hex digits); fix `lego_sha256`.")
    return s


def _tmp_beside(out: Path, kind: str, scratch: list[Path], *, folder: bool) -> Path:
    prefix, suffix = f".{out.name}.{kind}.", ".tmp"
    if folder:
        p = Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=out.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=out.parent)
        os.close(fd)
        p = Path(name)
    scratch.append(p)
    return p


def _unreachable(url: str, why: str) -> PipelineError:
    return PipelineError(STAGE, f"this machine cannot reach {url} ({why}). Download it elsewhere, or {_CONFIG_HINT}.")


def _download(url: str, dest: Path) -> str:
    """Stream ``url`` into ``dest`` with a progress bar; return the sha256 of what arrived."""
    request = urllib.request.Request(url, headers={"User-Agent": f"video2nerf/{__version__}"})
    try:
        response = urllib.request.urlopen(request, timeout=DOWNLOAD_TIMEOUT_S)
    except urllib.error.HTTPError as e:
        raise _unreachable(url, f"HTTP {e.code} {e.reason}") from None
    except urllib.error.URLError as e:
        raise _unreachable(url, str(e.reason)) from None
    except (TimeoutError, OSError, http.client.HTTPException, ValueError) as e:
        raise _unreachable(url, f"{type(e).__name__}: {e}") from None

    h = hashlib.sha256()
    received = 0
    with response:
        length = response.headers.get("Content-Length")
        total = int(length) if length and length.isdigit() else None
        name = posixpath.basename(urllib.request.urlparse(url).path) or url
        with (
            open(dest, "wb") as f,
            progress_bar(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc=f"download {name}") as bar,
        ):
            while True:
                try:
                    chunk = response.read(_CHUNK)
                except (TimeoutError, OSError, http.client.HTTPException) as e:
                    raise _unreachable(
                        url, f"the download broke off after {received} bytes: {type(e).__name__}: {e}"
                    ) from None
                if not chunk:
                    break
                f.write(chunk)
                h.update(chunk)
                received += len(chunk)
                bar.update(len(chunk))
    if total is not None and received != total:
        raise _unreachable(url, f"the download broke off after {received} of {total} bytes")
    return h.hexdigest()


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def _verify(actual: str, expected: str | None, source: str) -> None:
    if expected is not None and actual != expected:
        raise PipelineError(
            STAGE,
            f"checksum mismatch for {source}: expected sha256 {expected}, got {actual}. "
            "The file is corrupt, truncated or a different release; fetch it again or fix "
            "`lego_sha256`.",
        )


def _find_in_folder(path: Path, scene_subdir: str, source: str) -> Path:
    if (path / "transforms_train.json").is_file():
        return path
    if (path / scene_subdir / "transforms_train.json").is_file():
        return path / scene_subdir
    raise PipelineError(
        STAGE,
        f"{source} is not a Lego-style dataset: it holds neither transforms_train.json nor "
        f"{scene_subdir}/transforms_train.json. Point `lego_source` at the dataset folder "
        "(e.g. .../nerf_synthetic/lego), its parent, or an archive of it.",
    )


def _pick_dataset(json_paths: list[str], scene_subdir: str, source: str) -> str:
    """The folder (inside an archive, as a posix path; "" = top) holding transforms_train.json."""
    folders = sorted({posixpath.dirname(p) for p in json_paths})
    if len(folders) > 1:
        named = [d for d in folders if posixpath.basename(d) == scene_subdir]
        if len(named) == 1:
            return named[0]
        raise PipelineError(
            STAGE,
            f"{source} holds several datasets ({', '.join(d or '.' for d in folders)}) and "
            f"{'several' if named else 'none'} named {scene_subdir!r}; point `lego_source` at one.",
        )
    if not folders:
        raise PipelineError(
            STAGE,
            f"{source} holds no transforms_train.json at any depth: it is not an archive "
            "of a Lego-style dataset (expected e.g. nerf_synthetic/lego/transforms_train.json).",
        )
    return folders[0]


def _norm_member(name: str) -> str:
    n = posixpath.normpath(name.replace("\\", "/"))
    return "" if n == "." else n


def _from_archive(archive: Path, source: str, out: Path, scene_subdir: str, scratch: list[Path]) -> tuple[Path, str]:
    """Safely extract the dataset folder of a zip or tar archive; return (folder, inner path)."""
    dest = _tmp_beside(out, "extract", scratch, folder=True)
    if zipfile.is_zipfile(archive):
        inner = _extract_zip(archive, dest, source, scene_subdir)
    elif tarfile.is_tarfile(archive):
        inner = _extract_tar(archive, dest, source, scene_subdir)
    else:
        raise PipelineError(
            STAGE,
            f"{source} is neither a folder nor a .zip/.tar/.tar.gz archive "
            "(a download that returned an HTML page looks like this too).",
        )
    return (dest / inner if inner else dest), (inner or ".")


def _unsafe(source: str, member: str, why: str) -> PipelineError:
    return PipelineError(
        STAGE,
        f"refusing to extract {source}: member {member!r} {why}. The archive is damaged or "
        "malicious; use the official release.",
    )


def _extract_zip(archive: Path, dest: Path, source: str, scene_subdir: str) -> str:
    try:
        with zipfile.ZipFile(archive) as zf:
            infos = zf.infolist()
            for info in infos:  # zipfile makes no links; absolute and `..` paths are on us
                name = info.filename
                parts = name.replace("\\", "/").split("/")
                if name.startswith(("/", "\\")) or re.match(r"^[a-zA-Z]:", name):
                    raise _unsafe(source, name, "has an absolute path")
                if ".." in parts:
                    raise _unsafe(source, name, "has a '..' component (it would land outside)")
            names = {_norm_member(i.filename): i for i in infos if not i.is_dir()}
            inner = _pick_dataset(
                [n for n in names if posixpath.basename(n) == "transforms_train.json"],
                scene_subdir,
                source,
            )
            prefix = inner + "/" if inner else ""
            for n, info in names.items():
                if n.startswith(prefix):
                    zf.extract(info, dest)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as e:
        raise PipelineError(STAGE, f"cannot read the zip archive {source}: {e}") from None
    return inner


def _extract_tar(archive: Path, dest: Path, source: str, scene_subdir: str) -> str:
    try:
        with tarfile.open(archive) as tf:
            members = tf.getmembers()
            for m in members:  # check every member, not only the ones we extract
                try:
                    tarfile.data_filter(m, str(dest))
                except tarfile.FilterError as e:
                    raise _unsafe(source, m.name, f"is refused by the 'data' filter ({e})") from None
            files = [m for m in members if m.isfile()]
            inner = _pick_dataset(
                [
                    _norm_member(m.name)
                    for m in files
                    if posixpath.basename(_norm_member(m.name)) == "transforms_train.json"
                ],
                scene_subdir,
                source,
            )
            prefix = inner + "/" if inner else ""
            wanted = [m for m in members if not m.isdir() and _norm_member(m.name).startswith(prefix)]
            tf.extractall(dest, members=wanted, filter="data")
    except (tarfile.TarError, EOFError, OSError) as e:
        raise PipelineError(STAGE, f"cannot read the tar archive {source}: {e}") from None
    return inner


def _refuse_overlap(dataset: Path, out: Path) -> None:
    d, o = dataset.resolve(), out.resolve()
    if d == o or d in o.parents or o in d.parents:
        raise PipelineError(
            STAGE,
            f"the output {out} and the source dataset {dataset} overlap; write the output "
            "elsewhere (replacing it would destroy the source).",
        )


# ---------------------------------------------------------------------------------------------
# Splits


def _load_split_json(path: Path) -> list[dict]:
    if not path.is_file():
        raise PipelineError(
            STAGE,
            f"{path} is missing: a Lego-style dataset needs all of "
            f"{', '.join(f'transforms_{s}.json' for s in SPLITS)}.",
        )
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PipelineError(STAGE, f"{path} is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise PipelineError(STAGE, f"{path}: expected a JSON object with camera_angle_x and frames.")
    fov = meta.get("camera_angle_x")
    if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 0 < fov < math.pi:
        raise PipelineError(
            STAGE, f"{path}: camera_angle_x must be a field of view in radians in (0, pi), got {fov!r}."
        )
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise PipelineError(STAGE, f"{path}: 'frames' must be a non-empty list.")
    for i, frame in enumerate(frames):
        where = f"{path}: frame {i}"
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise PipelineError(STAGE, f"{where} has no file_path string.")
        m = frame.get("transform_matrix")
        ok = (
            isinstance(m, list)
            and len(m) == 4
            and all(isinstance(r, list) and len(r) == 4 for r in m)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for r in m for v in r)
        )
        if not ok:
            raise PipelineError(
                STAGE, f"{where} ({frame['file_path']!r}): transform_matrix must be a 4×4 list of finite numbers."
            )
    return frames


def _image_path(dataset: Path, json_path: Path, i: int, file_path: str) -> PurePosixPath:
    """The image's path relative to the dataset folder (``.png`` added when file_path lacks it)."""
    rel = PurePosixPath(posixpath.normpath(file_path.replace("\\", "/")))
    if rel.is_absolute() or ".." in rel.parts or re.match(r"^[a-zA-Z]:", file_path):
        raise PipelineError(
            STAGE, f"{json_path}: frame {i}: file_path {file_path!r} points outside the dataset folder."
        )
    for cand in (rel, PurePosixPath(f"{rel}.png")):
        if (dataset / cand).is_file():
            return cand
    raise PipelineError(
        STAGE,
        f"{json_path}: frame {i}: image {dataset / rel}.png (file_path {file_path!r}) is "
        "missing. The dataset is incomplete; fetch it again.",
    )


def _copy_split(dataset: Path, dst: Path, split: str, resolution: int | None) -> dict:
    """One split into ``dst``: its images copied (or downscaled) under their own paths, its
    JSON byte for byte; returns ``{"frames", "size", "source_size"}`` (sizes ``[w, h]``)."""
    json_path = dataset / f"transforms_{split}.json"
    frames = _load_split_json(json_path)
    size = None  # (width, height) shared by the split's images
    first = None
    for i, frame in enumerate(progress_bar(frames, desc=f"{STAGE}: {split}", unit="image")):
        rel = _image_path(dataset, json_path, i, frame["file_path"])
        src = dataset / rel
        where = f"{json_path}: frame {i}: image {src}"
        img = _read_rgba(src, where)
        h, w = img.shape[:2]
        if size is None:
            size, first = (w, h), src
            _check_fits(resolution, w, h, src)
        elif (w, h) != size:
            raise PipelineError(
                STAGE,
                f"{where} is {w}×{h} but {first} is {size[0]}×{size[1]}: all images of "
                f"the {split} split must share one size.",
            )
        _write_image(img, src, dst / rel, resolution)
    shutil.copyfile(json_path, dst / json_path.name)  # unchanged: file_path values stay as they are
    out_size = list(size) if resolution is None else [resolution, resolution]
    return {"frames": len(frames), "size": out_size, "source_size": list(size)}


def _read_rgba(src: Path, where: str):
    """The image (H, W, 4) uint8 BGRA, as the NeRF-synthetic release stores it."""
    import cv2

    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PipelineError(STAGE, f"{where} cannot be read as an image (corrupt or truncated?).")
    if img.ndim != 3 or img.shape[2] != 4:
        channels = 1 if img.ndim == 2 else img.shape[2]
        raise PipelineError(
            STAGE, f"{where} has {channels} channel(s); expected RGBA (4), as in the NeRF-synthetic release."
        )
    return img


def _check_fits(resolution: int | None, w: int, h: int, src: Path) -> None:
    """``resolution`` is a downscale of the split's w × h images (``src``: the first)."""
    if resolution is None:
        return
    if resolution > w or resolution > h:
        raise PipelineError(
            STAGE,
            f"resolution {resolution} is larger than the source images "
            f"({w}×{h}, e.g. {src}); upscaling is refused. Use at most {min(w, h)} "
            "or leave resolution unset.",
        )
    if w != h:
        raise PipelineError(
            STAGE,
            f"resolution {resolution} is square but the source images are "
            f"{w}×{h} (e.g. {src}); leave resolution unset.",
        )


def _write_image(img, src: Path, target: Path, resolution: int | None) -> None:
    import cv2

    target.parent.mkdir(parents=True, exist_ok=True)
    if resolution is None or resolution == img.shape[1]:
        shutil.copyfile(src, target)  # unchanged, byte for byte
    else:
        # Plain area resize of all four channels, alpha not premultiplied: the same as the
        # release's own half_res loader, so simple and comparable with published numbers.
        small = cv2.resize(img, (resolution, resolution), interpolation=cv2.INTER_AREA)
        if not cv2.imwrite(str(target), small):
            raise PipelineError(STAGE, f"cannot write {target} (disk full?).")


# ---------------------------------------------------------------------------------------------
# CLI: `python -m pipeline prepare_lego`


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--source",
        required=True,
        help="dataset folder, its parent, a .zip/.tar/.tar.gz archive, or an "
        f"http(s) URL of one (the release: {LEGO_URL})",
    )
    parser.add_argument("--out", required=True, help="output dataset folder (replaced if present)")
    parser.add_argument("--sha256", default=None, help="expected sha256 of the archive (optional)")
    parser.add_argument(
        "--resolution", type=int, default=None, help="square output size in pixels (area downscale); default: keep"
    )
    parser.add_argument(
        "--scene", default="lego", help="scene folder to take when the source holds several (default: lego)"
    )


def run(args: argparse.Namespace) -> None:
    summary = prepare_lego(
        args.source,
        args.out,
        sha256=args.sha256 or None,
        resolution=args.resolution,
        scene_subdir=getattr(args, "scene", None) or "lego",
    )
    f = summary["frames"]
    w, h = summary["splits"]["train"]["size"]
    print(
        f"prepare_lego: {args.out}: {f['train']}/{f['val']}/{f['test']} train/val/test frames, "
        f"{w}×{h}, from {summary['source']}"
    )
