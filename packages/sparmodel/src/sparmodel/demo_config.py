"""Configuration of ``sparmodel demo`` (no heavy imports, so ``sparmodel --help`` can read the
defaults without loading numpy, torch or matplotlib). Its training is a
:class:`sparmodel.config.TrainConfig` (:meth:`DemoConfig.train_config`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from scenegraph.config import GraphConfig

    from sparmodel.config import ModelConfig, TrainConfig

#: ModelConfig fields the demo changes from the ``cpu-small`` preset (see DemoConfig)
DEFAULT_MODEL_OVERRIDES: dict[str, Any] = {}


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class DemoConfig:
    """Everything ``sparmodel demo`` takes.

    ``scenes`` synthetic scenes in all, of which ``heldout_fraction`` (at least
    ``min_heldout``) are generated with another seed and used only for evaluation;
    ``minutes`` of training; ``womd`` the real WOMD sample (None: look in the default places,
    ``False``-like empty path disables); ``pictures`` held-out scenes drawn; ``val_scenes``
    the first held-out scenes validated on after every epoch (the training curve; 0: none);
    ``max_steps`` ends training earlier (tests); ``threads`` sets ``torch.set_num_threads``
    (None: :func:`auto_threads`).
    """

    out: Path = Path("demo_out")
    minutes: float = 3.0
    scenes: int = 250
    heldout_fraction: float = 0.2
    min_heldout: int = 8
    seed: int = 0
    womd: Path | None = None
    search_womd: bool = True
    synth_preset: str = "womd"
    num_shards: int = 4
    radius: float = 30.0
    strategy: str = "OFF"
    model_preset: str = "cpu-small"
    variant: str = "full"
    model_overrides: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_MODEL_OVERRIDES))
    batch_scenes: int = 8
    lr: float = 1e-3
    pictures: int = 4
    workers: int = 1
    max_steps: int | None = None
    threads: int | None = None
    val_scenes: int = 32

    def __post_init__(self) -> None:
        if not self.minutes > 0:
            raise ValueError(f"--minutes must be > 0, got {self.minutes}")
        if self.scenes < 2:
            raise ValueError(f"--scenes must be >= 2 (training and held-out), got {self.scenes}")
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {self.heldout_fraction}")
        if self.num_shards < 1:
            raise ValueError(f"num_shards must be >= 1, got {self.num_shards}")
        if self.pictures < 0:
            raise ValueError(f"pictures must be >= 0, got {self.pictures}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.batch_scenes < 1:
            raise ValueError(f"batch_scenes must be >= 1, got {self.batch_scenes}")
        if self.val_scenes < 0:
            raise ValueError(f"val_scenes must be >= 0, got {self.val_scenes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        from womd_io.synthetic import SynthConfig

        SynthConfig.preset(self.synth_preset)  # raises naming the known presets
        self.model_config()  # raises for an unknown preset, variant or override
        self.graph_config()  # raises for a bad radius or strategy
        object.__setattr__(self, "out", Path(self.out))
        if self.womd is not None:
            object.__setattr__(self, "womd", Path(self.womd))

    @property
    def num_heldout(self) -> int:
        n = max(self.min_heldout, int(round(self.scenes * self.heldout_fraction)))
        return min(n, self.scenes - 1)

    @property
    def num_train(self) -> int:
        return self.scenes - self.num_heldout

    def graph_config(self) -> GraphConfig:
        from scenegraph.config import GraphConfig

        return GraphConfig.preset("paper", radius=self.radius, strategy=self.strategy)

    def model_config(self) -> ModelConfig:
        from sparmodel.config import ModelConfig

        return ModelConfig.preset(
            self.model_preset, variant=self.variant, **dict(self.model_overrides)
        )

    def train_config(self, run_dir: Path, train_cache: Path) -> TrainConfig:
        """The training of the demo: :meth:`TrainConfig.cpu_budget` for ``minutes`` (or
        ``max_steps``) into ``run_dir``, with TensorBoard scalars in ``run_dir/tensorboard``;
        ``train_cache`` is the cache the in-memory training graphs come from, so
        ``run_dir/run.toml`` repeats the run with ``sparmodel train``."""
        from sparmodel.config import TrainConfig

        return TrainConfig.cpu_budget(
            str(train_cache), str(run_dir), preset=self.model_preset, variant=self.variant,
            model_overrides=dict(self.model_overrides), time_budget_s=60.0 * self.minutes,
            max_steps=self.max_steps, batch_scenes=self.batch_scenes, lr=self.lr,
            seed=self.seed, logger="tensorboard",
        )  # fmt: skip


def auto_threads() -> int:
    """torch CPU threads for training: all cores on an idle machine, 1 when others are busy.

    Measured on the 2-core development machine while other jobs kept its load average near 6:
    one thread ran a step of 8 WOMD-sized scenes in about 0.45 s, two threads in 2 to 29 s
    (intra-op threads spin-wait for a preempted sibling), so a loaded machine gets one.
    """
    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    return 1 if load >= 0.5 or cores == 1 else cores
