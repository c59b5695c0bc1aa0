import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.io import PAUSE_ENV, atomic_dir, atomic_file, write_json, write_text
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
    code = ("import sys; from pipeline.io import write_text; write_text(sys.argv[1], 'whole' * 1000)")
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
