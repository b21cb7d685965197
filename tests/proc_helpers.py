"""Helpers for kill -9 and engine tests: wait for a condition, find processes from /proc (the
descendants of a pid, those naming a string), tell whether they are still alive, and read the
files a run leaves behind."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def wait_for(cond: Callable[[], object], timeout: float = 120.0) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


def _stat_fields(pid: int | str) -> list[str]:
    """``/proc/PID/stat`` after the command name: ``[state, ppid, ...]`` (OSError when gone)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def _pids() -> list[int]:
    return [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit()]


def descendants(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for p in _pids():
        try:
            ppid = int(_stat_fields(p)[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(p)
    out: set[int] = set()
    todo = [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        state = _stat_fields(pid)[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def processes_naming(text: str) -> list[int]:
    """Pids of live processes whose command line contains ``text``."""
    out = []
    for p in _pids():
        try:
            named = text.encode() in Path(f"/proc/{p}/cmdline").read_bytes()
        except OSError:
            continue
        if named and alive(p):
            out.append(p)
    return out


def still_alive(pids: Iterable[int], timeout: float = 20.0) -> list[bytes]:
    """Wait up to ``timeout`` s for every one of ``pids`` to exit; the command lines of those
    still alive then (empty when all exited), for the assertion message."""
    pids = list(pids)
    wait_for(lambda: not any(alive(p) for p in pids), timeout=timeout)
    out = []
    for p in pids:
        if alive(p):
            try:
                out.append(Path(f"/proc/{p}/cmdline").read_bytes())
            except OSError:
                continue
    return out


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (temporary files included) by relative path, with its bytes."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@contextmanager
def local_ray_session(test_module: str) -> Iterator[Any]:
    """A local Ray (2 CPUs) for one test module, whose functions its workers receive by value
    (they cannot import the test module); on exit, every process of the session is gone."""
    from womd_io import import_ray

    ray = import_ray()
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[test_module])
    session = Path(ray._private.worker.global_worker.node.get_session_dir_path()).name
    assert processes_naming(session), "the Ray session's processes should be visible"
    try:
        yield ray
    finally:
        ray.shutdown()
    # a generous bound: a killed worker's teardown can lag ray.shutdown on a loaded machine
    left = not wait_for(lambda: not processes_naming(session), 60)
    assert not left, (
        f"Ray processes left after shutdown: {still_alive(processes_naming(session), 0)}"
    )
