"""Hand-made scenarios and graphs for the metrics / prediction / submission tests (helper E)."""

from __future__ import annotations

import numpy as np
import torch
from scenegraph.graph import RELATIONS, NodeSet, Relation, SceneGraph
from scenegraph.schema import SCHEMA
from womd_io.scenario import Scenario, SignalStates, Tracks

T = 91
CUR = 10
DT = 0.1


def straight_states(x0: float, y0: float, heading: float, speed: float, t: int = T) -> np.ndarray:
    """``[t, 6]`` states (x, y, heading, vx, vy, valid) moving straight at ``speed``; position at
    the current step 10 is ``(x0, y0)``."""
    time = (np.arange(t) - CUR) * DT
    c, s = np.cos(heading), np.sin(heading)
    out = np.zeros((t, 6))
    out[:, 0] = x0 + c * speed * time
    out[:, 1] = y0 + s * speed * time
    out[:, 2] = heading
    out[:, 3] = c * speed
    out[:, 4] = s * speed
    out[:, 5] = 1.0
    return out


def make_scenario(
    scenario_id: str,
    states: np.ndarray,
    object_type: list[int],
    object_id: list[int],
    to_predict: list[int],
    size: tuple[float, float] = (4.0, 2.0),
) -> Scenario:
    """Scenario with tracks from ``states`` ``[N, T, 6]`` and no map."""
    n, t = states.shape[:2]
    f32 = np.float32
    tracks = Tracks(
        object_id=np.asarray(object_id, np.int64),
        object_type=np.asarray(object_type, np.int8),
        center_x=states[..., 0].astype(np.float64),
        center_y=states[..., 1].astype(np.float64),
        center_z=np.zeros((n, t)),
        length=np.full((n, t), size[0], f32),
        width=np.full((n, t), size[1], f32),
        height=np.full((n, t), 1.5, f32),
        heading=states[..., 2].astype(f32),
        velocity_x=states[..., 3].astype(f32),
        velocity_y=states[..., 4].astype(f32),
        valid=states[..., 5] > 0.5,
    )
    return Scenario(
        scenario_id=scenario_id,
        timestamps_seconds=np.arange(t) * DT,
        current_time_index=CUR,
        sdc_track_index=0,
        tracks=tracks,
        map_features=(),
        signal_states=SignalStates.empty(),
        num_dynamic_map_states=0,
        tracks_to_predict=np.asarray(to_predict, np.int32),
        tracks_to_predict_difficulty=np.zeros(len(to_predict), np.int8),
    )


def graph_from_scenario(scn: Scenario) -> SceneGraph:
    """A map-less SceneGraph of every track valid at the current step, following the DESIGN's
    agent-frame conventions (origin and heading at the current state; no lanes, empty relations)."""
    tr = scn.tracks
    idx = np.nonzero(tr.valid[:, CUR])[0]
    na = idx.size
    pose = np.stack([tr.center_x[idx, CUR], tr.center_y[idx, CUR], tr.heading[idx, CUR]], -1)
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]

    def to_frame(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.stack([c * x + s * y, -s * x + c * y], -1)

    hx = tr.center_x[idx, : CUR + 1] - pose[:, :1]
    hy = tr.center_y[idx, : CUR + 1] - pose[:, 1:2]
    hist = np.zeros((na, CUR + 1, 7), np.float32)
    p = to_frame(hx, hy)
    hist[:, 1:, 0:2] = np.diff(p, axis=1)
    hist[:, :, 2:4] = to_frame(tr.velocity_x[idx, : CUR + 1], tr.velocity_y[idx, : CUR + 1])
    hist[:, :, 4] = 1.0
    hist[:, :, 6] = tr.valid[idx, : CUR + 1]
    fx = tr.center_x[idx, CUR + 1 :] - pose[:, :1]
    fy = tr.center_y[idx, CUR + 1 :] - pose[:, 1:2]
    agents = NodeSet.of(
        SCHEMA.agents,
        history=hist,
        static=np.stack([tr.length[idx, CUR], tr.width[idx, CUR], tr.height[idx, CUR]], -1),
        object_type=tr.object_type[idx],
        pose=pose.astype(np.float64),
        future=to_frame(fx, fy).astype(np.float32),
        future_valid=tr.valid[idx, CUR + 1 :],
        visible=np.ones(na, bool),
        to_predict=np.isin(idx, scn.tracks_to_predict),
        is_sdc=idx == scn.sdc_track_index,
        object_id=tr.object_id[idx],
        track_index=idx.astype(np.int32),
    )
    lanes = NodeSet.of(
        SCHEMA.lanes,
        points=np.zeros((0, 11, 2), np.float32),
        pose=np.zeros((0, 3)),
        lane_type=np.zeros(0, np.int8),
        speed_limit_mph=np.zeros(0, np.float32),
        interpolating=np.zeros(0, bool),
        signal_state=np.zeros(0, np.int8),
        stop_sign=np.zeros(0, bool),
        feature_id=np.zeros(0, np.int64),
        piece=np.zeros(0, np.int32),
        length=np.zeros(0, np.float32),
    )
    sizes = {"agent": na, "lane": 0}
    rel = {
        name: Relation(
            src=src,
            dst=dst,
            indptr=np.zeros(sizes[dst] + 1, np.int64),
            indices=np.zeros(0, np.int64),
            kind=np.zeros(0, np.int8),
            attr=np.zeros((0, 4), np.float32),
        )
        for name, (src, dst) in RELATIONS.items()
    }
    return SceneGraph(
        scenario_ids=(scn.scenario_id,),
        agents=agents,
        lanes=lanes,
        relations=rel,
        agent_scene=np.zeros(na, np.int32),
        lane_scene=np.zeros(0, np.int32),
    )


def straight_scenarios(num: int = 3) -> list[Scenario]:
    """``num`` scenarios, each with a vehicle, a pedestrian and a cyclist moving straight
    (tracks_to_predict: all three) plus one parked vehicle that is not predicted."""
    out = []
    for i in range(num):
        st = np.stack(
            [
                straight_states(1000.0 + i, 2000.0, 0.3 + 0.1 * i, 12.0),
                straight_states(1030.0, 2040.0, -1.0, 1.2),
                straight_states(970.0, 1960.0, 2.0, 5.0),
                straight_states(900.0, 1900.0, 0.0, 0.0),
            ]
        )
        out.append(
            make_scenario(
                f"scn{i:03d}", st, [1, 2, 3, 1], [100 + i, 200 + i, 300 + i, 9], [0, 1, 2]
            )
        )
    return out


class ConstantVelocityModule(torch.nn.Module):
    """Stand-in with the model's call signature: ``model(GraphBatch) -> ModelOutput``."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, batch):
        from sparmodel.model import ModelOutput

        v = batch.agents.history[:, -1, 2:4]  # [Na, 2] agent frame
        t = torch.arange(1, 81, dtype=torch.float32) * 0.1
        traj = (v[:, None, :] * t[None, :, None])[:, None].repeat(1, 6, 1, 1) + self.w
        logits = torch.tensor([2.0, 0, 0, 0, 0, 0]).repeat(v.shape[0], 1)
        return ModelOutput(trajectories=traj, scores=logits)
