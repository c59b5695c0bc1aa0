"""prepare_lego on small synthetic Lego-style datasets built here, plus the shared real copy."""

from __future__ import annotations

import _thread
import argparse
import functools
import hashlib
import http.server
import json
import os
import shutil
import signal
import socket
import tarfile
import threading
import time
import zipfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from pipeline import PipelineError
from pipeline.lego import LEGO_URL, add_arguments, prepare_lego, run, source_fingerprint

COUNTS = {"train": 3, "val": 2, "test": 2}
LEGO_DIR = Path(os.environ.get("LEGO_DIR", "/work/shared/data/nerf_synthetic/lego"))


def _pose(k: int) -> list[list[float]]:
    m = np.eye(4)
    m[:3, 3] = [0.1 * k, -0.2 * k, 4.0]
    return m.tolist()


def make_dataset(root: Path, size: int = 16, *, ext: bool = False, seed: int = 0) -> Path:
    """A tiny NeRF-synthetic-style dataset in ``root``: RGBA PNGs, three JSONs, a depth map."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    for split, n in COUNTS.items():
        (root / split).mkdir(exist_ok=True)
        frames = []
        for k in range(n):
            img = rng.integers(0, 256, (size, size, 4), dtype=np.uint8)
            iio.imwrite(root / split / f"r_{k}.png", img)
            fp = f"./{split}/r_{k}" + (".png" if ext else "")
            frames.append({"file_path": fp, "rotation": 0.0125, "transform_matrix": _pose(k)})
        meta = {"camera_angle_x": 0.6911112070083618, "frames": frames}
        (root / f"transforms_{split}.json").write_text(json.dumps(meta, indent=4))
    # The release's test/ also holds depth and normal maps: they must be skipped.
    iio.imwrite(root / "test" / "r_0_depth_0000.png", np.zeros((size, size), np.uint8))
    return root


def listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def assert_dataset(out: Path, src: Path, size: int) -> None:
    expected = {f"transforms_{s}.json" for s in COUNTS} | {"prepare.json", "checksums.sha256"}
    expected |= {f"{s}/r_{k}.png" for s, n in COUNTS.items() for k in range(n)}
    assert set(listing(out)) == expected  # no depth map, nothing else
    assert_checksums(out)
    for s in COUNTS:
        name = f"transforms_{s}.json"
        assert (out / name).read_bytes() == (src / name).read_bytes()
        for k in range(COUNTS[s]):
            img = iio.imread(out / s / f"r_{k}.png")
            assert img.shape == (size, size, 4) and img.dtype == np.uint8


def assert_checksums(out: Path) -> None:
    """checksums.sha256 lists every other file of the dataset with its SHA-256, as sha256sum does."""
    lines = (out / "checksums.sha256").read_text().splitlines()
    listed = {}
    for line in lines:
        digest, name = line.split("  ", 1)
        listed[name] = digest
    assert sorted(listed) == [n for n in listing(out) if n != "checksums.sha256"]
    for name, digest in listed.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest, name


def no_temp_left(parent: Path) -> bool:
    return not [p.name for p in parent.iterdir() if p.name.startswith(".")]


def make_archive(tmp_path: Path, kind: str, extra=None) -> Path:
    """An archive holding ``outer/nerf_synthetic/lego/...`` (two levels above the dataset)."""
    make_dataset(tmp_path / "srcdata" / "outer" / "nerf_synthetic" / "lego")
    base = tmp_path / "srcdata"
    if kind == "zip":
        path = tmp_path / "data.zip"
        with zipfile.ZipFile(path, "w") as zf:
            for f in sorted(base.rglob("*")):
                zf.write(f, f.relative_to(base).as_posix())
            if extra:
                extra(zf)
    else:
        path = tmp_path / "data.tar.gz"
        with tarfile.open(path, "w:gz") as tf:
            tf.add(base / "outer", arcname="outer")
            if extra:
                extra(tf)
    return path


# --- folders -------------------------------------------------------------------------------


def test_dataset_folder(tmp_path):
    src = make_dataset(tmp_path / "lego")
    out = tmp_path / "results" / "lego"
    summary = prepare_lego(str(src), out)
    assert_dataset(out, src, 16)
    # unchanged images are copied byte for byte
    assert (out / "train/r_0.png").read_bytes() == (src / "train/r_0.png").read_bytes()
    assert summary["frames"] == COUNTS
    assert summary["splits"]["train"]["size"] == [16, 16]
    assert summary["resolution"] is None and summary["sha256"] is None
    assert json.loads((out / "prepare.json").read_text()) == summary
    assert no_temp_left(out.parent)
    # a folder has no single digest: a given sha256 is an error, not silently skipped
    with pytest.raises(PipelineError, match="is a folder"):
        prepare_lego(str(src), tmp_path / "other", sha256="a" * 64)


def test_parent_folder_and_file_paths_with_extension(tmp_path):
    src = make_dataset(tmp_path / "nerf_synthetic" / "lego", ext=True)
    make_dataset(tmp_path / "nerf_synthetic" / "chair", seed=1)
    out = tmp_path / "out"
    summary = prepare_lego(str(tmp_path / "nerf_synthetic"), out)
    assert_dataset(out, src, 16)
    assert summary["dataset"] == "lego"
    assert json.loads((out / "transforms_val.json").read_text())["frames"][0]["file_path"] == "./val/r_0.png"


def test_folder_without_dataset(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(PipelineError, match="transforms_train.json"):
        prepare_lego(str(tmp_path / "empty"), tmp_path / "out")
    with pytest.raises(PipelineError, match="does not exist.*lego_source"):
        prepare_lego(str(tmp_path / "nope"), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_existing_output_is_replaced(tmp_path):
    src = make_dataset(tmp_path / "lego", size=32)
    out = tmp_path / "out"
    prepare_lego(str(src), out)
    (out / "stale.txt").write_text("old")
    prepare_lego(str(src), out, resolution=16)
    assert not (out / "stale.txt").exists()
    assert iio.imread(out / "val/r_1.png").shape == (16, 16, 4)
    assert no_temp_left(tmp_path)


# --- archives ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["zip", "tar.gz"])
def test_archive_nested_two_levels(tmp_path, kind):
    archive = make_archive(tmp_path, kind)
    out = tmp_path / "results" / "lego"
    summary = prepare_lego(str(archive), out)
    assert_dataset(out, tmp_path / "srcdata/outer/nerf_synthetic/lego", 16)
    assert summary["dataset"] == "outer/nerf_synthetic/lego"
    assert summary["sha256"] == hashlib.sha256(archive.read_bytes()).hexdigest()
    assert no_temp_left(out.parent)


def test_sha256_match_and_mismatch(tmp_path):
    archive = make_archive(tmp_path, "zip")
    digest = hashlib.sha256(archive.read_bytes()).hexdigest()
    out = tmp_path / "results" / "lego"
    assert prepare_lego(str(archive), out, sha256=digest.upper())["sha256"] == digest
    shutil.rmtree(out)
    wrong = "0" * 64
    with pytest.raises(PipelineError, match="checksum mismatch") as e:
        prepare_lego(str(archive), out, sha256=wrong)
    assert wrong in str(e.value) and digest in str(e.value)
    assert not out.exists() and no_temp_left(out.parent)
    with pytest.raises(PipelineError, match="64 hex"):
        prepare_lego(str(archive), out, sha256="abc")


def test_zip_with_parent_member_is_refused(tmp_path):
    archive = make_archive(tmp_path, "zip", extra=lambda zf: zf.writestr("../evil", "x"))
    out = tmp_path / "results" / "lego"
    with pytest.raises(PipelineError, match=r"refusing.*\.\./evil"):
        prepare_lego(str(archive), out)
    assert not out.exists() and no_temp_left(out.parent)
    assert not (tmp_path / "evil").exists() and not (tmp_path / "results" / "evil").exists()


def test_tar_with_link_outside_is_refused(tmp_path):
    def add_link(tf):
        info = tarfile.TarInfo("outer/nerf_synthetic/lego/train/link.png")
        info.type, info.linkname = tarfile.SYMTYPE, "../../../../../../etc/passwd"
        tf.addfile(info)

    archive = make_archive(tmp_path, "tar.gz", extra=add_link)
    out = tmp_path / "results" / "lego"
    with pytest.raises(PipelineError, match="refusing.*link.png"):
        prepare_lego(str(archive), out)
    assert not out.exists() and no_temp_left(out.parent)


def test_not_an_archive(tmp_path):
    bogus = tmp_path / "page.zip"
    bogus.write_text("<html>not found</html>")
    with pytest.raises(PipelineError, match="neither a folder nor"):
        prepare_lego(str(bogus), tmp_path / "out")
    assert no_temp_left(tmp_path)


# --- resizing ------------------------------------------------------------------------------


def test_downscale_32_to_16_is_plain_area_mean(tmp_path):
    src = make_dataset(tmp_path / "lego", size=32)
    # Each 2×2 block is base + {0, 2, 4, 6}: its mean, base + 3, is exact (no rounding), and
    # alpha varies, so a premultiplied resize would give different colours.
    base = np.random.default_rng(7).integers(0, 250, (16, 16, 4)).astype(np.uint8)
    offsets = np.array([[0, 2], [4, 6]], np.uint8)
    img = np.repeat(np.repeat(base, 2, 0), 2, 1) + np.tile(offsets, (16, 16))[..., None]
    iio.imwrite(src / "train" / "r_1.png", img)
    out = tmp_path / "out"
    summary = prepare_lego(str(src), out, resolution=16)
    assert_dataset(out, src, 16)
    np.testing.assert_array_equal(iio.imread(out / "train/r_1.png"), base + 3)
    # random images: the 2×2 mean, rounded
    orig = iio.imread(src / "val/r_0.png").astype(float)
    mean = orig.reshape(16, 2, 16, 2, 4).mean(axis=(1, 3))
    assert np.abs(iio.imread(out / "val/r_0.png") - mean).max() <= 0.5 + 1e-9
    assert summary["splits"]["test"] == {"frames": 2, "size": [16, 16], "source_size": [32, 32]}
    assert summary["resolution"] == 16


def test_upscaling_is_refused(tmp_path):
    src = make_dataset(tmp_path / "lego", size=16)
    out = tmp_path / "out"
    with pytest.raises(PipelineError, match="larger than the source.*16×16"):
        prepare_lego(str(src), out, resolution=32)
    assert not out.exists() and no_temp_left(tmp_path)
    with pytest.raises(PipelineError, match="positive integer"):
        prepare_lego(str(src), out, resolution=0)


# --- validation ----------------------------------------------------------------------------


def test_missing_image_names_file_and_frame(tmp_path):
    src = make_dataset(tmp_path / "lego")
    (src / "val" / "r_1.png").unlink()
    out = tmp_path / "results" / "lego"
    with pytest.raises(PipelineError) as e:
        prepare_lego(str(src), out)
    msg = str(e.value)
    assert "transforms_val.json" in msg and "frame 1" in msg and "val/r_1.png" in msg
    assert not out.exists() and no_temp_left(out.parent)


def test_mixed_sizes_and_escaping_file_path_are_refused(tmp_path):
    src = make_dataset(tmp_path / "lego")
    iio.imwrite(src / "train" / "r_2.png", np.zeros((8, 16, 4), np.uint8))
    with pytest.raises(PipelineError, match=r"frame 2.*r_2\.png is 16×8.*one size"):
        prepare_lego(str(src), tmp_path / "out")
    meta = json.loads((src / "transforms_test.json").read_text())
    meta["frames"][1]["file_path"] = "../../secret"
    (src / "transforms_test.json").write_text(json.dumps(meta))
    iio.imwrite(src / "train" / "r_2.png", np.zeros((16, 16, 4), np.uint8))
    with pytest.raises(PipelineError, match="transforms_test.json: frame 1.*outside"):
        prepare_lego(str(src), tmp_path / "out")
    assert not (tmp_path / "out").exists()


# --- URLs ----------------------------------------------------------------------------------


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


class _Interrupting(_Quiet):
    """Sends part of a big file, then raises KeyboardInterrupt in the main (downloading) thread."""

    def do_GET(self):
        self.send_response(200)
        self.send_header("Content-Length", str(100 << 20))
        self.end_headers()
        try:
            self.wfile.write(b"\0" * (1 << 16))
            self.wfile.flush()
            _thread.interrupt_main()
            for _ in range(1000):  # keep data flowing (up to ~10 s) so the client's read returns
                time.sleep(0.01)
                self.wfile.write(b"\0" * (1 << 16))
        except OSError:
            pass


@pytest.fixture
def serve(tmp_path):
    servers = []

    def start(directory: Path, handler=_Quiet) -> str:
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(directory)))
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        servers.append(srv)
        return f"http://127.0.0.1:{srv.server_address[1]}"

    yield start
    for srv in servers:
        srv.shutdown()
        srv.server_close()


def test_url_download(tmp_path, serve):
    archive = make_archive(tmp_path, "zip")
    (tmp_path / "www").mkdir()
    shutil.move(archive, tmp_path / "www" / "nerf_example_data.zip")
    digest = hashlib.sha256((tmp_path / "www/nerf_example_data.zip").read_bytes()).hexdigest()
    url = serve(tmp_path / "www") + "/nerf_example_data.zip"
    out = tmp_path / "results" / "lego"
    summary = prepare_lego(url, out, sha256=digest)
    assert_dataset(out, tmp_path / "srcdata/outer/nerf_synthetic/lego", 16)
    assert summary["source"] == url and summary["sha256"] == digest
    assert no_temp_left(out.parent)


def test_url_404_and_checksum_mismatch(tmp_path, serve):
    (tmp_path / "www").mkdir()
    base = serve(tmp_path / "www")
    out = tmp_path / "results" / "lego"
    with pytest.raises(PipelineError, match="cannot reach.*404.*lego_source=") as e:
        prepare_lego(base + "/missing.zip", out)
    assert "snakemake results/lego --config lego_source=" in str(e.value)
    assert not out.exists() and no_temp_left(out.parent)
    shutil.move(make_archive(tmp_path, "zip"), tmp_path / "www" / "d.zip")
    with pytest.raises(PipelineError, match="expected sha256 f{64}, got [0-9a-f]{64}"):
        prepare_lego(base + "/d.zip", out, sha256="f" * 64)
    assert not out.exists() and no_temp_left(out.parent)


def test_unreachable_url(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "results" / "lego"
    with pytest.raises(PipelineError, match="cannot reach.*lego_source"):
        prepare_lego(f"http://127.0.0.1:{port}/x.zip", out)
    assert not out.exists() and no_temp_left(out.parent)


def test_keyboard_interrupt_during_download_leaves_nothing(tmp_path, serve):
    (tmp_path / "www").mkdir()
    url = serve(tmp_path / "www", _Interrupting) + "/big.zip"
    out = tmp_path / "results" / "lego"
    # A process started in the background of a non-interactive shell (as CI may start pytest)
    # inherits SIGINT ignored, so Python installs no KeyboardInterrupt handler and
    # interrupt_main() does nothing. This test is about Ctrl-C as a user presses it.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            prepare_lego(url, out)
            time.sleep(5)  # only reached if the interrupt arrived after the download
    finally:
        signal.signal(signal.SIGINT, previous)
    assert not out.exists() and no_temp_left(out.parent)


# --- CLI -----------------------------------------------------------------------------------


def test_cli_hook(tmp_path, capsys):
    src = make_dataset(tmp_path / "lego", size=32)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "out"
    args = parser.parse_args(["--source", str(src), "--out", str(out), "--resolution", "16", "--sha256", ""])
    run(args)
    assert iio.imread(out / "train/r_0.png").shape == (16, 16, 4)
    assert "3/2/2" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", str(out)])  # --source is required
    assert LEGO_URL.startswith("http") and LEGO_URL.endswith("nerf_example_data.zip")


# --- the real (400×400) copy ---------------------------------------------------------------


@pytest.mark.skipif(not (LEGO_DIR / "transforms_train.json").is_file(), reason=f"no Lego copy at {LEGO_DIR}")
def test_real_lego_copy_downscaled(tmp_path):
    out = tmp_path / "lego100"
    summary = prepare_lego(str(LEGO_DIR), out, resolution=100)
    assert summary["frames"] == {"train": 100, "val": 100, "test": 200}
    for split, n in summary["frames"].items():
        meta = json.loads((out / f"transforms_{split}.json").read_text())
        assert len(meta["frames"]) == n
        name = f"transforms_{split}.json"
        assert (out / name).read_bytes() == (LEGO_DIR / name).read_bytes()
        pngs = sorted((out / split).glob("*.png"))
        assert len(pngs) == n
        for p in pngs:
            assert iio.imread(p).shape == (100, 100, 4)
        assert summary["splits"][split]["size"] == [100, 100]
    assert no_temp_left(tmp_path)


def test_source_fingerprint_changes_with_any_file_in_the_folder_and_only_then(tmp_path):
    """What prepare_lego's rule passes as a param: a folder's mtime alone misses a file changed
    in a subfolder, this does not."""
    src = make_dataset(tmp_path / "src")
    first = source_fingerprint(str(src))
    assert first == source_fingerprint(str(src))  # nothing changed
    image = src / "train" / "r_0.png"
    before = os.stat(src).st_mtime_ns, os.stat(src / "train").st_mtime_ns
    os.utime(image, ns=(time.time_ns(), time.time_ns() + 10**9))  # changed in place ...
    assert (os.stat(src).st_mtime_ns, os.stat(src / "train").st_mtime_ns) == before  # ... folders unchanged
    second = source_fingerprint(str(src))
    assert second != first
    (src / "val" / "extra.txt").write_text("x")  # a file added deeper down
    assert source_fingerprint(str(src)) not in (first, second)
    archive = make_archive(tmp_path / "a", "zip")
    digest = source_fingerprint(str(archive))
    os.utime(archive, ns=(time.time_ns(), time.time_ns() + 2 * 10**9))
    assert digest is not None and source_fingerprint(str(archive)) != digest
    assert source_fingerprint(LEGO_URL) is None and source_fingerprint(str(tmp_path / "missing")) is None
