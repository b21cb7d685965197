"""Run a model over a graph cache: global predictions (Parquet) and the WOMD submission.

Needs no ground-truth futures (the WOMD test split has none): only agent history, map and the
``tracks_to_predict`` flags of the graphs are read. ``interactive`` submissions hold the joint
modes of each scene's two agents (:func:`sparmodel.interactive.joint_from_predictions`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from scenegraph.graph import SceneGraph

from sparmodel.predictions import Predictions, predictions_from_graph, softmax, write_predictions
from sparmodel.submission import SubmissionHeader, write_submission


def run_model(
    model: torch.nn.Module, graph: SceneGraph, device: torch.device | str | None = None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32] | None]:
    """``model(GraphBatch.from_graph(graph))`` without gradients -> agent-frame trajectories
    ``[Na, M, 80, 2]`` and mode probabilities ``[Na, M]`` (softmax of the logits) or None."""
    from sparmodel.batch import GraphBatch

    batch = GraphBatch.from_graph(graph, device=device)
    with torch.no_grad():
        out = model(batch)
    traj = out.trajectories.detach().to("cpu", torch.float64).numpy()
    scores = None if out.scores is None else softmax(out.scores.detach().float().cpu().numpy())
    return traj, scores


def iter_batches(graphs: Sequence[SceneGraph], batch_size: int) -> Iterator[SceneGraph]:
    """Consecutive groups of ``batch_size`` graphs, collated block-diagonally."""
    from scenegraph.collate import collate

    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    n = len(graphs)
    for start in range(0, n, batch_size):
        group = [graphs[i] for i in range(start, min(n, start + batch_size))]
        yield group[0] if len(group) == 1 else collate(group)


def predict_graphs(
    model: torch.nn.Module,
    graphs: Sequence[SceneGraph],
    batch_size: int = 8,
    device: torch.device | str | None = None,
    progress: Callable[[int], Any] | None = None,
) -> Iterator[tuple[SceneGraph, Predictions]]:
    """Yield each collated batch with the global predictions of its ``tracks_to_predict``
    agents. ``progress(n)`` is called with the number of scenes done in the batch."""
    model.eval()
    for g in iter_batches(graphs, batch_size):
        traj, scores = run_model(model, g, device)
        yield g, predictions_from_graph(g, traj, scores)
        if progress is not None:
            progress(g.num_scenes)


def predict_all(
    model: torch.nn.Module,
    graphs: Sequence[SceneGraph],
    batch_size: int = 8,
    device: torch.device | str | None = None,
) -> Predictions:
    """The global predictions of every ``tracks_to_predict`` agent of ``graphs``, in order."""
    return Predictions.concat([p for _, p in predict_graphs(model, graphs, batch_size, device)])


def required_from_graph(graph: SceneGraph) -> dict[str, list[int]]:
    """scenario id -> object ids of its ``tracks_to_predict`` agents (every scene is listed)."""
    out: dict[str, list[int]] = {s: [] for s in graph.scenario_ids}
    a = graph.agents
    for i in np.nonzero(a.to_predict)[0].tolist():
        out[graph.scenario_ids[int(graph.agent_scene[i])]].append(int(a.object_id[i]))
    return out


def required_from_scenarios(scenarios: Iterable[Any]) -> dict[str, list[int]]:
    """scenario id -> object ids of ``tracks_to_predict`` (from :class:`womd_io.Scenario`)."""
    return {
        s.scenario_id: [int(s.tracks.object_id[i]) for i in np.asarray(s.tracks_to_predict)]
        for s in scenarios
    }


@dataclass(frozen=True)
class PredictSummary:
    num_scenes: int
    num_objects: int
    num_modes: int
    predictions_path: Path | None
    submission_path: Path | None


def count_parameters(model: torch.nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def predict_cache(
    model: torch.nn.Module,
    graphs: Sequence[SceneGraph],
    out: str | Path | None,
    submission: str | Path | None = None,
    header: SubmissionHeader | None = None,
    required: Mapping[str, Sequence[int]] | None = None,
    batch_size: int = 8,
    device: torch.device | str | None = None,
    progress: Callable[[int], Any] | None = None,
    interactive: bool = False,
) -> PredictSummary:
    """Predict every scene of ``graphs`` (a ``GraphCache`` or a list of graphs); write the
    Parquet predictions to ``out`` and, when ``submission`` is given, the validated submission
    (``.tar.gz``: sharded upload archive; else one binary proto; ``required`` defaults to the
    graphs' own ``tracks_to_predict``; ``interactive``: joint predictions of the two agents)."""
    if submission is not None and header is None:
        raise ValueError("a submission needs a SubmissionHeader")
    parts: list[Predictions] = []
    req: dict[str, list[int]] = {}
    for g, p in predict_graphs(model, graphs, batch_size, device, progress):
        parts.append(p)
        req.update(required_from_graph(g))
    if not parts:
        raise ValueError("no scenes to predict")
    preds = Predictions.concat(parts)
    out_path = write_predictions(out, preds) if out is not None else None
    sub_path = None
    if submission is not None:
        assert header is not None
        need = required or req
        if interactive:
            from sparmodel.interactive import InteractionError, joint_from_predictions

            bad = [s for s, ids in need.items() if len(ids) != 2]
            if bad:
                raise InteractionError(
                    f"scenario {bad[0]}: {len(need[bad[0]])} tracks_to_predict; Interaction "
                    f"Prediction needs exactly 2 ({len(bad)} such scenarios)"
                )
            pairs = {s: (int(ids[0]), int(ids[1])) for s, ids in need.items()}
            sub_path = write_submission(
                submission, joint_from_predictions(preds, pairs), header, need
            )
        else:
            sub_path = write_submission(submission, preds, header, need)
    return PredictSummary(
        num_scenes=len(req),
        num_objects=preds.num_objects,
        num_modes=preds.num_modes,
        predictions_path=out_path,
        submission_path=sub_path,
    )
