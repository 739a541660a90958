"""simplerecon.core.io: atomic writes (temp file in the same folder, then os.replace)."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from simplerecon.core.io import atomic_path, atomic_write_bytes, atomic_write_json, atomic_write_text, file_mode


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
        assert tmp.suffix == ".png" and tmp.name.startswith(".image.png.") and tmp.parent == tmp_path
    with atomic_path(tmp_path / "vol.bin", suffix=".npz") as tmp:
        assert tmp.suffix == ".npz"
        np.savez(tmp, a=np.arange(3))  # numpy would append .npz to any other name
    assert np.load(tmp_path / "vol.bin")["a"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["image.png", "vol.bin"]


def test_library_picks_format_from_temp_name(tmp_path):
    from PIL import Image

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
    import simplerecon.core.io as sio
    from simplerecon.data.synthetic.writer import atomic_write_bytes as w
    from simplerecon.viz import atomic_write_bytes as v2
    from simplerecon.viz.report import atomic_write_bytes as v

    assert w is sio.atomic_write_bytes and v is sio.atomic_write_bytes and v2 is sio.atomic_write_bytes
