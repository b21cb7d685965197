"""The shared atomic-write helpers: complete file or none, usual permissions, no leftovers."""

import os
import stat

import pytest
from womd_io.atomic import atomic_path, atomic_write_bytes, atomic_write_text


def test_write_text_creates_file_with_umask_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        out = atomic_write_text(tmp_path / "sub" / "a.json", '{"a": 1}')
    finally:
        os.umask(mask)
    assert out.read_text() == '{"a": 1}'
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    assert sorted(p.name for p in out.parent.iterdir()) == ["a.json"]


def test_failure_keeps_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "data.bin"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError, match="boom"), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]


def test_atomic_path_keeps_suffix_and_replaces(tmp_path):
    target = tmp_path / "fig.png"
    with atomic_path(target, suffix=".png") as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path and tmp != target
        tmp.write_bytes(b"png")
    assert target.read_bytes() == b"png"
