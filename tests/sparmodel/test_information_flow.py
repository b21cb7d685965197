"""Information flow: an agent's prediction changes exactly along the paths its variant allows.

For every variant (``full``, ``AL+G12``, ``AL+G2``), both message functions (``linear``,
``mlp``: the target's own features enter the mlp message, which adds no path), a random-weight
and a briefly trained model, and every attention kernel (unblocked segments, small blocks of segments, small blocks
of CSR kernels), one input node (an agent's history and size, or a lane's points) is perturbed
and the change of every agent's six trajectories is compared with the reachability computed
from the graph's CSR relations:

* TiL: lane ``l`` <- agent ``j`` when ``A2L`` has the edge ``j -> l`` (one hop, since every TiL
  layer reads the same agent features);
* L2A: agent ``i`` <- lane ``l`` by an ``L2A`` edge, so <- agent ``j`` through TiL then L2A;
* A2A: ``a2a_layers`` hops of ``A2A`` (each layer reads the previous layer's agent features),
  composed with everything that reached the sources before;
* every node depends on its own input.

All perturbations of one check run in one forward pass: the scene is collated with one copy per
perturbed node (copy 0 unperturbed), and since scenes of a batch share no edges, copy ``k``
differs from copy 0 only where node ``k``'s perturbation reached. The model runs in float64.
An output that no path reaches may differ from copy 0 only by rounding: the same row of a
matrix product sits at another position of the batch, and BLAS may sum it in another order
(measured: at most 3.5e-16 of the output scale, i.e. one or two float64 ulps), so it must stay
below ``1e-13`` (about 500 ulps). A reached output must move by more than ``1e-9`` of the
scale: the perturbation is O(1) in input units, so a real path moves the output by 1e-4 .. 1
of the scale in these models, and the four orders between the two thresholds separate
"structurally zero" from "attenuated" with room on both sides.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from graph_factory import make_relation, random_graph
from scenegraph.collate import collate
from scenegraph.graph import SceneGraph
from sparmodel.batch import GraphBatch, map_tensors
from sparmodel.blocking import Blocking
from sparmodel.config import MESSAGE_FUNCTIONS, VARIANTS, ModelConfig
from sparmodel.model import SparSceneModel
from sparmodel.train import make_optimizer, train_step

KERNELS = {
    "segments": Blocking.preset("none"),
    "blocked-segments": Blocking(edges=5, rows=4, csr=False),
    "blocked-csr": Blocking(edges=5, rows=4, csr=True),
}
REACHED = 1e-9  # relative change that counts as "reached" (see the module docstring)
UNREACHED = 1e-13  # relative change allowed without a path: float64 rounding only


def _scene() -> SceneGraph:
    """A sparse random scene: few edges per node, so reachable sets are proper subsets."""
    return random_graph(
        7, num_agents=10, num_lanes=14, lanes_per_agent=1, l2a_per_agent=2, a2a_per_agent=1
    )


def _adjacency(g: SceneGraph, name: str, num_src: int) -> np.ndarray:
    """``[N_dst, N_src]`` bool: ``M[i, j]`` when relation ``name`` has the edge ``j -> i``."""
    rel = g.relations[name]
    m = np.zeros((rel.num_dst, num_src), dtype=np.int64)
    m[rel.targets(), rel.indices] = 1
    return m


def allowed_reach(g: SceneGraph, cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(from_agent [Na, Na], from_lane [Na, Nl])`` bool: which inputs may reach each agent's
    output under ``cfg``'s variant and layer counts."""
    na, nl = g.agents.num_nodes, g.lanes.num_nodes
    lane_from_agent = np.zeros((nl, na), np.int64)
    lane_from_lane = np.eye(nl, dtype=np.int64)
    if cfg.use_til:
        lane_from_agent = _adjacency(g, "A2L", na)
    agent_from_agent = np.eye(na, dtype=np.int64)
    agent_from_lane = np.zeros((na, nl), np.int64)
    if cfg.use_l2a:
        l2a = _adjacency(g, "L2A", nl)
        agent_from_agent = agent_from_agent + l2a @ lane_from_agent
        agent_from_lane = l2a @ lane_from_lane
    if cfg.use_a2a:
        a2a = _adjacency(g, "A2A", na)
        for _ in range(cfg.a2a_layers):
            agent_from_agent = agent_from_agent + a2a @ agent_from_agent
            agent_from_lane = agent_from_lane + a2a @ agent_from_lane
    return agent_from_agent > 0, agent_from_lane > 0


def _perturbed(g: SceneGraph, kind: str, seed: int) -> SceneGraph:
    """Copy 0 = ``g``; copy ``k + 1`` = ``g`` with node ``k`` of ``kind`` perturbed."""
    rng = np.random.default_rng(seed)
    n = g.agents.num_nodes if kind == "agent" else g.lanes.num_nodes
    copies = [g]
    for k in range(n):
        if kind == "agent":
            hist = g.agents.history.copy()
            valid = hist[k, :, 6:7]
            hist[k, :, :4] += (rng.normal(0.0, 1.0, (hist.shape[1], 4)) * valid).astype(np.float32)
            static = g.agents.static.copy()
            static[k] += rng.uniform(0.2, 0.5, 3).astype(np.float32)
            part = dataclasses.replace(g, agents=g.agents.replace(history=hist, static=static))
        else:
            pts = g.lanes.points.copy()
            pts[k] += rng.normal(0.0, 1.0, pts.shape[1:]).astype(np.float32)
            part = dataclasses.replace(g, lanes=g.lanes.replace(points=pts))
        copies.append(dataclasses.replace(part, scenario_ids=(f"{g.scenario_ids[0]}-{k}",)))
    return collate(copies)


def _float64(b: GraphBatch) -> GraphBatch:
    """Every float tensor of ``b`` as float64."""

    def cast(x: torch.Tensor) -> torch.Tensor:
        return x.double() if x.is_floating_point() else x

    return map_tensors(cast, b)


def observed_reach(model: SparSceneModel, g: SceneGraph, kind: str, blocking: Blocking):
    """``[N_kind, Na]`` relative change of every agent's output per perturbed node, and the
    same scene's output without any perturbation (copy 0) for the scale."""
    batch = _float64(GraphBatch.from_graph(_perturbed(g, kind, seed=11)))
    model.blocking = blocking
    with torch.no_grad():
        traj = model(batch).trajectories
    na = g.agents.num_nodes
    traj = traj.view(-1, na, *traj.shape[1:])  # [1 + N_kind, Na, M, F, 2]
    ref = traj[0]
    scale = float(ref.abs().max())
    change = (traj[1:] - ref).abs().flatten(2).amax(-1) / scale  # [N_kind, Na]
    return change.numpy(), scale


def _model(
    variant: str, trained: bool, g: SceneGraph, message: str = "linear", **fields: bool
) -> SparSceneModel:
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", variant=variant, future_steps=12, message=message, **fields)
    model = SparSceneModel(cfg)
    if trained:
        batch = GraphBatch.from_graph(collate([g, random_graph(4, num_agents=8, num_lanes=9)]))
        opt = make_optimizer(model, lr=1e-2)
        for _ in range(4):
            a = batch.agents
            short = a.replace(future=a.future[:, :12], future_valid=a.future_valid[:, :12])
            train_step(model, dataclasses.replace(batch, agents=short), opt)
    model.eval()
    return model.double()


def _check(change: np.ndarray, allowed: np.ndarray, what: str) -> None:
    leaked = np.argwhere(~allowed & (change > UNREACHED))
    missed = np.argwhere(allowed & (change <= REACHED))
    assert leaked.size == 0, (
        f"{what}: outputs moved without a path (node, agent): {leaked.tolist()}"
    )
    assert missed.size == 0, f"{what}: a path did not reach (node, agent): {missed.tolist()}"


@pytest.fixture(scope="module")
def scene() -> SceneGraph:
    return _scene()


def test_scene_has_proper_reachable_subsets(scene):
    # the check means something only if every variant reaches a proper, differing subset
    sets = {}
    for v in VARIANTS:
        fa, fl = allowed_reach(scene, ModelConfig.preset("tiny", variant=v))
        assert 0 < (fa & ~np.eye(len(fa), dtype=bool)).sum() < fa.size - len(fa) or v == "AL+G2"
        assert 0 < fl.sum() < fl.size
        sets[v] = (fa.sum(), fl.sum())
    assert sets["AL+G2"][0] < sets["AL+G12"][0] < sets["full"][0]
    assert (~scene.agents.visible).any()  # invisible agents reach lanes only through A2L


@pytest.mark.parametrize("message", MESSAGE_FUNCTIONS)
@pytest.mark.parametrize("trained", [False, True], ids=["random", "trained"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_outputs_change_exactly_along_allowed_paths(scene, variant, trained, message):
    model = _model(variant, trained, scene, message)
    from_agent, from_lane = allowed_reach(scene, model.config)
    for name, blocking in KERNELS.items():
        ca, scale = observed_reach(model, scene, "agent", blocking)
        assert scale > 0.1
        _check(ca, from_agent.T, f"{variant} {message} {name} agent->agent")
        cl, _ = observed_reach(model, scene, "lane", blocking)
        _check(cl, from_lane.T, f"{variant} {message} {name} lane->agent")


@pytest.mark.parametrize("trained", [False, True], ids=["random", "trained"])
def test_a2a_closed_init_still_carries_every_path(scene, trained):
    # a closed A2A gate (sigmoid(-3)) attenuates A2A messages, it must not cut them
    model = _model("full", trained, scene, a2a_closed_init=True)
    from_agent, from_lane = allowed_reach(scene, model.config)
    for name, blocking in KERNELS.items():
        ca, _ = observed_reach(model, scene, "agent", blocking)
        _check(ca, from_agent.T, f"closed {name} agent->agent")
        cl, _ = observed_reach(model, scene, "lane", blocking)
        _check(cl, from_lane.T, f"closed {name} lane->agent")


@pytest.mark.parametrize("message", MESSAGE_FUNCTIONS)
def test_check_catches_a_reversed_a2a_direction(scene, message):
    # the same scene with every A2A edge reversed (i -> j instead of j -> i): the reach
    # computed from the correct graph must now disagree with what the model shows
    a2a = scene.relations["A2A"]
    ei = a2a.edge_index()
    vis = scene.agents.visible
    keep = vis[ei[1]] & vis[ei[0]]
    rev = make_relation(
        "agent", "agent", ei[1][keep], ei[0][keep], scene.agents.num_nodes,
        scene.agents.pose, scene.agents.pose,
    )  # fmt: skip
    wrong = dataclasses.replace(scene, relations={**scene.relations, "A2A": rev})
    model = _model("full", False, scene, message)
    from_agent, _ = allowed_reach(scene, model.config)
    ca, _ = observed_reach(model, wrong, "agent", KERNELS["segments"])
    with pytest.raises(AssertionError, match="without a path|did not reach"):
        _check(ca, from_agent.T, "reversed")


@pytest.mark.parametrize("family", ["queue", "yield", "crosswalk", "occluded_leader"])
def test_probe_key_agents_reach_the_ego_along_the_intended_paths(family):
    """In the built graphs of the interaction probes, the agent the ego must react to reaches
    the ego's output under ``full`` and ``AL+G12`` (TiL, and A2A unless it is occluded) and
    never under ``AL+G2``: the probes test the stages, not the graph's reach."""
    from scenegraph.build import build_scene_graph
    from womd_io.synthetic import ProbeConfig, generate_probe

    cfg = ProbeConfig.preset(family)
    for i in range(6):
        p = generate_probe(5, cfg, i)
        g = build_scene_graph(p.scenario)
        track = g.agents.track_index
        ego = int(np.flatnonzero(track == p.ego)[0])
        key = int(np.flatnonzero(track == p.key_agent)[0])
        reach = {
            v: allowed_reach(g, ModelConfig.preset("tiny", variant=v))[0][ego, key]
            for v in VARIANTS
        }
        assert reach == {"full": True, "AL+G12": True, "AL+G2": False}, (i, reach)
        a2a = g.relations["A2A"]
        direct = key in a2a.indices[a2a.indptr[ego] : a2a.indptr[ego + 1]]
        assert direct == (family != "occluded_leader"), i
