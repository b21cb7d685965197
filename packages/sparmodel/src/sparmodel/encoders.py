"""Node and edge encoders (paper Sec. III.C "Agent and Lane Encoding", III.D "Edge Encoding").

Every input is already in the node's own frame (agents: origin and heading at the last valid
history state; lanes: first point and first-segment heading; edges: the receiver's frame), so
the encoders see no global coordinates and the model is invariant to rotating and translating the
scene. The node encoders take their inputs by the schema's field names (:mod:`scenegraph.schema`)
as keyword arguments; ``inputs`` lists them, and the model passes exactly those fields of
``batch.agents`` / ``batch.lanes``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from scenegraph.schema import RELATIONS, EdgeKind
from torch import nn

from sparmodel.config import ModelConfig

NUM_OBJECT_TYPES = 5  # WOMD ObjectType codes 0..4 (UNSET, VEHICLE, PEDESTRIAN, CYCLIST, OTHER)
NUM_LANE_TYPES = 4  # WOMD LaneCenter.LaneType 0..3
NUM_SIGNAL_STATES = 9  # WOMD TrafficSignalLaneState.State 0..8
NUM_EDGE_KINDS = len(EdgeKind)  # scenegraph.schema.EdgeKind 0..4
NUM_RELATIONS = len(RELATIONS)  # scenegraph.schema.RELATION_SPECS


def mlp(d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0) -> nn.Sequential:
    """``Linear -> LayerNorm -> ReLU -> (Dropout) -> Linear``."""
    layers: list[nn.Module] = [nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU()]
    if dropout:
        layers.append(nn.Dropout(dropout))
    layers.append(nn.Linear(d_hidden, d_out))
    return nn.Sequential(*layers)


class AgentEncoder(nn.Module):
    """GRU over the 11-step history fused with a type/size MLP.

    ``history`` ``[Na, 11, 7]`` (dx, dy, vx, vy, cos, sin, valid), ``static`` ``[Na, 3]``
    (length, width, height in m), ``object_type`` ``[Na]`` int64 -> ``[Na, hidden]``.
    """

    #: the agent fields read (keyword arguments of :meth:`forward`)
    inputs = ("history", "static", "object_type")
    inv_scale: torch.Tensor

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        h = config.hidden
        scale = torch.tensor(
            [config.position_scale] * 2 + [config.velocity_scale] * 2 + [1.0, 1.0, 1.0]
        )
        self.register_buffer("inv_scale", 1.0 / scale, persistent=False)
        self.input = nn.Linear(7, h)
        self.gru = nn.GRU(h, h, batch_first=True)
        self.type_embedding = nn.Embedding(NUM_OBJECT_TYPES, h)
        self.size = nn.Linear(3, h)
        self.fuse = mlp(2 * h, h, h, config.dropout)
        self.norm = nn.LayerNorm(h)

    def forward(
        self, *, history: torch.Tensor, static: torch.Tensor, object_type: torch.Tensor
    ) -> torch.Tensor:
        x = torch.relu(self.input(history * self.inv_scale))
        _, last = self.gru(x)  # [1, Na, h]
        attr = self.type_embedding(object_type.clamp(0, NUM_OBJECT_TYPES - 1)) + self.size(static)
        return self.norm(self.fuse(torch.cat([last[0], torch.relu(attr)], dim=-1)))


class LaneEncoder(nn.Module):
    """GRU over the 11 resampled centre-line points fused with a lane-attribute MLP.

    Per point the GRU sees the position and the step to the next point (zero for the last), both in
    the lane frame divided by ``lane_scale``. Attributes: lane type, traffic-signal state at the
    current step, speed limit (mph / ``speed_limit_scale``), stop sign, interpolating.
    """

    #: the lane fields read (keyword arguments of :meth:`forward`)
    inputs = (
        "points",
        "lane_type",
        "signal_state",
        "speed_limit_mph",
        "stop_sign",
        "interpolating",
    )

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        h = config.hidden
        self.inv_scale = 1.0 / config.lane_scale
        self.inv_speed = 1.0 / config.speed_limit_scale
        self.input = nn.Linear(4, h)
        self.gru = nn.GRU(h, h, batch_first=True)
        self.type_embedding = nn.Embedding(NUM_LANE_TYPES, h)
        self.signal_embedding = nn.Embedding(NUM_SIGNAL_STATES, h)
        self.scalars = nn.Linear(3, h)
        self.fuse = mlp(2 * h, h, h, config.dropout)
        self.norm = nn.LayerNorm(h)

    def forward(
        self,
        *,
        points: torch.Tensor,
        lane_type: torch.Tensor,
        signal_state: torch.Tensor,
        speed_limit_mph: torch.Tensor,
        stop_sign: torch.Tensor,
        interpolating: torch.Tensor,
    ) -> torch.Tensor:
        p = points * self.inv_scale
        step = torch.cat([p[:, 1:] - p[:, :-1], torch.zeros_like(p[:, :1])], dim=1)
        x = torch.relu(self.input(torch.cat([p, step], dim=-1)))
        _, last = self.gru(x)
        scalars = torch.stack(
            [speed_limit_mph * self.inv_speed, stop_sign.to(p.dtype), interpolating.to(p.dtype)],
            -1,
        )
        attr = (
            self.type_embedding(lane_type.clamp(0, NUM_LANE_TYPES - 1))
            + self.signal_embedding(signal_state.clamp(0, NUM_SIGNAL_STATES - 1))
            + self.scalars(scalars)
        )
        return self.norm(self.fuse(torch.cat([last[0], torch.relu(attr)], dim=-1)))


class EdgeEncoder(nn.Module):
    """``[dx / edge_scale, dy / edge_scale, cos, sin]`` concatenated with a type embedding
    (relation x edge kind, so agent-agent, agent-lane and lane-lane edges differ) -> MLP.

    ``attr`` ``[E, 4]``, ``relation`` int, ``kind`` ``[E]`` int64 -> ``[E, hidden]``.
    """

    inv_scale: torch.Tensor

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        h = config.hidden
        scale = torch.tensor([config.edge_scale, config.edge_scale, 1.0, 1.0])
        self.register_buffer("inv_scale", 1.0 / scale, persistent=False)
        self.type_embedding = nn.Embedding(NUM_RELATIONS * NUM_EDGE_KINDS, h)
        self.mlp = mlp(4 + h, h, h, config.dropout)
        self.norm = nn.LayerNorm(h)

    def forward(self, attr: torch.Tensor, relation: int, kind: torch.Tensor) -> torch.Tensor:
        code = relation * NUM_EDGE_KINDS + kind.clamp(0, NUM_EDGE_KINDS - 1)
        # first layer of the MLP on [geometry, type embedding], computed without materialising
        # the [E, 4 + h] concatenation: W [g; t] + b = W_g g + (W_t t + b), and W_t t + b is
        # evaluated once per type code (25 rows) and gathered, instead of once per edge; the
        # input scale is folded into W_g ([h, 4]) and the geometry term is accumulated into the
        # gathered rows in place (one [E, h] buffer)
        first = self.mlp[0]
        assert isinstance(first, nn.Linear)
        w_geo = first.weight[:, :4] * self.inv_scale  # [h, 4]
        table = F.linear(self.type_embedding.weight, first.weight[:, 4:], first.bias)  # [25, h]
        x = table.index_select(0, code)  # [E, h]
        if torch.is_autocast_enabled(x.device.type):
            x = torch.addmm(x, attr, w_geo.t())  # autocast casts the operands
        else:
            x = x.addmm_(attr, w_geo.t())  # index_select keeps nothing for backward
        norm, rest = self.mlp[1], self.mlp[3:]  # mlp = Linear, LayerNorm, ReLU, ...
        # ReLU in place on the LayerNorm output (layer_norm's backward does not read its output)
        return self.norm(rest(torch.relu_(norm(x))))

    def forward_concat(self, attr: torch.Tensor, relation: int, kind: torch.Tensor) -> torch.Tensor:
        """Reference implementation of :meth:`forward` (explicit concatenation)."""
        code = relation * NUM_EDGE_KINDS + kind.clamp(0, NUM_EDGE_KINDS - 1)
        x = torch.cat([attr * self.inv_scale, self.type_embedding(code)], dim=-1)
        return self.norm(self.mlp(x))
