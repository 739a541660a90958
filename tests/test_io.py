"""simplerecon.core.io: atomic writes (temp file in the same folder, then os.replace), and the removal of
the temp files of writers killed mid-write."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import simplerecon.core.io as sio
from simplerecon.core.io import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    file_mode,
    is_stale_temp_file,
    remove_stale_temp_files,
    temp_path_for,
)
from simplerecon.data.synthetic.writer import atomic_write_bytes as w
from simplerecon.viz import atomic_write_bytes as v2
from simplerecon.viz.report import atomic_write_bytes as v


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def test_write_bytes_text_json_leave_no_temp(tmp_path):
    a = atomic_write_bytes(tmp_path / "sub" / "a.bin", b"\x00\x01")  # parent folder created
    b = atomic_write_bytes(tmp_path / "sub" / "b.bin", [b"ab", b"cd"])  # chunks
    t = atomic_write_text(tmp_path / "sub" / "t.txt", "héllo\n")
    j = atomic_write_json(tmp_path / "sub" / "j.json", {"x": [1, 2]})
    assert a.read_bytes() == b"\x00\x01" and b.read_bytes() == b"abcd"
    assert t.read_bytes() == "héllo\n".encode()
    assert j.read_text() == json.dumps({"x": [1, 2]}, indent=2) + "\n" and json.loads(j.read_text()) == {"x": [1, 2]}
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["a.bin", "b.bin", "j.json", "t.txt"]


def test_overwrite_replaces_content(tmp_path):
    p = tmp_path / "f.txt"
    atomic_write_text(p, "old")
    atomic_write_text(p, "new", fsync=True)
    assert p.read_text() == "new" and [q.name for q in tmp_path.iterdir()] == ["f.txt"]


def test_error_keeps_old_content_and_no_temp(tmp_path):
    p = tmp_path / "f.txt"
    p.write_text("old")
    seen = []
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(p) as tmp:
            seen.append(tmp)
            tmp.write_text("half-writ")
            raise RuntimeError("boom")
    assert seen and seen[0].parent == tmp_path and not seen[0].exists()
    assert p.read_text() == "old" and [q.name for q in tmp_path.iterdir()] == ["f.txt"]

    def chunks():
        yield b"partial"
        raise ValueError("generator failed")

    with pytest.raises(ValueError):
        atomic_write_bytes(p, chunks())
    assert p.read_text() == "old" and [q.name for q in tmp_path.iterdir()] == ["f.txt"]


def test_error_on_new_file_leaves_nothing(tmp_path):
    with pytest.raises(KeyError):
        with atomic_path(tmp_path / "new.png"):
            raise KeyError("x")
    assert list(tmp_path.iterdir()) == []


def test_temp_name_keeps_extension(tmp_path):
    with atomic_path(tmp_path / "image.png") as tmp:
        assert tmp.suffix == ".png" and tmp.name.startswith(".image.png.tmp-") and tmp.parent == tmp_path
        assert f"-{os.getpid()}-" in tmp.name and is_stale_temp_file(tmp) is False  # its writer: this process
    with atomic_path(tmp_path / "vol.bin", suffix=".npz") as tmp:
        assert tmp.suffix == ".npz"
        np.savez(tmp, a=np.arange(3))  # numpy would append .npz to any other name
    assert np.load(tmp_path / "vol.bin")["a"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["image.png", "vol.bin"]


def test_library_picks_format_from_temp_name(tmp_path):
    with atomic_path(tmp_path / "x.jpg") as tmp:
        Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp)  # format from the extension
    assert Image.open(tmp_path / "x.jpg").format == "JPEG"


def test_permissions_follow_umask_not_mkstemp(tmp_path, umask_022):
    assert file_mode() == 0o644
    a = atomic_write_bytes(tmp_path / "a.bin", b"x")
    with atomic_path(tmp_path / "b.txt") as tmp:
        tmp.write_text("y")
    assert _mode(a) == 0o644 and _mode(tmp_path / "b.txt") == 0o644
    plain = tmp_path / "plain"
    plain.write_bytes(b"z")
    assert _mode(a) == _mode(plain)


def test_permissions_other_umask(tmp_path):
    old = os.umask(0o027)
    try:
        p = atomic_write_json(tmp_path / "j.json", [1])
    finally:
        os.umask(old)
    assert _mode(p) == 0o640


def test_public_names_reexported():
    assert w is sio.atomic_write_bytes and v is sio.atomic_write_bytes and v2 is sio.atomic_write_bytes


def test_a_write_killed_midway_leaves_no_orphan_after_the_next_write(tmp_path, killed_writer, live_writer):
    """SIGKILL runs no cleanup: the temp file stays until the next atomic write into the folder removes it,
    while the temp file of a live concurrent writer is left alone."""
    orphan = killed_writer(tmp_path / "a.bin")
    assert orphan.is_file() and is_stale_temp_file(orphan)
    with live_writer(tmp_path / "b.bin") as busy:
        assert not is_stale_temp_file(busy)
        atomic_write_bytes(tmp_path / "c.bin", b"c")  # the first write into the folder in this process
        assert not orphan.exists() and busy.is_file()
        assert remove_stale_temp_files(tmp_path, older_than=time.time() + 60) == []  # live: kept, whatever its age
    assert remove_stale_temp_files(tmp_path) == [busy]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.bin"]


def test_stale_temp_files_by_pid_host_and_age(tmp_path):
    """A dead pid of this host: stale at any age. A pid reused by a process started after the file was last
    written (here: this process, for a file of a day ago): stale. Another host's, or an earlier version's
    name without a writer: only when older than the given time. Other files: never."""
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(done.stdout)
    tag = sio._writer_tag()
    day_ago = time.time() - 86400

    def make(name: str, mtime: float | None = None) -> Path:
        p = tmp_path / name
        p.write_bytes(b"x")
        if mtime is not None:
            os.utime(p, (mtime, mtime))
        return p

    dead = make(f".a.npz.tmp-{tag}-{dead_pid}-abc123.npz")
    reused = make(f".b.png.tmp-{tag}-{os.getpid()}-abc123.png", day_ago)
    mine = make(f".c.png.tmp-{tag}-{os.getpid()}-abc123.png")
    other_host = "0" * 8 if tag != "0" * 8 else "1" * 8
    foreign_old = make(f".d.ckpt.tmp-{other_host}-{os.getpid()}-abc.ckpt", day_ago)
    foreign_new = make(f".e.ckpt.tmp-{other_host}-{dead_pid}-abc.ckpt")
    legacy_old = [make(".f.json.k2j4h5g6.tmp.json", day_ago), make(".last.ckpt.1234.tmp", day_ago)]
    legacy_new = make(".g.json.k2j4h5g6.tmp.json")
    unrelated = [make("notes.tmp", day_ago), make(".hidden", day_ago), make("x.json.tmp-1-2", day_ago)]
    assert is_stale_temp_file(dead) and is_stale_temp_file(reused) and not is_stale_temp_file(mine)
    assert not is_stale_temp_file(foreign_old) and not is_stale_temp_file(legacy_old[0])  # no time given: kept
    removed = set(remove_stale_temp_files(tmp_path, older_than=time.time() - 60))
    assert removed == {dead, reused, foreign_old, *legacy_old}
    assert all(p.exists() for p in (mine, foreign_new, legacy_new, *unrelated))


def test_temp_path_for_names_a_file_of_this_writer(tmp_path):
    t = temp_path_for(tmp_path / "snapshot-000004.ckpt")
    assert t.parent == tmp_path and t.suffix == ".ckpt" and t.name.startswith(".snapshot-000004.ckpt.tmp-")
    assert not t.exists() and t != temp_path_for(tmp_path / "snapshot-000004.ckpt")
    t.write_bytes(b"x")
    assert not is_stale_temp_file(t)  # this process is alive
    assert remove_stale_temp_files(tmp_path / "missing") == []
