"""Synthetic scenes in the WOMD ``Scenario`` schema.

``generate_scenario(seed, config)`` builds one scene: a bent grid of multi-lane roads with
signalised and all-way-stop intersections, crosswalks, road lines and edges; vehicles and
cyclists that follow lanes with the Intelligent Driver Model, stop at red lights and stop
lines, yield to pedestrians on crosswalks, change lanes and choose turns from the lane
topology; pedestrians; range-limited, occluded sensing from the SDC; ``tracks_to_predict``
chosen as WOMD does. ``generate_probe`` builds interaction probes (``probes.py``):
scenes whose to-predict agent's future follows from other agents, not its own history. ``write_synthetic_shards`` writes many scenes as TFRecord shards of
serialized ``Scenario`` protos. The model of the world is described in ``docs/synthetic.md``.
"""

from .config import SynthConfig
from .probes import (
    ProbeConfig,
    ProbeFamily,
    ProbeScene,
    generate_probe,
    points_along,
    probe_ego_path,
    probe_oracle,
)
from .scene import AgentKind, SceneTruth, SyntheticScene, generate_scenario, generate_scene
from .shards import write_synthetic_shards, write_synthetic_split

__all__ = [
    "ProbeConfig",
    "ProbeFamily",
    "ProbeScene",
    "generate_probe",
    "points_along",
    "probe_ego_path",
    "probe_oracle",
    "AgentKind",
    "SceneTruth",
    "SynthConfig",
    "SyntheticScene",
    "generate_scenario",
    "generate_scene",
    "write_synthetic_shards",
    "write_synthetic_split",
]
