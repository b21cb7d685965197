"""Run one job per shard on an engine: this process, a local process pool, or Ray.

``run(jobs, fn, engine, on_progress=..., on_result=...)`` calls ``fn(job, progress)`` for
every job and hands each result to ``on_result`` in this process as soon as it is ready
(return ``False`` from it to stop: jobs not started are cancelled). ``progress(n)`` inside a
job reports ``n`` more units (scenes) done; they reach ``on_progress`` while the job runs
(process pool) or when it ends (Ray). ``fn`` and the jobs must be picklable: ``fn`` a
module-level function, a job plain data.

Engines (:class:`EngineKind`):

- ``local``: ``workers`` spawned processes (in this process when ``workers`` is 1 or there is
  one job); workers exit when this process dies.
- ``ray``: one Ray task per job (``max_retries``: a task whose worker process or node dies is
  rerun by Ray that many times; an exception raised by ``fn`` is not retried). Joins the Ray
  cluster at ``ray_address`` (``auto``, ``ray://host:10001``, ...), or starts a local Ray with
  ``workers`` CPUs when there is none and shuts it down at the end. Needs ``womd-io[ray]``.

Used by ``womd-io convert`` and ``scenegraph build``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Generic, TypeVar

from womd_io.errors import ExitCode, InputError, UserError
from womd_io.storage import Location, shares_memory
from womd_io.workers import exit_with_parent

__all__ = ["EngineKind", "Engine", "EngineError", "engine_for", "run", "import_ray"]

J = TypeVar("J")
R = TypeVar("R")
Progress = Callable[[int], None]
_POLL_S = 0.2


class EngineKind(StrEnum):
    LOCAL = "local"
    RAY = "ray"


@dataclass(frozen=True)
class Engine:
    """Where jobs run: ``kind``, ``workers`` (processes, or local Ray CPUs), the Ray cluster
    address (``None``: a local Ray) and Ray's ``max_retries`` per task."""

    kind: EngineKind = EngineKind.LOCAL
    workers: int = 1
    ray_address: str | None = None
    max_retries: int = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", EngineKind(self.kind))
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be at least 0, got {self.max_retries}")
        if self.ray_address is not None and self.kind is not EngineKind.RAY:
            raise ValueError("ray_address needs engine kind 'ray'")


def engine_for(
    kind: EngineKind | str,
    workers: int,
    ray_address: str | None,
    where: Sequence[Location],
    max_retries: int = 3,
) -> Engine:
    """The engine for a command whose inputs and outputs are ``where``: a missing Ray extra
    is reported before any work, and ``memory://`` (it exists in this process only) runs in
    this process, or is refused with Ray."""
    engine = Engine(EngineKind(kind), workers, ray_address, max_retries)
    if engine.kind is EngineKind.RAY:
        import_ray()
    memory = [w for w in where if shares_memory(w)]
    if memory and engine.kind is EngineKind.RAY:
        raise InputError(f"{memory[0]}: memory:// exists in this process only; Ray cannot see it")
    return Engine(workers=1) if memory else engine


class EngineError(UserError):
    """A job could not be run to its end by the engine (exit code 1): names the job."""

    exit_code = ExitCode.INPUT


def run(
    jobs: Sequence[J],
    fn: Callable[[J, Progress], R],
    engine: Engine,
    *,
    on_progress: Progress,
    on_result: Callable[[R], bool],
    describe: Callable[[J], str] = str,
) -> None:
    """Run ``fn(job, progress)`` for every job on ``engine`` (see the module doc)."""
    if not jobs:
        return
    if engine.kind is EngineKind.RAY:
        _run_ray(jobs, fn, engine, on_progress, on_result, describe)
    elif engine.workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            if not on_result(fn(job, on_progress)):
                break
    else:
        _run_pool(jobs, fn, engine.workers, on_progress, on_result)


# ---- local process pool -------------------------------------------------------------------

_QUEUE: Any = None


def _init_worker(queue: Any, parent: int) -> None:
    global _QUEUE
    _QUEUE = queue
    exit_with_parent(parent)


def _pool_call(fn: Callable[[Any, Progress], Any], job: Any) -> Any:
    """Run one job in a pool worker; progress goes to the parent in batches of 16."""
    pending = [0]

    def progress(n: int) -> None:
        pending[0] += n
        if pending[0] >= 16:
            _QUEUE.put(pending[0])
            pending[0] = 0

    try:
        return fn(job, progress)
    finally:
        if pending[0]:
            _QUEUE.put(pending[0])


def _drain(queue: Any, on_progress: Progress) -> None:
    got = 0
    while True:
        try:
            got += queue.get_nowait()
        except Exception:
            break
    on_progress(got)


def _run_pool(
    jobs: Sequence[J], fn: Callable[[J, Progress], R], workers: int, on_progress: Progress,
    on_result: Callable[[R], bool],
) -> None:  # fmt: skip
    """``workers`` spawned processes (no manager process; workers exit when this one dies)."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    pool = cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(queue, os.getpid())
    )
    try:
        pending = {pool.submit(_pool_call, fn, job) for job in jobs}
        while pending:
            done, pending = cf.wait(pending, timeout=_POLL_S, return_when=cf.FIRST_COMPLETED)
            _drain(queue, on_progress)
            for f in done:
                if f.cancelled():
                    continue
                if not on_result(f.result()):
                    for p in pending:
                        p.cancel()
            pending = {p for p in pending if not p.cancelled()}
        _drain(queue, on_progress)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)
        queue.close()
        queue.join_thread()


# ---- Ray ------------------------------------------------------------------------------------


def import_ray() -> Any:
    """The ``ray`` module, or one line naming the extra that installs it.

    Ray's workers run this Python (every node needs womd-io installed): Ray's ``uv run``
    integration, which would copy the working directory and build a new environment per
    session (40 s here), is turned off unless the caller set ``RAY_ENABLE_UV_RUN_RUNTIME_ENV``.
    """
    os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    try:
        import ray
    except ImportError:
        raise InputError(
            "--engine ray needs Ray: pip install 'womd-io[ray]' (or uv sync --extra ray)"
        ) from None
    return ray


@dataclass(frozen=True)
class _Counted(Generic[R]):
    result: R
    units: int


def _ray_call(fn: Callable[[Any, Progress], R], job: Any) -> _Counted[R]:
    units = [0]

    def progress(n: int) -> None:
        units[0] += n

    return _Counted(fn(job, progress), units[0])


def _ray_session(ray: Any, engine: Engine) -> bool:
    """Join or start Ray; ``True`` when this call started it (and must shut it down)."""
    if ray.is_initialized():
        return False
    kw: dict[str, Any] = {"include_dashboard": False, "configure_logging": False}
    if engine.ray_address is not None:
        ray.init(address=engine.ray_address, **kw)
    else:
        ray.init(num_cpus=engine.workers, **kw)
    return True


def _run_ray(
    jobs: Sequence[J], fn: Callable[[J, Progress], R], engine: Engine, on_progress: Progress,
    on_result: Callable[[R], bool], describe: Callable[[J], str],
) -> None:  # fmt: skip
    """One Ray task per job, retried by Ray when its worker dies; results as they finish."""
    ray = import_ray()
    started = _ray_session(ray, engine)
    try:
        task = ray.remote(num_cpus=1, max_retries=engine.max_retries)(_ray_call)
        owner = {task.remote(fn, job): job for job in jobs}
        pending = list(owner)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=_POLL_S)
            for ref in done:
                try:
                    counted = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    for p in pending:
                        ray.cancel(p)
                    raise EngineError(
                        f"{describe(owner[ref])}: Ray task failed after "
                        f"{engine.max_retries} retries: {_first_line(exc)}; rerun the command "
                        "to finish (what is done is kept)"
                    ) from None
                on_progress(counted.units)
                if not on_result(counted.result):
                    for p in pending:
                        ray.cancel(p)
                    pending = []
    finally:
        if started:
            ray.shutdown()


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return (lines[0] if lines else type(exc).__name__)[:300]
