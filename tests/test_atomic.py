"""schemas.atomic: fsync of file and folder on success, old file and no temp file on failure."""

from __future__ import annotations

import os
import stat

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from schemas import atomic as A


@pytest.fixture
def fsyncs(monkeypatch):
    """Every os.fsync, as ("dir" | "file", path), still calling the real one."""
    real = os.fsync
    seen: list[tuple[str, str]] = []

    def spy(fd):
        kind = "dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"
        seen.append((kind, os.readlink(f"/proc/self/fd/{fd}")))
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return seen


def _only(folder):
    return sorted(p.name for p in folder.iterdir())


class Boom(Exception):
    pass


def test_write_bytes_fsyncs_file_then_folder_and_keeps_usual_permissions(tmp_path, fsyncs):
    target = tmp_path / "a.json"
    A.write_text_atomic(target, "{}\n")
    assert target.read_text() == "{}\n"
    assert [k for k, _ in fsyncs] == ["file", "dir"]
    assert fsyncs[1][1] == str(tmp_path)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600
    assert _only(tmp_path) == ["a.json"]


def test_open_atomic_failure_mid_write_leaves_old_file_and_no_temp(tmp_path, fsyncs):
    target = tmp_path / "shard.tar"
    target.write_bytes(b"old")
    with pytest.raises(Boom), A.open_atomic(target, tmp=tmp_path / "shard.tar.tmp") as f:
        f.write(b"new, half")
        raise Boom
    assert target.read_bytes() == b"old"
    assert _only(tmp_path) == ["shard.tar"]
    assert fsyncs == []


def test_atomic_path_for_a_library_that_writes_by_name(tmp_path, fsyncs):
    target = tmp_path / "t.parquet"
    table = pa.table({"x": [1, 2]})
    with A.atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp != target
        pq.write_table(table, tmp)
    assert pq.read_table(target).equals(table)
    assert [k for k, _ in fsyncs] == ["file", "dir"]
    with pytest.raises(Boom), A.atomic_path(target) as tmp:
        pq.write_table(pa.table({"x": [3]}), tmp)
        raise Boom
    assert pq.read_table(target).equals(table)
    assert _only(tmp_path) == ["t.parquet"]


def test_atomic_file_commit_and_abort(tmp_path, fsyncs):
    target = tmp_path / "e.mcap"
    af = A.AtomicFile(target, tmp=tmp_path / "e.mcap.tmp")
    af.file.write(b"x")
    assert _only(tmp_path) == ["e.mcap.tmp"]
    af.commit()
    assert target.read_bytes() == b"x" and _only(tmp_path) == ["e.mcap"]
    assert [k for k, _ in fsyncs] == ["file", "dir"]
    with pytest.raises(ValueError, match="already"):
        af.commit()
    af = A.AtomicFile(target)
    af.file.write(b"y")
    af.abort()
    assert target.read_bytes() == b"x" and _only(tmp_path) == ["e.mcap"]


def test_failing_rename_removes_the_temp_file(tmp_path):
    target = tmp_path / "d"
    (target / "inside").mkdir(parents=True)  # a non-empty folder cannot be replaced by a file
    with pytest.raises(OSError):
        A.write_bytes_atomic(target, b"z")
    assert _only(tmp_path) == ["d"]


def test_atomic_directory(tmp_path, fsyncs):
    out = tmp_path / "session"
    with A.atomic_directory(out) as tmp:
        assert tmp.parent == tmp_path and not out.exists()
        (tmp / "sub").mkdir()
        (tmp / "sub" / "f.csv").write_text("a\n")
    assert (out / "sub" / "f.csv").read_text() == "a\n"
    assert ("dir", str(tmp_path)) in fsyncs  # the rename made durable
    assert any(k == "file" and p.endswith("/sub/f.csv") for k, p in fsyncs)
    with pytest.raises(Boom), A.atomic_directory(tmp_path / "other") as tmp:
        (tmp / "f").write_text("half")
        raise Boom
    assert _only(tmp_path) == ["session"]
