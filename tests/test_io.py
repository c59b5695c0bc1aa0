import os
import stat

import pytest

from pipeline.io import atomic_dir, atomic_file, write_json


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
