"""The helpers every package shares: the source fingerprint, the atomic writers added for
logs and finished files, and the progress bar."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import crc32c
import pytest
from womd_io.atomic import atomic_append_text, atomic_copy
from womd_io.integrity import source_change, source_fingerprint
from womd_io.progress import ProgressBar

# ---- source fingerprint ---------------------------------------------------------------------


def _touch(p: Path, ns: int) -> None:
    os.utime(p, ns=(ns, ns))


def test_source_fingerprint_fields(tmp_path: Path) -> None:
    f = tmp_path / "a.bin"
    f.write_bytes(b"abc" * 100)
    fp = source_fingerprint(f)
    assert fp == {
        "size": 300,
        "mtime_ns": f.stat().st_mtime_ns,
        "crc32c": f"{crc32c.crc32c(f.read_bytes()):08x}",
    }
    assert "crc32c" not in source_fingerprint(f, with_hash=False)
    # nothing read twice: a CRC-32C from the reading pass, or a sidecar's record of that size
    assert source_fingerprint(f, crc32c="0badf00d")["crc32c"] == "0badf00d"
    assert (
        source_fingerprint(f, recorded={"bytes": 300, "crc32c": "deadbeef"})["crc32c"] == "deadbeef"
    )
    assert source_fingerprint(f, recorded={"bytes": 5, "crc32c": "deadbeef"}) == fp
    version = {"size": 300, "mtime_ns": 7}
    assert source_fingerprint(f, with_hash=False, version=version) == version


def test_source_change(tmp_path: Path) -> None:
    f = tmp_path / "a.bin"
    f.write_bytes(b"abc" * 100)
    fp = source_fingerprint(f)
    assert source_change(f, fp) is None
    _touch(f, fp["mtime_ns"] + 10**9)  # touched, same bytes: the CRC-32C decides
    assert source_change(f, fp) is None
    f.write_bytes(b"abd" * 100)  # same size, other bytes
    _touch(f, fp["mtime_ns"])  # even with the recorded mtime the content is checked ...
    assert source_change(f, fp) is None  # ... only when the stat is not trusted:
    assert source_change(f, fp, trust_stat=False) == (
        f"source file {f} was modified after its artifact was built"
    )
    _touch(f, fp["mtime_ns"] + 1)
    assert "was modified after the cache was built" in str(
        source_change(f, fp, artifact="the cache")
    )
    f.write_bytes(b"x")
    assert source_change(f, fp) == f"source file {f} changed size (300 -> 1 bytes)"
    assert source_change(f, {"size": 1, "mtime_ns": 0}) is not None  # no CRC recorded: changed
    old_format = {"bytes": 1, "mtime_ns": 0}
    assert source_change(f, old_format) == (
        f"source file {f} has a fingerprint of an older format; rebuild its artifact"
    )
    with pytest.raises(FileNotFoundError):
        source_change(tmp_path / "gone.bin", fp)


# ---- atomic writers -------------------------------------------------------------------------


def test_atomic_append_text(tmp_path: Path) -> None:
    log = tmp_path / "sub" / "metrics.jsonl"
    log.parent.mkdir()
    atomic_append_text(log, '{"epoch": 0}\n')
    atomic_append_text(log, '{"epoch": 1}\n')
    assert log.read_text() == '{"epoch": 0}\n{"epoch": 1}\n'
    assert sorted(p.name for p in log.parent.iterdir()) == ["metrics.jsonl"]  # no temp left


def test_atomic_copy_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = tmp_path / "stage.bin"
    src.write_bytes(b"0123456789")
    dst = tmp_path / "out" / "final.bin"
    assert atomic_copy(src, dst) == dst
    assert dst.read_bytes() == b"0123456789" and src.exists()

    def broken(a: object, b: str) -> None:
        Path(b).write_bytes(b"01")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("shutil.copyfile", broken)
    with pytest.raises(OSError):
        atomic_copy(src, tmp_path / "out" / "other.bin")
    assert sorted(p.name for p in dst.parent.iterdir()) == ["final.bin"]


# ---- progress bar ---------------------------------------------------------------------------


def test_progress_bar_goes_to_stderr() -> None:
    code = (
        "from womd_io.progress import ProgressBar\n"
        "with ProgressBar(['{task.description}', 'bar', 'count'], enabled=True) as b:\n"
        "    t = b.add_task('shards', total=3); b.advance(t); b.complete(t); b.print('note')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == ""
    assert "note" in out.stderr and "shards" in out.stderr and "3/3" in out.stderr


def test_hidden_progress_bar_does_nothing_and_imports_no_rich() -> None:
    code = (
        "import sys\n"
        "from womd_io.progress import ProgressBar\n"
        "b = ProgressBar(['bar'], enabled=False).start()\n"  # --quiet
        "t = b.add_task('x', total=2); b.advance(t); b.complete(t); b.print('no'); b.log('no')\n"
        "b.stop(); c = ProgressBar(['bar'])\n"  # stderr is a pipe here: hidden
        "print(t, b.shown, c.shown, 'rich' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["None", "False", "False", "False"]
    assert out.stderr == ""


def test_progress_bar_on_a_given_console() -> None:
    from rich.console import Console

    buf = io.StringIO()
    term = Console(file=buf, force_terminal=True, width=80)
    assert ProgressBar(["bar"], console=term).shown  # enabled=None: shown on a terminal
    assert not ProgressBar(["bar"], console=Console(file=io.StringIO())).shown
    with ProgressBar(["{task.description}", "bar:10", "count", "loss {task.fields[loss]:.2f}"],
                     console=term) as bar:  # fmt: skip
        t = bar.add_task("train", total=4, loss=1.5)
        bar.update(t, advance=2, loss=0.25)
    assert "train" in buf.getvalue() and "2/4" in buf.getvalue() and "loss 0.25" in buf.getvalue()
