"""The model under benchmark: a checkpoint, or a preset with seeded random weights.

Latency and memory do not depend on the weights' values, so ``--preset paper`` (seeded
initialisation) measures the same network a trained checkpoint would. The model file handed to
the memory probe is ``{"config": ModelConfig JSON, "state_dict": tensors}`` written with
:func:`torch.save` and read back with ``weights_only=True``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from womd_io.atomic import atomic_path

from sparmodel.config import ModelConfig
from sparmodel.model import SparSceneModel


@dataclass(frozen=True)
class ModelSpec:
    """Where the benchmarked model comes from: ``ckpt`` path or ``preset`` name (+ ``seed``)."""

    preset: str = "paper"
    ckpt: str | None = None
    seed: int = 0

    def describe(self) -> str:
        return (
            f"checkpoint {self.ckpt}" if self.ckpt else f"preset {self.preset!r} (seed {self.seed})"
        )


def build_model(
    spec: ModelSpec, device: torch.device | str = "cpu"
) -> tuple[SparSceneModel, ModelConfig]:
    """The model in eval mode on ``device``, and its config."""
    if spec.ckpt:
        from sparmodel.checkpoint import load_model  # the checkpoint module of helper M

        model, config = load_model(spec.ckpt, map_location="cpu")
    else:
        config = ModelConfig.preset(spec.preset)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(spec.seed)
            model = SparSceneModel(config)
    model.eval()
    return model.to(device), config  # type: ignore[return-value]


def num_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def save_model_file(model: SparSceneModel, config: ModelConfig, path: str | Path) -> Path:
    """Write config + weights for :func:`load_model_file` (atomic)."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        torch.save({"config": config.to_json(), "state_dict": state}, tmp)
    return Path(path)


def load_model_file(path: str | Path, device: torch.device | str = "cpu") -> SparSceneModel:
    """Read a model file from :func:`save_model_file` (``weights_only=True``), in eval mode."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or "config" not in blob or "state_dict" not in blob:
        raise ValueError(f"{path}: not a benchmark model file (needs 'config' and 'state_dict')")
    model = SparSceneModel(ModelConfig.from_json(blob["config"]))
    model.load_state_dict(blob["state_dict"])
    model.eval()
    return model.to(device)  # type: ignore[return-value]


#: ``--dtype`` names -> autocast dtype (``None``: the model's own fp32)
DTYPES: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16}


def make_forward(model: SparSceneModel, batch: object, dtype: str = "fp32"):  # noqa: ANN201
    """A zero-argument callable running one forward pass of ``model`` on ``batch``.

    ``fp32``: ``model(batch)``. ``bf16``: the encoder and message passing under
    :func:`torch.autocast` (bfloat16) and the decoders in fp32 on the float32-cast features, so
    the trajectories are produced in fp32 (issue 6: reduced precision only with the decoder
    output kept in fp32).
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    amp = DTYPES[dtype]
    if amp is None:
        return lambda: model(batch)
    dev_type = next(model.parameters()).device.type

    def fwd():  # noqa: ANN202
        with torch.autocast(device_type=dev_type, dtype=amp):
            feats = model.encode(batch)  # type: ignore[arg-type]
        return model.decode(feats.float(), batch.agents.object_type)  # type: ignore[attr-defined]

    return fwd
