"""formsim.outputs.atomic: a file is replaced whole or not at all, and no temporary is left."""

from __future__ import annotations

import os
import stat

import pytest

from formsim.outputs import atomic
from formsim.outputs.atomic import atomic_write, temp_files


class Boom(Exception):
    pass


def test_bytes_and_writer_functions_replace_the_file(tmp_path):
    path = tmp_path / "a.txt"
    assert atomic_write(path, b"one\n") == path
    assert path.read_bytes() == b"one\n"
    atomic_write(path, lambda f: (f.write(b"two"), f.write(b"\n")))
    assert path.read_bytes() == b"two\n"
    assert list(tmp_path.iterdir()) == [path]


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "a.txt"
    path.write_bytes(b"old")

    def half(f):
        f.write(b"new, but only ha")
        raise Boom

    with pytest.raises(Boom):
        atomic_write(path, half)
    assert path.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [path]


def test_a_failing_writer_creates_no_target(tmp_path):
    def fail(f):
        f.write(b"partial")
        raise KeyboardInterrupt  # a Ctrl-C mid-write cleans up too

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "b.bin", fail)
    assert list(tmp_path.iterdir()) == []


def test_a_failing_rename_removes_the_temporary(tmp_path):
    target = tmp_path / "dir"
    (target / "inside").mkdir(parents=True)  # os.replace cannot put a file over it
    with pytest.raises(OSError):
        atomic_write(target, b"x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir"]
    assert temp_files(tmp_path) == []


def test_temporaries_are_unique_and_found_by_temp_files(tmp_path, monkeypatch):
    names = []
    real_replace = os.replace

    def spy(src, dst):
        names.append(os.path.basename(src))
        return real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", spy)
    for _ in range(3):
        atomic_write(tmp_path / "s.csv", b"x")
    assert len(set(names)) == 3
    assert all(n.startswith(".s.csv.") and n.endswith(".tmp") for n in names)
    leftover = tmp_path / names[0]
    leftover.write_bytes(b"a killed process left this")
    assert temp_files(tmp_path, "s.*") == [leftover]
    assert temp_files(tmp_path, "other.*") == []


def test_file_and_directory_are_fsynced(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync

    def spy(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        return real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", spy)
    atomic_write(tmp_path / "f", b"data")
    assert synced == [False, True]  # the file's data, then the rename in its directory


def test_mode_follows_the_umask_as_open_would(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write(tmp_path / "m", b"x")
        with open(tmp_path / "ref", "wb"):
            pass
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "m").stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "ref").stat().st_mode) == 0o640
