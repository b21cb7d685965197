"""``sparmodel demo``: the whole pipeline on a fresh clone, on CPU, in a few minutes.

Stages (each reads only the artifact of the stage before it, as in ``docs/design.md``, "Data flow"):

1. **synthesise**: WOMD-format TFRecord shards of synthetic scenes
   (:func:`womd_io.synthetic.write_synthetic_shards`), a training set and a held-out set drawn
   with different seeds (so no held-out scene, map or agent is seen in training);
2. **convert**: TFRecords -> the Parquet dataset (:func:`womd_io.convert`);
3. **graphs**: Parquet -> graph cache (:func:`scenegraph.cache.build_cache`, radius 30 m, ``OFF``);
4. **train**: :func:`sparmodel.train.train` (the one training loop) with the
   :meth:`~sparmodel.config.TrainConfig.cpu_budget` recipe for a time budget (``--minutes``):
   the ``cpu-small`` model, AdamW and a cosine decay over the *time* budget (the step count is
   not known in advance on a shared CPU), on the graphs in memory, validating on the first
   held-out scenes after every epoch; the run folder is ``model/`` (``last.pt``,
   ``metrics.jsonl``, ``run.toml``, ``tensorboard/``);
5. **evaluate**: held-out scenes through the official-metrics code
   (:func:`sparmodel.evaluate.evaluate_predictions`) against constant velocity scored by the same
   code (:func:`sparmodel.evaluate.evaluate_constant_velocity`);
6. **report**: ``metrics.md`` / ``metrics.json`` (headline: held-out minFDE@8s against constant
   velocity), ``training_curve.png``, prediction pictures of a few held-out scenes and, when the
   real WOMD sample is available (``--womd PATH``, else ``$SPARSCENE_DATA/womd`` or
   ``<repo>/../shared/data/womd``), of the real scene.

Folder layout under ``--out``::

    synthetic/{train,heldout}/*.tfrecord   parquet/{train,heldout}/   graphs/{train,heldout}/
    model/ (a sparmodel train run folder, replaced by a rerun; history.json: per-step curve)
    report/ (see sparmodel.report)
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from womd_io.atomic import atomic_write_text

from sparmodel import report as rep
from sparmodel.demo_config import (  # noqa: F401 - re-exported, the demo API
    DEFAULT_MODEL_OVERRIDES,
    DemoConfig,
    auto_threads,
)

if TYPE_CHECKING:
    import torch
    from rich.console import Console
    from rich.progress import TaskID
    from scenegraph.graph import SceneGraph
    from womd_io.progress import ProgressBar

    from sparmodel.config import ModelConfig, TrainConfig
    from sparmodel.metrics import MotionMetrics
    from sparmodel.train import TrainHistory, TrainResult

WOMD_SAMPLE_NAME = "motion_data_one_scenario.tfrecord"


def find_womd_sample(explicit: Path | None = None, repo_root: Path | None = None) -> Path | None:
    """The real WOMD sample: ``explicit`` (file, or folder holding the sample) when given, else
    ``$SPARSCENE_DATA/womd/<sample>``, else ``<repo>/../shared/data/womd/<sample>`` (the repo of
    this file, then the working directory as the repo). ``None``
    when nothing is found; an ``explicit`` path that does not exist raises ``FileNotFoundError``."""
    if explicit is not None:
        p = Path(explicit)
        if p.is_dir():
            cand = p / WOMD_SAMPLE_NAME
            if cand.is_file():
                return cand
            files = sorted(q for q in p.iterdir() if ".tfrecord" in q.name)
            if files:
                return files[0]
            raise FileNotFoundError(f"--womd {p}: no TFRecord file in this folder")
        if not p.is_file():
            raise FileNotFoundError(f"--womd {p}: no such file")
        return p
    env = os.environ.get("SPARSCENE_DATA")
    if env:
        cand = Path(env) / "womd" / WOMD_SAMPLE_NAME
        return cand if cand.is_file() else None
    roots = [repo_root] if repo_root is not None else [_repo_root(), Path.cwd()]
    for root in roots:
        if root is None:
            continue
        cand = root.parent / "shared" / "data" / "womd" / WOMD_SAMPLE_NAME
        if cand.is_file():
            return cand
    return None


def _repo_root() -> Path | None:
    """The workspace root holding this package (the folder with ``packages/``), if any."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "packages").is_dir() and (parent / "pyproject.toml").is_file():
            return parent
    return None


# --------------------------------------------------------------------------- stages


@dataclass
class DemoResult:
    """What :func:`run_demo` produced: paths, the headline comparison and stage timings (s)."""

    out: Path
    report_dir: Path
    checkpoint: Path
    headline: rep.Headline
    model_metrics: MotionMetrics
    cv_metrics: MotionMetrics
    files: list[Path]
    timings: dict[str, float]
    history: TrainHistory
    real_scene: dict[str, Any] | None = None


class _Stages:
    """A rich progress display: one line per stage, plus the detail of the running one."""

    def __init__(self, console: Console | None, enabled: bool) -> None:
        self.progress: ProgressBar | None = None
        self.tasks: dict[str, TaskID] = {}
        self.timings: dict[str, float] = {}
        self._t0: dict[str, float] = {}
        if enabled:
            from womd_io.progress import ProgressBar

            columns = ("[bold blue]{task.description:<12}", "bar:30", "count", "elapsed",
                       "{task.fields[info]}")  # fmt: skip
            self.progress = ProgressBar(columns, enabled=True, console=console)

    def __enter__(self) -> _Stages:
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def start(self, name: str, total: float) -> None:
        self._t0[name] = time.perf_counter()
        if self.progress is not None:
            self.tasks[name] = self.progress.add_task(name, total=total, info="")

    def update(self, name: str, completed: float | None = None, info: str | None = None) -> None:
        if self.progress is not None and name in self.tasks:
            kw: dict[str, Any] = {}
            if completed is not None:
                kw["completed"] = completed
            if info is not None:
                kw["info"] = info
            self.progress.update(self.tasks[name], **kw)

    def finish(self, name: str, info: str = "") -> float:
        dt = time.perf_counter() - self._t0.get(name, time.perf_counter())
        self.timings[name] = dt
        if self.progress is not None and name in self.tasks:
            self.progress.complete(self.tasks[name], info=info)
        return dt

    def log(self, text: str) -> None:
        if self.progress is not None:
            self.progress.log(text)


def _synthesise(cfg: DemoConfig, stages: _Stages) -> tuple[list[Path], list[Path]]:
    total = cfg.num_train + cfg.num_heldout
    stages.start("synthesise", total)
    done = [0]

    def tick() -> None:
        done[0] += 1
        stages.update("synthesise", completed=done[0], info=f"scene {done[0]}/{total}")

    from womd_io.synthetic import SynthConfig
    from womd_io.synthetic.shards import write_synthetic_split

    shards = write_synthetic_split(
        cfg.out / "synthetic", cfg.num_train, cfg.num_heldout, cfg.seed,
        SynthConfig.preset(cfg.synth_preset), cfg.num_shards, tick,
    )  # fmt: skip
    stages.finish("synthesise", f"{cfg.num_train} train + {cfg.num_heldout} held-out scenes")
    return shards


def _convert(
    cfg: DemoConfig, stages: _Stages, shards: tuple[list[Path], list[Path]]
) -> tuple[Path, Path]:
    import womd_io

    stages.start("convert", 2)
    dirs = []
    for k, (name, src) in enumerate(zip(("train", "heldout"), shards, strict=True)):
        dst = cfg.out / "parquet" / name
        womd_io.convert(src, dst, workers=cfg.workers, progress=False).raise_for_failure()
        dirs.append(dst)
        stages.update("convert", completed=k + 1)
    stages.finish("convert", f"Parquet in {cfg.out / 'parquet'}")
    return dirs[0], dirs[1]


def _graphs(
    cfg: DemoConfig, stages: _Stages, parquet: tuple[Path, Path]
) -> tuple[list[SceneGraph], list[SceneGraph]]:
    from sparmodel.data import load_graphs

    gcfg = cfg.graph_config()
    stages.start("graphs", 2)
    out: list[list[SceneGraph]] = []
    for k, (name, src) in enumerate(zip(("train", "heldout"), parquet, strict=True)):
        out.append(load_graphs(src, cfg.out / "graphs" / name, gcfg, cfg.workers))
        stages.update("graphs", completed=k + 1)
    stages.finish("graphs", f"{gcfg.describe()}; {len(out[0])} + {len(out[1])} scenes")
    return out[0], out[1]


def _real_scene(
    cfg: DemoConfig, model: torch.nn.Module, path: Path, report_dir: Path
) -> dict[str, Any]:
    """Predict and draw the real WOMD scene(s) of ``path``; metrics for information only."""
    import womd_io
    from scenegraph.build import build_scene_graph

    from sparmodel.baselines_cv import constant_velocity_predictions
    from sparmodel.evaluate import evaluate_constant_velocity, evaluate_predictions
    from sparmodel.predict import predict_all

    scenarios = list(womd_io.read_tfrecord_scenarios(path))
    if not scenarios:
        raise ValueError(f"{path}: no scenarios")
    gcfg = cfg.graph_config()
    graphs = [build_scene_graph(s, gcfg) for s in scenarios]
    preds = predict_all(model, graphs, cfg.batch_scenes)
    cv = constant_velocity_predictions(scenarios)
    files = []
    for k, s in enumerate(scenarios[: max(cfg.pictures, 1)]):
        files.append(
            rep.plot_scene_predictions(
                report_dir / f"real_womd_{k}_{rep.safe_name(s.scenario_id)}.png", s, preds, cv,
                title=f"real WOMD scenario {s.scenario_id} (model trained on synthetic scenes)",
            )
        )  # fmt: skip
    info: dict[str, Any] = {"path": str(path), "scenarios": [s.scenario_id for s in scenarios],
                            "pictures": [str(f) for f in files]}  # fmt: skip
    if scenarios[0].num_steps == 91:
        mm = evaluate_predictions(preds, scenarios, with_map=False)
        cvm = evaluate_constant_velocity(scenarios, with_map=False)
        info["model_min_fde_8s"] = mm.get("ALL", 8).min_fde
        info["cv_min_fde_8s"] = cvm.get("ALL", 8).min_fde
        info["objects"] = mm.num_objects
    return info


def _train(
    cfg: DemoConfig, stages: _Stages, tcfg: TrainConfig, train_graphs: list[SceneGraph],
    held_graphs: list[SceneGraph],
) -> tuple[TrainResult, TrainHistory]:  # fmt: skip
    """Stage 4: :func:`sparmodel.train.train` for the time budget into ``out/model`` (a previous
    demo run there is replaced), validating on the first ``val_scenes`` held-out scenes."""
    import torch

    from sparmodel.data import SceneDataset
    from sparmodel.train import StepRecord, TrainHistory, train

    run_dir = Path(tcfg.out)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    torch.set_num_threads(cfg.threads if cfg.threads is not None else auto_threads())
    hist = TrainHistory()
    seconds = cfg.minutes * 60.0
    stages.start("train", seconds)

    def on_step(rec: StepRecord) -> None:
        hist.on_step(rec)
        stages.update(
            "train", completed=rec.progress * seconds,
            info=f"step {rec.step}  loss {rec.loss:.3f}  lr {rec.lr:.1e}",
        )  # fmt: skip

    val = SceneDataset(held_graphs[: cfg.val_scenes]) if cfg.val_scenes else None
    result = train(tcfg, SceneDataset(train_graphs), val, on_step=on_step)
    result.model.eval()
    hist.add_validation(result.metrics)
    atomic_write_text(run_dir / "history.json", json.dumps(hist.to_dict()))
    stages.finish(
        "train", f"{len(hist.step)} steps, {hist.epochs:.1f} epochs, "
        f"final loss {hist.loss[-1]:.3f}" if hist.loss else "no steps",
    )  # fmt: skip
    return result, hist


def run_demo(cfg: DemoConfig, console: Console | None = None, progress: bool = True) -> DemoResult:
    """Run every stage (see the module docstring); returns a :class:`DemoResult`."""
    import womd_io

    from sparmodel.baselines_cv import constant_velocity_predictions
    from sparmodel.evaluate import evaluate_constant_velocity, evaluate_predictions
    from sparmodel.predict import predict_all

    t_all = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    report_dir = cfg.out / "report"
    womd_path = find_womd_sample(cfg.womd) if (cfg.womd or cfg.search_womd) else None
    model_cfg = cfg.model_config()
    tcfg = cfg.train_config(cfg.out / "model", cfg.out / "graphs" / "train")
    with _Stages(console, progress) as stages:
        shards = _synthesise(cfg, stages)
        parquet = _convert(cfg, stages, shards)
        train_graphs, held_graphs = _graphs(cfg, stages, parquet)
        result, hist = _train(cfg, stages, tcfg, train_graphs, held_graphs)
        model = result.model
        if result.last_checkpoint is None:
            raise RuntimeError(f"training wrote no checkpoint into {cfg.out / 'model'}")
        ckpt = result.last_checkpoint

        stages.start("evaluate", 3)
        held_scenarios = list(womd_io.read_scenarios(parquet[1]))
        stages.update("evaluate", completed=1, info="model predictions")
        preds = predict_all(model, held_graphs, cfg.batch_scenes)
        model_m = evaluate_predictions(preds, held_scenarios)
        stages.update("evaluate", completed=2, info="constant velocity")
        cv_m = evaluate_constant_velocity(held_scenarios)
        head = rep.headline(model_m, cv_m)
        stages.finish("evaluate", head.sentence())

        stages.start("report", 2 + cfg.pictures + (1 if womd_path else 0))
        files: list[Path] = []
        cv_preds = constant_velocity_predictions(held_scenarios)
        files.append(
            rep.plot_training_curve(
                report_dir / "training_curve.png", hist.step, hist.loss, hist.val_step,
                hist.val_min_fde, title=f"{model_cfg.variant} ({cfg.model_preset}), "
                f"{cfg.num_train} synthetic scenes, {cfg.minutes:g} min",
            )
        )  # fmt: skip
        stages.update("report", completed=1)
        for k, i in enumerate(rep.pick_scenes(held_scenarios, preds, cfg.pictures)):
            s = held_scenarios[i]
            files.append(
                rep.plot_scene_predictions(
                    report_dir / f"scene_{k}_{rep.safe_name(s.scenario_id)}.png", s, preds,
                    cv_preds, title=f"held-out synthetic scenario {s.scenario_id}",
                )
            )  # fmt: skip
            stages.update("report", completed=2 + k)
        real: dict[str, Any] | None = None
        if womd_path is not None:
            try:
                real = _real_scene(cfg, model, womd_path, report_dir)
                files += [Path(p) for p in real["pictures"]]
            except (ValueError, OSError) as exc:
                real = {"path": str(womd_path), "error": str(exc)}
                stages.log(f"[yellow]real WOMD sample {womd_path} not drawn: {exc}")
        timings = dict(stages.timings)
        info = _report_info(cfg, model_cfg, tcfg, result, hist, timings, womd_path, real)
        md, js = rep.write_metrics(
            report_dir, {"SparScene (this run)": model_m, "constant velocity": cv_m}, head, info
        )
        files = [md, js, *files]
        stages.finish("report", f"{len(files)} files in {report_dir}")
    timings = dict(stages.timings)
    timings["total"] = time.perf_counter() - t_all
    return DemoResult(
        out=cfg.out, report_dir=report_dir, checkpoint=ckpt, headline=head,
        model_metrics=model_m, cv_metrics=cv_m, files=files, timings=timings, history=hist,
        real_scene=real,
    )  # fmt: skip


def _report_info(
    cfg: DemoConfig,
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    result: TrainResult,
    hist: TrainHistory,
    timings: dict[str, float],
    womd_path: Path | None,
    real: dict[str, Any] | None,
) -> dict[str, Any]:
    import torch
    from womd_io.synthetic.shards import HELDOUT_SEED_OFFSET

    from sparmodel.model import SparSceneModel

    params = sum(p.numel() for p in SparSceneModel(model_cfg).parameters())
    info: dict[str, Any] = {
        "data": f"{cfg.num_train} training + {cfg.num_heldout} held-out synthetic scenes "
        f"(preset {cfg.synth_preset!r}, seeds {cfg.seed} / {cfg.seed + HELDOUT_SEED_OFFSET})",
        "graphs": cfg.graph_config().describe(),
        "model": f"preset {cfg.model_preset!r}, variant {model_cfg.variant}, {params:,} parameters"
        + (f", overrides {cfg.model_overrides}" if cfg.model_overrides else ""),
        "training": f"{len(hist.step)} steps of {tcfg.batch_scenes} scenes "
        f"({hist.epochs:.1f} epochs) in {cfg.minutes:g} min (ended by {result.stopped}, "
        f"{result.train_time_s:.0f} s of training), AdamW lr {tcfg.lr:g} with "
        f"{tcfg.warmup_steps} warm-up steps, cosine to {tcfg.min_lr:g}, torch CPU threads "
        f"{torch.get_num_threads()}",
        "checkpoint": str(result.last_checkpoint),
        "stage timings (s)": ", ".join(f"{k} {v:.1f}" for k, v in timings.items()),
    }
    if hist.val_min_fde:
        info["held-out minFDE@8s during training (all supervised agents, m)"] = ", ".join(
            f"{v:.2f}" for v in hist.val_min_fde
        )
    if womd_path is None:
        info["real WOMD sample"] = "not found (give --womd PATH)"
    elif real is not None and "error" not in real:
        txt = f"{womd_path}: scenario {', '.join(real['scenarios'])}"
        if "model_min_fde_8s" in real:
            txt += (
                f"; minFDE@8s model {real['model_min_fde_8s']:.2f} m, constant velocity "
                f"{real['cv_min_fde_8s']:.2f} m over {real['objects']} objects (one real scene: "
                "an illustration, not a benchmark)"
            )
        info["real WOMD sample"] = txt
    elif real is not None:
        info["real WOMD sample"] = f"{womd_path}: failed ({real['error']})"
    return info


def with_overrides(cfg: DemoConfig, **kw: Any) -> DemoConfig:
    """``dataclasses.replace`` that ignores ``None`` values (CLI defaults)."""
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
