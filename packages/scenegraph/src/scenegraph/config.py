"""Graph-construction configuration: one frozen dataclass, named presets and a stable hash.

The hash names the graph cache (``scenegraph.cache``): two builds share a cache only when every
field below is equal. Presets follow the paper (``sparscene.tex``, Sec. "Lane-Topology Guided Scene
Encoding": the hybrid expansion ``O -> F -> F``; A2L by a distance threshold, "e.g., 10 meters" in
Sec. "Sparse and Symmetric Scenario Graph Initialization"; the paper's experiments use 30 m).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

#: letters a strategy string may contain: O = omnidirectional hop, F = forward hop
STRATEGY_LETTERS = frozenset("OF")
#: spellings of the empty strategy (no expansion), accepted by every command and by GraphConfig
EMPTY_STRATEGY = ("", "-", '""', "''", "NONE")


def normalize_strategy(text: str) -> str:
    """Upper-case ``text`` and map every spelling of "no expansion" (``''``, ``-``, ``none``) to ``""``."""
    s = text.strip().upper()
    return "" if s in EMPTY_STRATEGY else s


@dataclass(frozen=True)
class GraphConfig:
    """How one scene becomes a graph.

    * ``radius`` (m, > 0): A2L edge when the agent is within this distance of any original
      point of the lane (inclusive).
    * ``strategy``: hops of the lane-topology expansion, read left to right, over ``{O, F}``;
      ``""`` means no expansion (agents hear only their own lanes); ``-`` and ``none`` are
      accepted for it and stored as ``""``.
    * ``max_lane_length`` (m, > 0, or ``None``): cut longer lanes into equal pieces no longer
      than this; ``None`` keeps one node per WOMD lane (the paper's choice).
    * ``lane_points``: points per lane node after arc-length resampling (``T_h + 1 = 11``).
    * ``history_steps``: agent history length ending at the current step (``T_h + 1 = 11``).
    * ``future_steps``: future targets after the current step (``T_f = 80``).
    * ``a2a_max_senders`` (``None`` or >= 1): keep only each agent's this many nearest A2A
      senders (by the edge's ``|dx, dy|``, the distance now; ties to the lower agent index).
      ``None`` (the paper's graph) keeps every agent the lane reach gives. A busy scene makes
      A2A nearly complete (every visible agent hears about 44 of 46 in the synthetic ``small``
      scenes); the cap keeps the nearest (its effect on the model: docs/results.md, fifth round).
    """

    radius: float = 30.0
    strategy: str = "OFF"
    max_lane_length: float | None = None
    lane_points: int = 11
    history_steps: int = 11
    future_steps: int = 80
    a2a_max_senders: int | None = None

    def __post_init__(self) -> None:
        radius = float(self.radius)
        if not math.isfinite(radius) or radius <= 0:
            raise ValueError(f"GraphConfig.radius must be a finite number > 0, got {self.radius!r}")
        object.__setattr__(self, "radius", radius)
        if not isinstance(self.strategy, str):
            raise TypeError(f"GraphConfig.strategy must be a string, got {self.strategy!r}")
        strategy = normalize_strategy(self.strategy)
        bad = sorted(set(strategy) - STRATEGY_LETTERS)
        if bad:
            raise ValueError(
                f"GraphConfig.strategy {self.strategy!r} has letters {bad}; use only O "
                "(omnidirectional) and F (forward), e.g. 'OFF', or - for no expansion"
            )
        object.__setattr__(self, "strategy", strategy)
        if self.max_lane_length is not None:
            m = float(self.max_lane_length)
            if not math.isfinite(m) or m <= 0:
                raise ValueError(
                    f"GraphConfig.max_lane_length must be > 0 or None, got {self.max_lane_length!r}"
                )
            object.__setattr__(self, "max_lane_length", m)
        for name in ("lane_points", "history_steps", "future_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v:
                raise TypeError(f"GraphConfig.{name} must be an integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.lane_points < 2:
            raise ValueError(f"GraphConfig.lane_points must be >= 2, got {self.lane_points}")
        if self.history_steps < 1:
            raise ValueError(f"GraphConfig.history_steps must be >= 1, got {self.history_steps}")
        if self.future_steps < 0:
            raise ValueError(f"GraphConfig.future_steps must be >= 0, got {self.future_steps}")
        k = self.a2a_max_senders
        if k is not None:
            if not isinstance(k, int) or isinstance(k, bool) or k < 1:
                raise ValueError(
                    f"GraphConfig.a2a_max_senders must be an integer >= 1 or None, got {k!r}"
                )

    # ------------------------------------------------------------------ presets
    @staticmethod
    def preset(name: str, **overrides: Any) -> GraphConfig:
        """``"paper"`` (radius 30 m, ``OFF``, lanes not cut) or ``"ablation"`` (radius 10 m,
        ``OFF``); keyword ``overrides`` replace fields (``None`` values are ignored)."""
        try:
            base = PRESETS[name]
        except KeyError:
            raise ValueError(
                f"unknown GraphConfig preset {name!r}; choose one of {sorted(PRESETS)}"
            ) from None
        kept = {k: v for k, v in overrides.items() if v is not None}
        unknown = sorted(set(kept) - {f.name for f in fields(GraphConfig)})
        if unknown:
            raise ValueError(f"unknown GraphConfig fields {unknown}")
        return replace(base, **kept)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """The fields; ``a2a_max_senders`` only when set, so a config (and a cache's manifest
        and hash) without the cap reads as it did before the field existed."""
        d = asdict(self)
        if d["a2a_max_senders"] is None:
            del d["a2a_max_senders"]
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> GraphConfig:
        names = {f.name for f in fields(GraphConfig)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown GraphConfig fields {unknown}")
        return GraphConfig(**d)

    def canonical_json(self) -> str:
        """Sorted keys, no whitespace, floats as Python ``repr`` (round-trips exactly)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def config_hash(self) -> str:
        """SHA-256 hex digest of :meth:`canonical_json` (stable across runs and machines)."""
        return hashlib.sha256(self.canonical_json().encode("utf-8")).hexdigest()

    def describe(self) -> str:
        cut = "no cut" if self.max_lane_length is None else f"cut {self.max_lane_length:g} m"
        cap = "" if self.a2a_max_senders is None else f", A2A {self.a2a_max_senders} nearest"
        return f"radius {self.radius:g} m, strategy {self.strategy!r}, {cut}{cap}"


PRESETS: dict[str, GraphConfig] = {
    "paper": GraphConfig(radius=30.0, strategy="OFF", max_lane_length=None),
    "ablation": GraphConfig(radius=10.0, strategy="OFF", max_lane_length=None),
}
