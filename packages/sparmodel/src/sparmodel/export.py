"""Export a trained model for others: safetensors + JSON config, and ONNX.

``sparmodel export CKPT --out DIR [--onnx DIR/model.onnx]`` writes

``model.safetensors``  the weights (``safetensors``: no pickle, no code)
``config.json``        ``{"format": "sparscene-pretrained", "format_version": 1,
                       "model_config": {...every ModelConfig field...}, "source": {...}}``
``model.onnx``         (with ``--onnx``) the forward pass on flat tensors (:data:`ONNX_INPUTS`)

and :func:`load_pretrained` (``sparmodel.export.load_pretrained(DIR)``) rebuilds the model in
eval mode in one call, without the training code, checkpoints or optimizer state.

ONNX: the model's attention uses ``torch.segment_reduce`` and (on CPUs) sparse CSR kernels,
which have no ONNX operator. The exported graph runs the same formulas with ONNX-supported ops
(:class:`ScatterAttention`: the per-target maximum by ``scatter_reduce(amax)`` =
``ScatterElements(reduction="max")``, opset 18, and the sums by ``scatter_add``), with one
cache block, and routes agents to the three type decoders by ``where`` instead of index lists
(every decoder runs on every agent; rows are independent, so the routed rows are the same).
Inputs are the tensors of a :class:`sparmodel.batch.GraphBatch` (:func:`onnx_inputs`),
dynamic in the number of agents, lanes and edges; outputs ``trajectories`` ``[Na, M, 80, 2]``
(agent frame, metres) and, with the mode-score head, ``scores`` ``[Na, M]`` (logits).
``tests/sparmodel/test_export.py`` checks onnxruntime against torch to 1e-4 on a real WOMD
scene and on synthetic ones.
"""

from __future__ import annotations

import copy
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scenegraph.schema import SCHEMA
from torch import nn

from sparmodel.attention import GatedGraphAttention
from sparmodel.batch import DECODER_NAMES, DECODER_OF_TYPE, EdgeSet, GraphBatch, TensorSet
from sparmodel.blocking import Blocking
from sparmodel.config import ModelConfig
from sparmodel.encoders import AgentEncoder, LaneEncoder
from sparmodel.model import SparSceneModel

PRETRAINED_FORMAT = "sparscene-pretrained"
PRETRAINED_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
ONNX_OPSET = 18
#: the node fields the encoders read, as ``<node set>.<field>`` (``agent.history``, ...)
NODE_INPUTS = tuple(f"agent.{n}" for n in AgentEncoder.inputs) + tuple(
    f"lane.{n}" for n in LaneEncoder.inputs
)
EDGE_FIELDS = ("edge_index", "ptr", "kind", "attr")
RELATIONS = ("A2L", "L2A", "A2A")
#: the ONNX model's inputs, in order (GraphBatch fields; edges as ``<relation>.<field>``)
ONNX_INPUTS = NODE_INPUTS + tuple(f"{r}.{f}" for r in RELATIONS for f in EDGE_FIELDS)


class ExportError(ValueError):
    """A checkpoint or folder that cannot be exported or loaded (one line: file and reason)."""


class ScatterAttention(GatedGraphAttention):
    """:class:`GatedGraphAttention` whose segment softmax and sums use scatter ops (ONNX)."""

    def _attend_segments(
        self, q: torch.Tensor, ekv: torch.Tensor, dst: torch.Tensor, ptr: torch.Tensor
    ) -> torch.Tensor:
        nd, e = q.shape[0], ekv.shape[0]
        h, hh, dd = self.hidden, self.heads, self.head_dim
        kj, vj = ekv[:, :h], ekv[:, h:]
        logits = (q.index_select(0, dst) * kj).view(e, hh, dd).sum(-1)  # [E, H]
        if logits.dtype in (torch.float16, torch.bfloat16):
            logits = logits.float()
        by_head = dst.unsqueeze(1).expand(e, hh)
        # the per-target maximum only shifts the logits; -inf where no edge arrives (unused)
        mx = logits.new_full((nd, hh), float("-inf"))
        mx = mx.scatter_reduce(0, by_head, logits, "amax", include_self=True)
        ex = (logits - mx.index_select(0, dst)).exp()
        den = logits.new_zeros(nd, hh).scatter_add(0, by_head, ex)
        msg = (vj.view(e, hh, dd) * ex.to(vj.dtype).unsqueeze(-1)).reshape(e, h)
        agg = msg.new_zeros(nd, h).scatter_add(0, dst.unsqueeze(1).expand(e, h), msg)
        return (agg.view(nd, hh, dd) / den.clamp_min(1e-30).unsqueeze(-1)).reshape(nd, h)


class OnnxSparScene(nn.Module):
    """The forward pass on flat tensors (:data:`ONNX_INPUTS`) with ONNX-supported ops only;
    numerically the model's own forward (a copy; the original is not changed)."""

    def __init__(self, model: SparSceneModel) -> None:
        super().__init__()
        inner = copy.deepcopy(model).eval()
        inner.blocking = Blocking.preset("none")
        for module in inner.modules():
            if type(module) is GatedGraphAttention:
                module.__class__ = ScatterAttention
        self.model = inner

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        named = dict(zip(NODE_INPUTS, inputs[: len(NODE_INPUTS)], strict=True))
        by_set: dict[str, dict[str, torch.Tensor]] = {"agent": {}, "lane": {}}
        for key, t in named.items():
            node_set, field = key.split(".")
            by_set[node_set][field] = t
        rest = inputs[len(NODE_INPUTS) :]
        edges = {
            r: EdgeSet(spec=SCHEMA.edges, tensors={"kind": rest[4 * i + 2], "attr": rest[4 * i + 3]},
                       edge_index=rest[4 * i], ptr=rest[4 * i + 1])
            for i, r in enumerate(RELATIONS)
        }  # fmt: skip
        agents = by_set["agent"]
        batch = GraphBatch(
            agents=TensorSet(SCHEMA.agents, agents), lanes=TensorSet(SCHEMA.lanes, by_set["lane"]),
            edges=edges, agent_scene=torch.zeros_like(agents["object_type"]),
            lane_scene=torch.zeros_like(by_set["lane"]["lane_type"]), scenario_ids=(),
        )  # fmt: skip
        features = self.model.encode(batch)
        route = self.model.decoder_of_type[agents["object_type"].clamp(0, len(DECODER_OF_TYPE) - 1)]
        traj: torch.Tensor | None = None
        scores: torch.Tensor | None = None
        for d, name in enumerate(DECODER_NAMES):
            t, s = self.model.decoders[name](features)
            mine = route == d
            traj = t if traj is None else torch.where(mine.view(-1, 1, 1, 1), t, traj)
            if s is not None:
                scores = s if scores is None else torch.where(mine.view(-1, 1), s, scores)
        assert traj is not None
        return (traj,) if scores is None else (traj, scores)


def onnx_inputs(batch: GraphBatch) -> dict[str, np.ndarray]:
    """The ONNX model's inputs of a batch (CPU numpy arrays, by :data:`ONNX_INPUTS` name)."""
    sets = {"agent": batch.agents, "lane": batch.lanes}
    tensors = [sets[key.split(".")[0]][key.split(".")[1]] for key in NODE_INPUTS]
    for r in RELATIONS:
        tensors += [getattr(batch.edges[r], f) for f in EDGE_FIELDS]
    return {n: t.detach().cpu().numpy() for n, t in zip(ONNX_INPUTS, tensors, strict=True)}


def _dynamic_axes(mode_scores: bool) -> dict[str, dict[int, str]]:
    axes: dict[str, dict[int, str]] = {
        n: {0: "agents" if n.startswith("agent.") else "lanes"} for n in NODE_INPUTS
    }
    for r in RELATIONS:
        low = r.lower()
        axes[f"{r}.edge_index"] = {1: f"{low}_edges"}
        axes[f"{r}.ptr"] = {0: f"{low}_targets_plus_1"}
        axes[f"{r}.kind"] = {0: f"{low}_edges"}
        axes[f"{r}.attr"] = {0: f"{low}_edges"}
    axes["trajectories"] = {0: "agents"}
    if mode_scores:
        axes["scores"] = {0: "agents"}
    return axes


def export_onnx(model: SparSceneModel, example: GraphBatch, path: str | Path) -> Path:
    """Trace :class:`OnnxSparScene` on ``example`` (a CPU batch with edges in every relation)
    and write ``path`` (opset :data:`ONNX_OPSET`) atomically."""
    from womd_io.atomic import atomic_path

    wrapper = OnnxSparScene(model.cpu()).eval()
    args = tuple(torch.from_numpy(a) for a in onnx_inputs(example.to("cpu")).values())
    outputs = ["trajectories", "scores"] if model.config.mode_scores else ["trajectories"]
    path = Path(path)
    with atomic_path(path, suffix=".onnx") as tmp, warnings.catch_warnings():
        # the TorchScript exporter: one file, dynamic axes, no extra dependency; it warns that
        # a newer (torch.export) exporter exists and that sizes are traced
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, args, str(tmp), input_names=list(ONNX_INPUTS), output_names=outputs,
            dynamic_axes=_dynamic_axes(model.config.mode_scores), opset_version=ONNX_OPSET,
            dynamo=False, do_constant_folding=True,
        )  # fmt: skip
    return path


def synthetic_example(seed: int = 0) -> GraphBatch:
    """A WOMD-sized synthetic scene through the real builder (the ONNX tracing example)."""
    from scenegraph.build import build_scene_graph
    from scenegraph.config import GraphConfig
    from womd_io.synthetic import SynthConfig, generate_scenario

    scenario = generate_scenario(seed, SynthConfig.preset("small"))
    return GraphBatch.from_graph(build_scene_graph(scenario, GraphConfig.preset("paper")))


@dataclass(frozen=True)
class ExportResult:
    weights: Path
    config: Path
    onnx: Path | None


def _model_from_checkpoint(path: Path) -> tuple[SparSceneModel, ModelConfig, dict[str, Any]]:
    from womd_io.errors import IntegrityError

    from sparmodel.checkpoint import load_checkpoint

    try:
        ckpt = load_checkpoint(path)
        config = ModelConfig.from_json(ckpt["config"])
    except IntegrityError:
        raise  # a damaged checkpoint keeps its exit code 4
    except (FileNotFoundError, ValueError, TypeError) as exc:
        raise ExportError(str(exc).splitlines()[0]) from None
    model = SparSceneModel(config)
    _load_weights(model, ckpt["model"], f"checkpoint {path}")
    return model.eval(), config, ckpt


def _load_weights(model: nn.Module, state: dict[str, torch.Tensor], what: str) -> None:
    """``load_state_dict`` with one line naming the keys when the weights are another
    version's."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or extra or shapes:
        parts = [
            f"{label} {', '.join(keys[:4])}{' ...' if len(keys) > 4 else ''}"
            for label, keys in (("missing", missing), ("unexpected", extra), ("shape of", shapes))
            if keys
        ]
        raise ExportError(f"{what}: weights of another model version (" + "; ".join(parts) + ")")
    model.load_state_dict(state)


def export_pretrained(
    checkpoint: str | Path, out_dir: str | Path, onnx_path: str | Path | None = None
) -> ExportResult:
    """Write ``model.safetensors`` + ``config.json`` (and the ONNX model) from a checkpoint."""
    from safetensors.torch import save_file
    from womd_io.atomic import atomic_path, atomic_write_text

    checkpoint, out = Path(checkpoint), Path(out_dir)
    model, config, ckpt = _model_from_checkpoint(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_FILE
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(weights, suffix=".safetensors") as tmp:
        save_file(state, str(tmp), metadata={"format": "pt", "model": "SparSceneModel"})
    meta = {
        "format": PRETRAINED_FORMAT,
        "format_version": PRETRAINED_VERSION,
        "model_class": "sparmodel.model.SparSceneModel",
        "model_config": config.to_dict(),
        "source": {
            "checkpoint": checkpoint.name,
            "epoch": ckpt.get("epoch"),
            "global_step": ckpt.get("global_step"),
            "git_revision": ckpt.get("git_revision"),
            "metrics": json.loads(ckpt["metrics"]) if ckpt.get("metrics") else None,
        },
        "onnx": {"inputs": list(ONNX_INPUTS), "opset": ONNX_OPSET},
    }
    cfg_path = atomic_write_text(out / CONFIG_FILE, json.dumps(meta, indent=2) + "\n")
    onnx_out = export_onnx(model, synthetic_example(), onnx_path) if onnx_path else None
    return ExportResult(weights=weights, config=cfg_path, onnx=onnx_out)


def load_pretrained(folder: str | Path, device: str | torch.device = "cpu") -> SparSceneModel:
    """The model of an exported folder in eval mode: ``load_pretrained("DIR")``."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg_path, weights = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    for p in (cfg_path, weights):
        if not p.is_file():
            raise ExportError(f"{folder}: no {p.name} (not a sparmodel export folder)")
    try:
        meta = json.loads(cfg_path.read_text())
    except (ValueError, OSError) as exc:
        raise ExportError(f"{cfg_path}: not JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != PRETRAINED_FORMAT:
        raise ExportError(f"{cfg_path}: not a {PRETRAINED_FORMAT} config")
    if meta.get("format_version") != PRETRAINED_VERSION:
        raise ExportError(
            f"{cfg_path}: format_version {meta.get('format_version')} is another version's "
            f"(this sparmodel reads {PRETRAINED_VERSION})"
        )
    try:
        config = ModelConfig.from_dict(meta["model_config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ExportError(f"{cfg_path}: model_config: {exc}") from None
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as exc:
        raise ExportError(f"{weights}: unreadable ({exc})") from None
    model = SparSceneModel(config)
    _load_weights(model, state, str(weights))
    return model.to(device).eval()


def onnx_session(path: str | Path, threads: int | None = None) -> Any:
    """An onnxruntime CPU session of an exported model (its shape-inference notes silenced)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    if threads:
        opts.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def run_onnx(session: Any, batch: GraphBatch) -> list[np.ndarray]:
    """``session.run`` on a batch: ``[trajectories]`` or ``[trajectories, scores]``. Inputs
    that the model does not read (a relation of a dropped stage) are left out."""
    names = {i.name for i in session.get_inputs()}
    feeds = {k: v for k, v in onnx_inputs(batch).items() if k in names}
    return list(session.run(None, feeds))
