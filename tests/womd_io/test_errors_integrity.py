"""The shared one-line error runner and the integrity helpers (CRC-32C, sidecars, temp owners)."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import crc32c
import pytest
import typer
from womd_io.atomic import atomic_path
from womd_io.errors import ExitCode, IntegrityError, OutputError, describe_os_error, run_cli
from womd_io.integrity import (
    Crc32c,
    check_file,
    crc32c_file,
    file_record,
    read_json,
    remove_dead_temps,
    temp_owner,
    write_json,
)


def _app(exc: BaseException) -> typer.Typer:
    app = typer.Typer()

    @app.command()
    def boom() -> None:
        raise exc

    @app.command()
    def ok() -> None:
        typer.echo("fine")

    return app


def _run(app: typer.Typer, args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    with pytest.raises(SystemExit) as info:
        run_cli(app, args)
    return int(info.value.code or 0), capsys.readouterr().err


@pytest.mark.parametrize(
    ("exc", "code", "text"),
    [
        (IntegrityError("/x/shard.arrow: CRC-32C 1 differs"), ExitCode.INTEGRITY, "shard.arrow"),
        (OutputError("/out: is a file, not a folder"), ExitCode.OUTPUT, "/out: is a file"),
        (
            OSError(errno.ENOSPC, "No space left on device", "/out/t.parquet"),
            ExitCode.OUTPUT,
            "/out/t.parquet: disk full",
        ),
        (
            PermissionError(errno.EACCES, "Permission denied", "/ro/x"),
            ExitCode.OUTPUT,
            "/ro/x: Permission denied",
        ),
        (
            FileNotFoundError(errno.ENOENT, "No such file or directory", "/in/a.tfrecord"),
            ExitCode.INPUT,
            "/in/a.tfrecord",
        ),
        (RuntimeError("surprise\nsecond line"), ExitCode.INTERNAL, "internal error: RuntimeError"),
    ],
)
def test_run_cli_prints_one_line_with_the_documented_code(
    exc: BaseException, code: ExitCode, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, err = _run(_app(exc), ["boom"], capsys)
    assert rc == int(code)
    assert err.count("\n") == 1 and err.startswith("error: ") and text in err
    assert "Traceback" not in err


def test_run_cli_debug_flag_anywhere_reraises(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(IntegrityError):
        run_cli(_app(IntegrityError("bad")), ["boom", "--debug"])
    rc, err = _run(_app(IntegrityError("bad")), ["ok"], capsys)
    assert rc == 0


def test_run_cli_debug_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SPARSCENE_DEBUG", "1")
    with pytest.raises(RuntimeError):
        run_cli(_app(RuntimeError("x")), ["boom"])


def test_usage_errors_keep_click_code(capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(_app(RuntimeError("x")), ["nope"], capsys)
    assert rc == 2 and "No such command" in err


def test_describe_os_error_two_names() -> None:
    e = OSError(errno.EXDEV, "Invalid cross-device link", "/a", None, "/b")
    assert describe_os_error(e) == "/a -> /b: Invalid cross-device link"


def test_crc32c_streaming_matches_one_shot(tmp_path: Path) -> None:
    data = os.urandom((1 << 22) + 12345)
    p = tmp_path / "f.bin"
    p.write_bytes(data)
    expect = f"{crc32c.crc32c(data):08x}"
    assert crc32c_file(p) == expect
    inc = Crc32c()
    for i in range(0, len(data), 1000):
        inc.update(data[i : i + 1000])
    assert inc.hexdigest() == expect and inc.nbytes == len(data)


def test_check_file_catches_flips_and_truncation(tmp_path: Path) -> None:
    p = tmp_path / "a.parquet"
    p.write_bytes(b"0123456789" * 100)
    rec = file_record(p)
    assert rec["file"] == "a.parquet" and rec["bytes"] == 1000
    check_file(p, rec)
    raw = bytearray(p.read_bytes())
    raw[500] ^= 0x40
    p.write_bytes(bytes(raw))
    check_file(p, rec, full=False)  # size still matches: the cheap check cannot see a flip
    with pytest.raises(IntegrityError, match=r"a\.parquet: CRC-32C .* \(corrupt\)"):
        check_file(p, rec)
    p.write_bytes(bytes(raw[:999]))
    with pytest.raises(IntegrityError, match="999 bytes"):
        check_file(p, rec, full=False)
    p.unlink()
    with pytest.raises(IntegrityError, match="missing"):
        check_file(p, rec)


def test_json_sidecar_errors_name_the_path(tmp_path: Path) -> None:
    p = tmp_path / "shard-00000.json"
    write_json(p, {"b": 1, "a": [1, 2]})
    assert read_json(p) == {"a": [1, 2], "b": 1}
    assert p.read_text() == json.dumps({"a": [1, 2], "b": 1}, indent=1, sort_keys=True) + "\n"
    p.write_text('{"a": ')
    with pytest.raises(IntegrityError, match=r"shard-00000\.json: not valid JSON"):
        read_json(p)


def test_temp_names_carry_host_and_pid(tmp_path: Path) -> None:
    target = tmp_path / "x.parquet"
    with atomic_path(target) as tmp:
        owner = temp_owner(tmp.name)
        assert owner is not None and owner.pid == os.getpid()
        tmp.write_bytes(b"1")
    assert target.read_bytes() == b"1"
    assert temp_owner("x.parquet") is None and temp_owner(".x.tmp-host-abc-") is None


def test_remove_dead_temps_keeps_live_and_young_foreign(tmp_path: Path) -> None:
    from womd_io.atomic import temp_name

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    dead_pid = int(dead.stdout)
    mine = temp_name("a.parquet")
    host = temp_owner(mine + "z")
    assert host is not None
    live = tmp_path / f"{mine}live.tmp"
    gone = tmp_path / f".b.parquet.tmp-{host.host}-{dead_pid}-q.tmp"
    young = tmp_path / ".c.parquet.tmp-otherhost-1-q.tmp"
    old = tmp_path / ".d.parquet.tmp-otherhost-1-q.tmp"
    plain = tmp_path / "e.parquet"
    for p in (live, gone, young, old, plain):
        p.write_bytes(b"x")
    past = time.time() - 2 * 24 * 3600
    os.utime(old, (past, past))
    removed = remove_dead_temps([tmp_path, tmp_path / "absent"])
    assert sorted(p.name for p in removed) == sorted([gone.name, old.name])
    assert live.exists() and young.exists() and plain.exists()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_a_writer_in_exit_counts_as_dead(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A killed worker whose exit is still tearing down its memory (task flag PF_EXITING set,
    not yet a zombie) can write nothing more: its temps are swept. Ray reports the worker lost
    in that window, and a rerun right after must not keep the dead worker's temp."""
    import womd_io.integrity as integrity
    from womd_io.atomic import temp_name

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        host = temp_owner(temp_name("a.parquet") + "z")
        assert host is not None
        temp = tmp_path / f".b.parquet.tmp-{host.host}-{child.pid}-q.tmp"
        temp.write_bytes(b"x")
        assert remove_dead_temps([tmp_path]) == [] and temp.exists()  # running: kept
        real = Path(f"/proc/{child.pid}/stat").read_text()
        head, tail = real.rsplit(")", 1)
        fields = tail.split()
        fields[6] = str(int(fields[6]) | 0x4)  # as /proc shows a task inside exit()
        exiting = f"{head}) {' '.join(fields)}\n"
        read_text = Path.read_text

        def fake(self: Path, *a: object, **k: object) -> str:
            if str(self) == f"/proc/{child.pid}/stat":
                return exiting
            return read_text(self, *a, **k)  # type: ignore[arg-type]

        monkeypatch.setattr(integrity.Path, "read_text", fake)
        assert remove_dead_temps([tmp_path]) == [temp] and not temp.exists()
    finally:
        child.kill()
        child.wait()
