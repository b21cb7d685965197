"""``sparmodel demo``: the whole pipeline on a fresh clone, on CPU, in a few minutes.

Stages (each reads only the artifact of the stage before it, as in ``docs/design.md``, "Data flow"):

1. **synthesise**: WOMD-format TFRecord shards of synthetic scenes
   (:func:`womd_io.synthetic.write_synthetic_shards`), a training set and a held-out set drawn
   with different seeds (so no held-out scene, map or agent is seen in training);
2. **convert**: TFRecords -> the Parquet dataset (:func:`womd_io.convert`);
3. **graphs**: Parquet -> graph cache (:func:`scenegraph.cache.build_cache`, radius 30 m, ``OFF``);
4. **train**: the ``cpu-small`` model for a wall-clock budget (``--minutes``) with AdamW and a
   cosine decay over the *time* budget (the step count is not known in advance on a shared CPU),
   reusing :func:`sparmodel.train.train_step`; a checkpoint is saved at the end;
5. **evaluate**: held-out scenes through the official-metrics code
   (:func:`sparmodel.evaluate.evaluate_predictions`) against constant velocity scored by the same
   code (:func:`sparmodel.evaluate.evaluate_constant_velocity`);
6. **report**: ``metrics.md`` / ``metrics.json`` (headline: held-out minFDE@8s against constant
   velocity), ``training_curve.png``, prediction pictures of a few held-out scenes and, when the
   real WOMD sample is available (``--womd PATH``, else ``$SPARSCENE_DATA/womd`` or
   ``<repo>/../shared/data/womd``), of the real scene.

Folder layout under ``--out``::

    synthetic/{train,heldout}/*.tfrecord   parquet/{train,heldout}/   graphs/{train,heldout}/
    model/model.pt   model/history.json     report/ (see sparmodel.report)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from womd_io.atomic import atomic_write_text

from sparmodel import report as rep
from sparmodel.demo_config import (  # noqa: F401 - re-exported, the demo API
    DEFAULT_MODEL_OVERRIDES,
    BudgetConfig,
    DemoConfig,
    auto_threads,
)

if TYPE_CHECKING:
    import torch
    from rich.console import Console
    from rich.progress import TaskID
    from scenegraph.config import GraphConfig
    from scenegraph.graph import SceneGraph
    from womd_io.progress import ProgressBar
    from womd_io.scenario import Scenario

    from sparmodel.config import ModelConfig
    from sparmodel.metrics import MotionMetrics
    from sparmodel.predictions import Predictions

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


# --------------------------------------------------------------------------- training


@dataclass
class TrainHistory:
    """Per optimiser step: ``step``, ``loss`` (mean best-of-6 smooth L1 over supervised agents),
    ``lr``, ``elapsed_s`` (training clock); per validation point: ``val_step``, ``val_loss``,
    ``val_min_fde`` (best of 6 at the last step, all supervised held-out agents, m)."""

    step: list[int] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    elapsed_s: list[float] = field(default_factory=list)
    val_step: list[int] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_min_fde: list[float] = field(default_factory=list)
    scenes_seen: int = 0
    epochs: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _batches(n: int, batch: int, seed: int) -> Iterator[list[int]]:
    """Endless shuffled batches of scene indices, one permutation per epoch."""
    epoch = 0
    while True:
        order = np.random.default_rng([seed, epoch]).permutation(n)
        for i in range(0, n, batch):
            yield order[i : i + batch].tolist()
        epoch += 1


def _collated(graphs: Sequence[SceneGraph], idx: list[int]) -> Any:
    from sparmodel.data import collate_scenes

    return collate_scenes([graphs[i] for i in idx])


def train_for_budget(
    model_config: ModelConfig,
    train_graphs: Sequence[SceneGraph],
    budget: BudgetConfig,
    val_graphs: Sequence[SceneGraph] | None = None,
    on_step: Callable[[int, float, float, float], None] | None = None,
    device: str | torch.device = "cpu",
) -> tuple[torch.nn.Module, TrainHistory]:
    """Train a fresh :class:`sparmodel.model.SparSceneModel` for ``budget.seconds``.

    ``on_step(step, loss, lr, fraction_of_budget)`` is called after every step (progress).
    Returns the model (eval mode) and its :class:`TrainHistory`.
    """
    import torch

    from sparmodel.data import seed_everything
    from sparmodel.model import SparSceneModel
    from sparmodel.train import evaluate_loss, make_optimizer, train_step

    if len(train_graphs) == 0:
        raise ValueError("no training scenes")
    if budget.threads is not None:
        torch.set_num_threads(budget.threads)
    seed_everything(budget.seed)
    model = SparSceneModel(model_config).to(device)
    opt = make_optimizer(model, budget.lr, budget.weight_decay)
    hist = TrainHistory()
    val_batches: list[Any] = []
    if val_graphs is not None and budget.val_points and budget.val_scenes:
        k = min(len(val_graphs), budget.val_scenes)
        val_batches = [
            _collated(val_graphs, list(range(i, min(k, i + budget.batch_scenes))))
            for i in range(0, k, budget.batch_scenes)
        ]
    marks = [(j + 1) / budget.val_points for j in range(budget.val_points)] if val_batches else []

    def validate(step: int) -> None:
        r = evaluate_loss(model, val_batches, torch.device(device))
        hist.val_step.append(step)
        hist.val_loss.append(float(r["val_loss"]))
        hist.val_min_fde.append(float(r["val_minFDE"]))

    elapsed = 0.0
    step = 0
    source = _batches(len(train_graphs), budget.batch_scenes, budget.seed)
    while elapsed < budget.seconds and (budget.max_steps is None or step < budget.max_steps):
        t0 = time.perf_counter()
        idx = next(source)
        batch = _collated(train_graphs, idx).to(device)
        fraction = elapsed / budget.seconds
        if budget.max_steps is not None:
            fraction = max(fraction, step / budget.max_steps)
        lr = budget.lr_at(step, fraction)
        for g in opt.param_groups:
            g["lr"] = lr
        stats = train_step(model, batch, opt, budget.grad_clip, where=f"at step {step}")
        elapsed += time.perf_counter() - t0
        step += 1
        hist.step.append(step)
        hist.loss.append(stats.loss)
        hist.lr.append(lr)
        hist.elapsed_s.append(elapsed)
        hist.scenes_seen += len(idx)
        done = elapsed / budget.seconds
        if budget.max_steps is not None:
            done = max(done, step / budget.max_steps)
        while marks and done >= marks[0]:
            marks.pop(0)
            validate(step)
        if on_step is not None:
            on_step(step, stats.loss, lr, min(done, 1.0))
    if marks and val_batches and (not hist.val_step or hist.val_step[-1] != step):
        validate(step)
    hist.epochs = hist.scenes_seen / len(train_graphs)
    model.eval()
    return model, hist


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


HELDOUT_SEED_OFFSET = 1_000_003


def write_shards_with_progress(
    out_dir: Path,
    num_scenes: int,
    num_shards: int,
    seed: int,
    config: Any,
    on_scene: Callable[[], None] | None = None,
) -> list[Path]:
    """Exactly :func:`womd_io.synthetic.write_synthetic_shards` (same shard names, same scenes
    ``generate_scenario(seed, config, index=i)``, same bytes), with ``on_scene()`` called after
    every scene so a progress bar can follow a stage that takes minutes."""
    from womd_io.codec import scenario_to_proto
    from womd_io.synthetic import generate_scenario
    from womd_io.synthetic.shards import shard_name, shard_scene_indices
    from womd_io.tfrecord import write_records

    if num_scenes < 0 or num_shards < 1 or seed < 0:
        raise ValueError(
            f"need num_scenes >= 0, num_shards >= 1, seed >= 0; got {num_scenes}, "
            f"{num_shards}, {seed}"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for shard in range(num_shards):

        def payloads(indices: range = shard_scene_indices(num_scenes, num_shards, shard)):
            for i in indices:
                scn = generate_scenario(seed, config, index=i)
                yield scenario_to_proto(scn).SerializeToString()
                if on_scene is not None:
                    on_scene()

        path = out_dir / shard_name(shard, num_shards)
        write_records(path, payloads())
        paths.append(path)
    return paths


def synthesise_split(
    out: Path,
    num_train: int,
    num_heldout: int,
    seed: int,
    preset: str = "womd",
    num_shards: int = 4,
    on_scene: Callable[[], None] | None = None,
) -> tuple[list[Path], list[Path]]:
    """TFRecord shards of a training set (``seed``) and a held-out set (``seed`` +
    :data:`HELDOUT_SEED_OFFSET`) under ``out/train`` and ``out/heldout``: the two sets share no
    map or agent. ``on_scene()`` is called after every generated scene."""
    from womd_io.synthetic import SynthConfig

    synth = SynthConfig.preset(preset)
    shards = max(1, min(num_shards, num_train))
    train = write_shards_with_progress(out / "train", num_train, shards, seed, synth, on_scene)
    held = write_shards_with_progress(
        out / "heldout", num_heldout, 1, seed + HELDOUT_SEED_OFFSET, synth, on_scene
    )
    return train, held


def convert_shards(shards: Sequence[Path], dst: Path, workers: int = 1) -> Path:
    """:func:`womd_io.convert` without its own progress bar; raises when a shard fails."""
    import womd_io

    result = womd_io.convert(list(shards), dst, workers=workers, progress=False)
    failed = [sh for sh in result.shards if sh.status == "failed"]
    if failed:
        raise RuntimeError(f"converting shards into {dst} failed: {failed[0].error}")
    return dst


def load_graphs(
    parquet: Path, cache_root: Path, config: GraphConfig, workers: int = 1
) -> list[SceneGraph]:
    """Build (or reuse) the graph cache of ``parquet`` for ``config`` and read every scene."""
    from scenegraph.cache import build_cache, open_cache

    cache = open_cache(build_cache(parquet, cache_root, config, workers=workers), config)
    return [cache[i] for i in range(len(cache))]


def _synthesise(cfg: DemoConfig, stages: _Stages) -> tuple[list[Path], list[Path]]:
    total = cfg.num_train + cfg.num_heldout
    stages.start("synthesise", total)
    done = [0]

    def tick() -> None:
        done[0] += 1
        stages.update("synthesise", completed=done[0], info=f"scene {done[0]}/{total}")

    shards = synthesise_split(
        cfg.out / "synthetic", cfg.num_train, cfg.num_heldout, cfg.seed, cfg.synth_preset,
        cfg.num_shards, tick,
    )  # fmt: skip
    stages.finish("synthesise", f"{cfg.num_train} train + {cfg.num_heldout} held-out scenes")
    return shards


def _convert(
    cfg: DemoConfig, stages: _Stages, shards: tuple[list[Path], list[Path]]
) -> tuple[Path, Path]:
    stages.start("convert", 2)
    dirs = []
    for k, (name, src) in enumerate(zip(("train", "heldout"), shards, strict=True)):
        dirs.append(convert_shards(src, cfg.out / "parquet" / name, cfg.workers))
        stages.update("convert", completed=k + 1)
    stages.finish("convert", f"Parquet in {cfg.out / 'parquet'}")
    return dirs[0], dirs[1]


def _graphs(
    cfg: DemoConfig, stages: _Stages, parquet: tuple[Path, Path]
) -> tuple[list[SceneGraph], list[SceneGraph]]:
    gcfg = cfg.graph_config()
    stages.start("graphs", 2)
    out: list[list[SceneGraph]] = []
    for k, (name, src) in enumerate(zip(("train", "heldout"), parquet, strict=True)):
        out.append(load_graphs(src, cfg.out / "graphs" / name, gcfg, cfg.workers))
        stages.update("graphs", completed=k + 1)
    stages.finish("graphs", f"{gcfg.describe()}; {len(out[0])} + {len(out[1])} scenes")
    return out[0], out[1]


def read_parquet_scenarios(path: Path) -> list[Scenario]:
    import womd_io

    return list(womd_io.read_scenarios(path))


def _read_tfrecord(path: Path) -> list[Scenario]:
    import womd_io

    return list(womd_io.read_tfrecord_scenarios(path))


def predict_all(model: torch.nn.Module, graphs: Sequence[SceneGraph], batch: int) -> Predictions:
    from sparmodel.predict import predict_graphs
    from sparmodel.predictions import Predictions

    return Predictions.concat([p for _, p in predict_graphs(model, graphs, batch_size=batch)])


def constant_velocity_predictions(scenarios: Sequence[Scenario]) -> Predictions:
    """Constant velocity for every ``tracks_to_predict`` object, as global :class:`Predictions`
    (one mode, score 1) for the pictures."""
    from sparmodel.baselines_cv import constant_velocity_scenario
    from sparmodel.predictions import STEPS_10HZ, Predictions

    parts = []
    for s in scenarios:
        ttp = np.asarray(s.tracks_to_predict, dtype=np.int64)
        if ttp.size == 0:
            continue
        parts.append(
            Predictions(
                scenario_id=(s.scenario_id,) * len(ttp),
                object_id=s.tracks.object_id[ttp],
                trajectories=constant_velocity_scenario(s),
                scores=np.ones((len(ttp), 1), np.float32),
                steps=STEPS_10HZ,
            )
        )
    if not parts:
        raise ValueError("no tracks_to_predict objects to predict")
    return Predictions.concat(parts)


def _real_scene(
    cfg: DemoConfig, model: torch.nn.Module, path: Path, report_dir: Path
) -> dict[str, Any]:
    """Predict and draw the real WOMD scene(s) of ``path``; metrics for information only."""
    from scenegraph.build import build_scene_graph

    from sparmodel.evaluate import evaluate_constant_velocity, evaluate_predictions

    scenarios = _read_tfrecord(path)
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


def run_demo(cfg: DemoConfig, console: Console | None = None, progress: bool = True) -> DemoResult:
    """Run every stage (see the module docstring); returns a :class:`DemoResult`."""
    import torch

    from sparmodel.checkpoint import save_checkpoint
    from sparmodel.evaluate import evaluate_constant_velocity, evaluate_predictions

    t_all = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    report_dir = cfg.out / "report"
    womd_path = find_womd_sample(cfg.womd) if (cfg.womd or cfg.search_womd) else None
    model_cfg = cfg.model_config()
    budget = cfg.budget()
    with _Stages(console, progress) as stages:
        shards = _synthesise(cfg, stages)
        parquet = _convert(cfg, stages, shards)
        train_graphs, held_graphs = _graphs(cfg, stages, parquet)

        stages.start("train", budget.seconds)

        def on_step(step: int, loss: float, lr: float, frac: float) -> None:
            stages.update(
                "train", completed=frac * budget.seconds,
                info=f"step {step}  loss {loss:.3f}  lr {lr:.1e}",
            )  # fmt: skip

        torch.manual_seed(cfg.seed)
        model, hist = train_for_budget(model_cfg, train_graphs, budget, held_graphs, on_step)
        ckpt = save_checkpoint(
            cfg.out / "model" / "model.pt", model, model_cfg, epoch=int(hist.epochs),
            global_step=len(hist.step), train_config={"demo": _jsonable(asdict(cfg)),
                                                      "budget": asdict(budget)},
            include_rng=False,
        )  # fmt: skip
        atomic_write_text(cfg.out / "model" / "history.json", json.dumps(hist.to_dict()))
        stages.finish(
            "train", f"{len(hist.step)} steps, {hist.epochs:.1f} epochs, "
            f"final loss {hist.loss[-1]:.3f}" if hist.loss else "no steps",
        )  # fmt: skip

        stages.start("evaluate", 3)
        held_scenarios = read_parquet_scenarios(parquet[1])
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
        info = _report_info(cfg, model_cfg, budget, hist, timings, womd_path, real, ckpt)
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


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


def _report_info(
    cfg: DemoConfig,
    model_cfg: ModelConfig,
    budget: BudgetConfig,
    hist: TrainHistory,
    timings: dict[str, float],
    womd_path: Path | None,
    real: dict[str, Any] | None,
    ckpt: Path,
) -> dict[str, Any]:
    import torch

    from sparmodel.model import SparSceneModel

    params = sum(p.numel() for p in SparSceneModel(model_cfg).parameters())
    info: dict[str, Any] = {
        "data": f"{cfg.num_train} training + {cfg.num_heldout} held-out synthetic scenes "
        f"(preset {cfg.synth_preset!r}, seeds {cfg.seed} / {cfg.seed + 1_000_003})",
        "graphs": cfg.graph_config().describe(),
        "model": f"preset {cfg.model_preset!r}, variant {model_cfg.variant}, {params:,} parameters"
        + (f", overrides {cfg.model_overrides}" if cfg.model_overrides else ""),
        "training": f"{len(hist.step)} steps of {budget.batch_scenes} scenes "
        f"({hist.epochs:.1f} epochs) in {cfg.minutes:g} min, AdamW lr {budget.lr:g} "
        f"cosine to {budget.min_lr:g}, torch CPU threads {torch.get_num_threads()}",
        "checkpoint": str(ckpt),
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
