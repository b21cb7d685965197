"""Preprocessing side by side (issue 11): ``womd-io convert``, a upb parse floor and MTR's
``data_preprocess.py``, one process each, on the same TFRecord shards, in one run.

Usage::

    uv run python tools/bench_preprocess.py                      # no MTR row (says why)
    uv run python tools/bench_preprocess.py --real-scenes 100 --synth-scenes 50 \\
        --mtr-dir /tmp/mtr_scratch --mtr-python /tmp/mtr_venv/bin/python \\
        --markdown runs/preprocess.md --json runs/preprocess.json

Inputs (written under ``--work``, a temporary folder by default):

* ``real``: the real WOMD sample record (``../shared/data/womd`` or ``$SPARSCENE_DATA``)
  repeated ``--real-scenes`` times into one shard; copy ``k`` differs only in its
  ``scenario_id`` (``<id>-0007``; parse with upb, set the id, serialize: the rest of the record
  stays byte-identical, checked), so per-scene outputs do not overwrite each other.
* ``synthetic``: ``--synth-scenes`` WOMD-sized synthetic scenes (``womd_io.synthetic``,
  ``womd`` preset, ``--synth-seed``) in one shard, as ``womd-io synth`` writes them.

Rows (each a whole command in a fresh process, except the floor):

* ``womd-io convert``: ``womd-io convert SHARD --out DIR --workers 1 --no-progress``
  (TFRecord -> four Parquet tables + manifest).
* ``MTR data_preprocess.py``: ``PYTHON data_preprocess.py IN OUT`` run with the working directory
  ``--mtr-dir`` (a scratch folder holding MTR's ``data_preprocess.py`` and ``waymo_types.py``;
  MTR's code is never part of this repository), IN holding ``training/SHARD`` and an empty
  ``validation/``: ``tf.data.TFRecordDataset`` -> ``scenario_pb2.Scenario.ParseFromString`` ->
  per-object Python loops -> one pickle per scene. Its multiprocessing pool gets one shard, so
  one worker process does all the per-scene work.
* ``womd-io convert (REF)``, with ``--before REF``: the same command and timer with the
  ``womd_io`` sources of git ref ``REF`` (``git archive`` into the work folder, first on
  ``PYTHONPATH``): today's code against the code before a change, in the same run.
* ``upb parse floor``: in this process, ``womd_io.proto.scenario_pb2.Scenario.ParseFromString``
  of every payload, already in memory (protobuf's upb backend; nothing is decoded further).

CPU time is what is compared (the machine may be shared by other jobs). *Including start-up*:
the whole command over N scenes, user + system time of the process and all its reaped
descendants (``resource.getrusage(RUSAGE_CHILDREN)`` deltas around ``subprocess.run``), divided
by N. *After start-up*: the tool's per-shard function (``womd_io.convert.convert(...,
workers=1)``; MTR's ``process_waymo_data_with_scenario_proto``, what its pool worker runs)
timed with ``time.process_time`` inside a fresh process after its imports (all threads of the
process count), divided by N. Start-up = the difference. The floor is ``time.process_time``
around the parse loop. Each measurement is repeated ``--repeat`` times (MTR: ``--mtr-repeat``)
and the lowest CPU time (and lowest wall time) is kept. Every run checks that the tool wrote N
scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from io import BytesIO
from pathlib import Path

from _timing import cpu_model
from google.protobuf.internal import api_implementation
from womd_io import iter_records, write_records
from womd_io.proto import scenario_pb2

SAMPLE = Path("womd") / "motion_data_one_scenario.tfrecord"
REPO = Path(__file__).resolve().parent.parent


def _data_root() -> Path:
    env = os.environ.get("SPARSCENE_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


@dataclass
class Run:
    """Lowest CPU and wall seconds over repeats of one command on one shard."""

    scenes: int
    cpu_s: float
    wall_s: float
    out_bytes: int = 0


@dataclass
class Row:
    """One tool on one input: the whole command, and the shard function timed in-process."""

    tool: str
    input: str
    whole: Run
    after: Run | None = None
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def scenes(self) -> int:
        return self.whole.scenes

    @property
    def cpu_ms_incl(self) -> float:
        return 1e3 * self.whole.cpu_s / self.scenes

    @property
    def wall_ms_incl(self) -> float:
        return 1e3 * self.whole.wall_s / self.scenes

    @property
    def cpu_ms_after(self) -> float:
        run = self.after or self.whole
        return 1e3 * run.cpu_s / self.scenes

    @property
    def wall_ms_after(self) -> float:
        run = self.after or self.whole
        return 1e3 * run.wall_s / self.scenes

    @property
    def startup_cpu_s(self) -> float:
        return self.whole.cpu_s - self.after.cpu_s if self.after is not None else 0.0


# ---------------------------------------------------------------- inputs


def real_payloads(sample: Path, n: int) -> list[bytes]:
    """``n`` copies of the sample record, copy ``k`` with scenario id ``<id>-<k:04d>``."""
    payload = next(iter(iter_records(sample))).payload
    msg = scenario_pb2.Scenario()
    msg.ParseFromString(payload)
    if msg.SerializeToString() != payload:
        raise SystemExit(f"{sample}: upb does not re-serialize the record byte for byte")
    base = msg.scenario_id
    out = []
    for k in range(n):
        msg.scenario_id = f"{base}-{k:04d}"
        out.append(msg.SerializeToString())
    return out


def synthetic_payloads(n: int, seed: int) -> list[bytes]:
    """Scenes ``0..n-1`` of ``seed`` (``womd`` preset), serialized as ``womd-io synth`` does."""
    from womd_io import encode_scenario, generate_scenario

    return [encode_scenario(generate_scenario(seed, index=i)) for i in range(n)]


def input_payloads(real: int, synth: int, seed: int = 0) -> list[tuple[str, list[bytes]]]:
    """The benchmark inputs ``(name, payloads)``: ``real`` copies of the real sample (skipped,
    saying so, when it is absent) and ``synth`` synthetic scenes of ``seed``; 0 leaves one out."""
    out = []
    sample = _data_root() / SAMPLE
    if real > 0 and sample.is_file():
        out.append((f"real x{real}", real_payloads(sample, real)))
    elif real > 0:
        print(f"real sample not found at {sample}; skipped", file=sys.stderr)
    if synth > 0:
        out.append((f"synthetic {synth}", synthetic_payloads(synth, seed)))
    return out


def write_shard(folder: Path, payloads: list[bytes]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "bench.tfrecord-00000-of-00001"
    write_records(path, payloads)
    return path


# ---------------------------------------------------------------- measuring

# The per-shard function of each tool timed inside a fresh process, after its imports: what a
# scene costs once the interpreter, the libraries and (for MTR) TensorFlow are loaded. The last
# line of stdout is a JSON {"cpu": s, "wall": s}; CPU is the whole process's (all threads).
_TIMER = (
    "import json, sys, time\n"
    "{imports}\n"
    "t, c = time.perf_counter(), time.process_time()\n"
    "{call}\n"
    "print(json.dumps({{'cpu': time.process_time() - c, 'wall': time.perf_counter() - t}}))\n"
)
CONVERT_TIMED = _TIMER.format(
    imports="from womd_io import convert\nimport womd_io\n"
    "print(json.dumps({'module': womd_io.__file__}))",
    call="r = convert([sys.argv[1]], sys.argv[2], workers=1, progress=False)\n"
    "assert r.exit_code == 0, r",
)
MTR_TIMED = _TIMER.format(
    imports="import os\nsys.path.insert(0, os.getcwd())\nimport data_preprocess as mtr\n"
    "os.makedirs(sys.argv[2])",
    call="mtr.process_waymo_data_with_scenario_proto(sys.argv[1], output_path=sys.argv[2])",
)


def run_command(
    cmd: list[str], cwd: Path | None = None, env: dict[str, str] | None = None
) -> tuple[float, float, str]:
    """(CPU seconds of the command and its reaped children, wall seconds, stdout)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"{' '.join(cmd[:2])} ... exited {proc.returncode}: {' | '.join(tail)}")
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return cpu, wall, proc.stdout


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def best_of(repeat: int, once: Callable[[], Run]) -> Run:
    """Lowest CPU and lowest wall over ``repeat`` calls of ``once``."""
    runs = [once() for _ in range(repeat)]
    return Run(
        scenes=runs[0].scenes,
        cpu_s=min(r.cpu_s for r in runs),
        wall_s=min(r.wall_s for r in runs),
        out_bytes=runs[0].out_bytes,
    )


@dataclass(frozen=True)
class Tool:
    """How to run one preprocessing tool: its whole command and its in-process timer."""

    name: str
    python: str
    cwd: Path | None
    whole: Callable[[Path, Path], list[str]]  # (input root, output folder) -> argv
    timed_code: str
    input_layout: str  # "file": the shard itself; "mtr": IN/training/SHARD + IN/validation
    outputs: Callable[[Path], int]  # output folder -> number of scenes written
    env: dict[str, str] | None = None  # environment of its processes (None: this one's)
    module_root: Path | None = None  # with env: womd_io must be imported from under here


def _mtr_input(shard: Path, root: Path) -> Path:
    (root / "in" / "training").mkdir(parents=True)
    (root / "in" / "validation").mkdir()
    os.symlink(shard, root / "in" / "training" / shard.name)
    return root / "in"


def measure(tool: Tool, shard: Path, scenes: int, work: Path, repeat: int) -> tuple[Run, Run]:
    """(whole command, per-shard function after start-up) on ``shard``, best of ``repeat``."""

    def once(timed: bool) -> Run:
        root = Path(tempfile.mkdtemp(prefix="run_", dir=work))
        try:
            out = root / "out"
            if timed:
                inp = shard
                cmd = [tool.python, "-c", tool.timed_code, str(shard), str(out)]
            else:
                inp = _mtr_input(shard, root) if tool.input_layout == "mtr" else shard
                cmd = tool.whole(inp, out)
            cpu, wall, stdout = run_command(cmd, cwd=tool.cwd, env=tool.env)
            if timed:
                lines = stdout.strip().splitlines()
                inner = json.loads(lines[-1])
                cpu, wall = inner["cpu"], inner["wall"]
                module = json.loads(lines[0]).get("module", "") if len(lines) > 1 else ""
                if tool.module_root is not None and not module.startswith(str(tool.module_root)):
                    raise RuntimeError(f"{tool.name} imported {module}, not {tool.module_root}")
            written = tool.outputs(out)
            if written != scenes:
                raise RuntimeError(f"{tool.name} wrote {written} scenes, expected {scenes}")
            return Run(scenes, cpu, wall, folder_bytes(out))
        finally:
            shutil.rmtree(root, ignore_errors=True)

    return best_of(repeat, lambda: once(False)), best_of(repeat, lambda: once(True))


def _parquet_scenes(out: Path) -> int:
    import pyarrow.parquet as pq

    return sum(pq.ParquetFile(p).metadata.num_rows for p in (out / "scenarios").glob("*.parquet"))


def export_packages(ref: str, dest: Path) -> Path:
    """``packages/`` of git ``ref`` under ``dest`` (``git archive``); returns ``dest``."""
    blob = subprocess.run(
        ["git", "-C", str(REPO), "archive", ref, "packages"], check=True, capture_output=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def convert_tool(before: str | None = None, src_root: Path | None = None) -> Tool:
    """``womd-io convert`` of this checkout, or (``before``) of the sources under ``src_root``."""
    exe = Path(sys.executable).with_name("womd-io")
    cli = [str(exe)] if exe.exists() and before is None else [sys.executable, "-m", "womd_io.cli"]
    env = module_root = None
    if before is not None and src_root is not None:
        module_root = src_root / "packages" / "womd_io" / "src"
        env = {**os.environ, "PYTHONPATH": str(module_root)}
    return Tool(
        name="womd-io convert" if before is None else f"womd-io convert ({before})",
        python=sys.executable,
        cwd=None,
        whole=lambda src, out: [
            *cli,
            "convert",
            str(src),
            "--out",
            str(out),
            "--workers",
            "1",
            "--no-progress",
        ],  # fmt: skip
        timed_code=CONVERT_TIMED,
        input_layout="file",
        outputs=_parquet_scenes,
        env=env,
        module_root=module_root,
    )


def find_mtr_script(mtr_dir: Path) -> Path | None:
    """``data_preprocess.py`` in ``mtr_dir`` or in an MTR checkout's ``mtr/datasets/waymo``."""
    for d in (mtr_dir, mtr_dir / "mtr" / "datasets" / "waymo"):
        if (d / "data_preprocess.py").is_file() and (d / "waymo_types.py").is_file():
            return d / "data_preprocess.py"
    return None


def _mtr_scenes(out: Path) -> int:
    train = out / "processed_scenarios_training"
    return len(list((train if train.is_dir() else out).glob("sample_*.pkl")))


def mtr_tool(script: Path, python: str) -> Tool:
    return Tool(
        name="MTR data_preprocess.py",
        python=python,
        cwd=script.parent,
        whole=lambda src, out: [python, script.name, str(src), str(out)],
        timed_code=MTR_TIMED,
        input_layout="mtr",
        outputs=_mtr_scenes,
    )


def upb_floor(payloads: list[bytes], repeat: int) -> Run:
    def once() -> Run:
        msg = scenario_pb2.Scenario()
        t, c = time.perf_counter(), time.process_time()
        for p in payloads:
            msg.ParseFromString(p)
        return Run(len(payloads), time.process_time() - c, time.perf_counter() - t)

    return best_of(repeat, once)


def mtr_info(python: str) -> str:
    code = (
        "import tensorflow as tf, google.protobuf as pb;"
        "from google.protobuf.internal import api_implementation as a;"
        "print(f'TensorFlow {tf.__version__}, protobuf {pb.__version__} ({a.Type()})')"
    )
    proc = subprocess.run([python, "-c", code], capture_output=True, text=True)
    return proc.stdout.strip() or "unknown versions"


# ---------------------------------------------------------------- report


def bench_input(name: str, payloads: list[bytes], args: argparse.Namespace) -> list[Row]:
    work: Path = args.work_dir
    shard = write_shard(work / name, payloads)
    n = len(payloads)
    extra = {"tfrecord_bytes_per_scene": shard.stat().st_size / n}
    rows = [Row("upb parse floor", name, upb_floor(payloads, args.repeat), extra=extra)]
    tools = [(convert_tool(), args.repeat)]
    if args.before is not None:
        tools.append((convert_tool(args.before, args.before_src), args.repeat))
    if args.mtr_script is not None:
        tools.append((mtr_tool(args.mtr_script, args.mtr_python), args.mtr_repeat))
    for tool, repeat in tools:
        print(f"[{name}] {tool.name} ...", file=sys.stderr)
        whole, after = measure(tool, shard, n, work, repeat)
        rows.append(Row(tool.name, name, whole, after, extra=extra))
    return rows


def markdown(rows: list[Row], meta: dict[str, str]) -> str:
    lines = [
        f"Machine: {meta['cpu']}, {meta['cores']} logical CPUs, load average {meta['load_start']}"
        f" at the start and {meta['load_end']} at the end; Python {meta['python']}, protobuf "
        f"{meta['protobuf']} ({meta['backend']}); MTR: {meta['mtr']}.",
        "",
        "| input | tool | CPU ms/scene after start-up | CPU ms/scene incl. start-up | "
        "start-up CPU s | wall ms/scene after start-up | wall ms/scene incl. start-up | "
        "output kB/scene | "
        "CPU after start-up vs womd-io convert |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        ours = next(x for x in rows if x.input == r.input and x.tool == "womd-io convert")
        ratio = r.cpu_ms_after / ours.cpu_ms_after
        has_startup = r.after is not None  # the floor runs in this process: no start-up
        startup = f"{r.startup_cpu_s:.2f}" if has_startup else "-"
        cpu_incl = f"{r.cpu_ms_incl:.2f}" if has_startup else "-"
        wall_incl = f"{r.wall_ms_incl:.2f}" if has_startup else "-"
        out_kb = f"{r.whole.out_bytes / r.scenes / 1e3:.0f}" if r.whole.out_bytes else "-"
        lines.append(
            f"| {r.input} ({r.scenes} scenes, "
            f"{r.extra['tfrecord_bytes_per_scene'] / 1e3:.0f} kB each) | {r.tool} | "
            f"{r.cpu_ms_after:.2f} | {cpu_incl} | {startup} | {r.wall_ms_after:.2f} | "
            f"{wall_incl} | "
            f"{out_kb} | {ratio:.2f}x |"
        )
    if meta["mtr"].startswith("skipped"):
        lines += ["", f"MTR row {meta['mtr']}."]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        epilog="Example: uv run python tools/bench_preprocess.py --mtr-dir /tmp/mtr_scratch "
        "--mtr-python /tmp/mtr_venv/bin/python --markdown runs/preprocess.md",
    )
    ap.add_argument("--real-scenes", type=int, default=100, help="copies of the real record")
    ap.add_argument("--synth-scenes", type=int, default=50, help="synthetic scenes (0: none)")
    ap.add_argument("--synth-seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (lowest CPU)")
    ap.add_argument("--mtr-repeat", type=int, default=2, help="runs per MTR measurement")
    ap.add_argument("--mtr-dir", type=Path, default=None,
                    help="scratch folder with MTR's data_preprocess.py and waymo_types.py "
                    "(or an MTR checkout); without it the MTR row is skipped")  # fmt: skip
    ap.add_argument("--mtr-python", default=None,
                    help="Python with tensorflow and waymo-open-dataset for MTR")  # fmt: skip
    ap.add_argument("--before", metavar="REF", default=None,
                    help="also run womd-io convert of git ref REF (e.g. 297e56e), same shards")  # fmt: skip
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: temp)")
    ap.add_argument("--json", type=Path, default=None, help="write all numbers here")
    ap.add_argument("--markdown", type=Path, default=None, help="write the table here")
    args = ap.parse_args(argv)
    if args.real_scenes < 2 and args.synth_scenes < 2:
        ap.error("need --real-scenes or --synth-scenes >= 2 (the marginal cost needs N >= 2)")
    return args


def mtr_setup(args: argparse.Namespace) -> str:
    """Sets ``args.mtr_script``; returns the MTR line of the report."""
    args.mtr_script = None
    if args.mtr_dir is None or args.mtr_python is None:
        return "skipped: give --mtr-dir and --mtr-python to run MTR's data_preprocess.py"
    script = find_mtr_script(args.mtr_dir)
    if script is None:
        return f"skipped: no data_preprocess.py + waymo_types.py in {args.mtr_dir}"
    if shutil.which(args.mtr_python) is None:
        return f"skipped: --mtr-python {args.mtr_python} is not an executable"
    args.mtr_script = script.resolve()
    return f"`{script}` under {mtr_info(args.mtr_python)}"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    meta = {
        "cpu": cpu_model(),
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "protobuf": __import__("google.protobuf").protobuf.__version__,
        "backend": api_implementation.Type(),
        "load_start": f"{os.getloadavg()[0]:.1f}",
        "mtr": mtr_setup(args),
    }
    print(f"MTR: {meta['mtr']}", file=sys.stderr)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench_preprocess_") as tmp:
        args.work_dir = (args.work or Path(tmp)).resolve()
        args.before_src = None
        if args.before is not None:
            args.before_src = export_packages(args.before, args.work_dir / "before-src")
        sample = _data_root() / SAMPLE
        if args.real_scenes >= 2 and sample.is_file():
            rows += bench_input("real", real_payloads(sample, args.real_scenes), args)
        elif args.real_scenes >= 2:
            print(f"real sample not found at {sample}; real rows skipped", file=sys.stderr)
        if args.synth_scenes >= 2:
            payloads = synthetic_payloads(args.synth_scenes, args.synth_seed)
            rows += bench_input("synthetic", payloads, args)
    meta["load_end"] = f"{os.getloadavg()[0]:.1f}"
    table = markdown(rows, meta)
    print(table)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(table)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        data = [
            {**asdict(r), "cpu_ms_after": r.cpu_ms_after, "cpu_ms_incl": r.cpu_ms_incl,
             "wall_ms_after": r.wall_ms_after, "wall_ms_incl": r.wall_ms_incl,
             "startup_cpu_s": r.startup_cpu_s}
            for r in rows
        ]  # fmt: skip
        args.json.write_text(json.dumps({"meta": meta, "rows": data}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
