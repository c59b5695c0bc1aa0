import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import PipelineError
from pipeline.io import (
    PAUSE_ENV,
    atomic_dir,
    atomic_file,
    read_ply,
    write_json,
    write_ply_points,
    write_text,
)
from tests.conftest import REPO


def test_atomic_file_appears_only_on_success(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_file(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_file(target) as tmp:
        tmp.write_text("whole")
    assert target.read_text() == "whole"


def test_atomic_dir_replaces_only_on_success(tmp_path):
    target = tmp_path / "res"
    with atomic_dir(target) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(target) as tmp:
            (tmp / "b").write_text("2")
            raise KeyboardInterrupt
    assert sorted(p.name for p in target.iterdir()) == ["a"]
    assert [p.name for p in tmp_path.iterdir()] == ["res"]


def test_outputs_get_ordinary_permissions_and_stale_temporaries_are_cleared(tmp_path):
    old = os.umask(0o022)
    try:
        (tmp_path / ".res.abc.partial").mkdir()  # what a SIGKILLed earlier write leaves
        (tmp_path / ".m.json.xyz.partial").write_text("{")
        (tmp_path / ".res.download.tmp").write_text("")  # not ours: left alone
        with atomic_dir(tmp_path / "res") as tmp:
            (tmp / "x").write_text("1")
        write_json(tmp_path / "m.json", {"a": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "res").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "m.json").stat().st_mode) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == [".res.download.tmp", "m.json", "res"]


def test_json_files_written_as_one_are_renamed_in_order(tmp_path):
    from pipeline.io import write_json_files

    items = [(tmp_path / f"{n}.json", {"n": n}) for n in ("val", "test", "train")]
    write_json_files(items)
    times = [(tmp_path / f"{n}.json").stat().st_ctime_ns for n in ("val", "test", "train")]  # rename sets ctime
    assert times == sorted(times)
    with pytest.raises(ValueError):  # a value JSON cannot hold: nothing at all is written
        write_json_files([(tmp_path / "a.json", {"x": 1}), (tmp_path / "b.json", {"x": float("nan")})])
    assert not (tmp_path / "a.json").exists() and not list(tmp_path.glob(".*.partial"))


def test_a_crash_between_the_two_renames_leaves_a_parked_folder_the_next_write_clears(tmp_path):
    # What a SIGKILL between atomic_dir's renames leaves: the old target parked in .res.<random>.old/x
    # (and the finished temporary, cleared as any .partial).
    (tmp_path / ".res.k3x9_q2a.old" / "x").mkdir(parents=True)
    (tmp_path / ".res.k3x9_q2a.old" / "x" / "metrics.json").write_text("{}")
    (tmp_path / ".res.emptyone.old").mkdir()  # killed before the first rename
    (tmp_path / ".res.mine.old").mkdir()  # a user's folder that only looks like ours: kept
    (tmp_path / ".res.mine.old" / "notes.txt").write_text("keep me")
    (tmp_path / ".res.json.a1b2c3d4.partial").write_text("{")  # res.json's temporary, not res's
    with atomic_dir(tmp_path / "res") as tmp:
        (tmp / "a").write_text("1")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".res.json.a1b2c3d4.partial", ".res.mine.old", "res"]
    assert (tmp_path / ".res.mine.old" / "notes.txt").read_text() == "keep me"


def _record_fsyncs(monkeypatch, target):
    """Wrap os.fsync (the OS, not the product) to note, per call, which inode it flushed and
    whether the target had its name yet."""
    calls = []
    real = os.fsync

    def fsync(fd):
        calls.append((os.fstat(fd).st_ino, target.exists()))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return calls


def test_atomic_file_syncs_the_data_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    calls = _record_fsyncs(monkeypatch, target)
    write_json(target, {"a": 1})
    file_ino, dir_ino = target.stat().st_ino, tmp_path.stat().st_ino
    assert (file_ino, False) in calls  # the temporary's data, before it became out.json
    assert calls[-1] == (dir_ino, True)  # the folder's entry, after the rename
    assert calls.index((file_ino, False)) < calls.index((dir_ino, True))


def test_atomic_dir_syncs_every_file_and_folder_inside_then_the_parent(tmp_path, monkeypatch):
    target = tmp_path / "res"
    calls = _record_fsyncs(monkeypatch, target)
    with atomic_dir(target) as tmp:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "a.png").write_bytes(b"png")
        (tmp / "b.txt").write_text("b")
    before = {ino for ino, named in calls if not named}
    inside = {p.stat().st_ino for p in [target, target / "sub", target / "sub" / "a.png", target / "b.txt"]}
    assert inside <= before  # all flushed while still under the temporary name
    assert calls[-1] == (tmp_path.stat().st_ino, True)


def test_the_pause_hook_stops_a_write_just_before_its_rename(tmp_path, subprocess_env):
    # The test-only hook tests/test_kill_each_stage.py uses: SIGKILLed there, the target is absent,
    # the temporary is whole, and the next write clears it.
    target = tmp_path / "big.txt"
    code = "import sys; from pipeline.io import write_text; write_text(sys.argv[1], 'whole' * 1000)"
    env = {**subprocess_env, PAUSE_ENV: "big.*"}
    proc = subprocess.Popen([sys.executable, "-c", code, str(target)], env=env, cwd=REPO)
    marker = tmp_path / ".big.txt.paused"
    deadline = time.time() + 60
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert marker.exists(), f"the write never paused (exit code {proc.poll()})"
    proc.kill()
    proc.wait()
    tmp = Path(marker.read_text().strip())
    assert not target.exists() and tmp.read_text() == "whole" * 1000 and tmp.name.endswith(".partial")
    write_text(target, "again")
    assert target.read_text() == "again" and not tmp.exists()


# ----------------------------------------------------------------------------- PLY


def test_ply_reader_reads_ascii_and_refuses_lists(tmp_path):
    path = tmp_path / "a.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
        "property double z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 1 2\n3.5 4 5\n3 0 1 1\n"
    )
    xyz, rgb = read_ply(path)
    assert xyz.tolist() == [[0, 1, 2], [3.5, 4, 5]] and rgb is None
    path.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar float x\nend_header\n1 0\n")
    with pytest.raises(PipelineError, match="not supported"):
        read_ply(path)


def test_ply_reader_reads_back_what_write_ply_points_writes_and_big_endian_files(tmp_path):
    rng = np.random.default_rng(0)
    xyz, rgb = rng.normal(size=(50, 3)).astype(np.float32), rng.integers(0, 256, (50, 3)).astype(np.uint8)
    write_ply_points(tmp_path / "points.ply", xyz, rgb)
    back, colours = read_ply(tmp_path / "points.ply")
    assert back.dtype == np.float64 and np.array_equal(back, xyz.astype(np.float64)) and np.array_equal(colours, rgb)
    rows = np.zeros(
        2,
        dtype=[
            ("x", ">f8"),
            ("y", ">f8"),
            ("z", ">f8"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("alpha", "u1"),
        ],
    )
    rows["x"], rows["y"], rows["z"], rows["green"] = [1.5, -2.0], [0.25, 3.0], [7.0, 8.0], [9, 200]
    header = (
        "ply\nformat binary_big_endian 1.0\ncomment any tool\nelement vertex 2\nproperty double x\n"
        "property double y\nproperty double z\nproperty uchar red\nproperty uchar green\n"
        "property uchar blue\nproperty uchar alpha\nend_header\n"
    )
    (tmp_path / "big.ply").write_bytes(header.encode() + rows.tobytes())
    back, colours = read_ply(tmp_path / "big.ply")
    assert back.tolist() == [[1.5, 0.25, 7.0], [-2.0, 3.0, 8.0]] and colours[:, 1].tolist() == [9, 200]


def test_ply_reader_names_the_file_and_the_callers_stage_when_it_cannot_read_it(tmp_path):
    write_ply_points(tmp_path / "points.ply", np.zeros((10, 3)), np.zeros((10, 3)))
    cut = tmp_path / "cut.ply"
    cut.write_bytes((tmp_path / "points.ply").read_bytes()[:-5])
    with pytest.raises(PipelineError, match=r"^\[report\] .*cut\.ply is truncated: 10 vertices announced"):
        read_ply(cut, "report")
    (tmp_path / "no.ply").write_text("not a ply")
    with pytest.raises(PipelineError, match=r"no\.ply is not a PLY file"):
        read_ply(tmp_path / "no.ply")
