"""Agent nodes: history features and future targets in each agent's own frame.

An agent is every track with at least one valid step in the history window, the
``H = history_steps`` steps ending at ``current_time_index`` (steps 0..10 in WOMD). Its frame
(the node pose) has its origin and heading at its *last valid history state* ``t0``.

Per history step ``t`` (``AGENT_HISTORY_FEATURES``):

* ``dx, dy``: ``d_t = R(-theta0) (p_t - p_{t-1})``; zero when step ``t`` or ``t - 1`` is
  invalid (also at the first step of the window, whose predecessor is not in the window);
* ``vx, vy``: the velocity ``R(-theta0) v_t``; zero when step ``t`` is invalid;
* ``cos, sin`` of ``theta_t - theta0``; ``(0, 0)`` when step ``t`` is invalid;
* ``valid``: 1.0 when step ``t`` is valid, else 0.0 (the displacement is defined where both
  ``valid[t]`` and ``valid[t - 1]`` are 1).

Static: length, width, height at ``t0`` (a non-finite size becomes 0; sizes are not
positions, so they do not make the scene unusable). Future: ``R(-theta0)(p_t - p0)`` for the
``future_steps`` steps after the current one with their validity (all invalid when the scenario
has no future, e.g. the WOMD test split). Flags: ``visible`` (valid at the current step),
``to_predict`` (listed in ``tracks_to_predict``), ``is_sdc``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from womd_io.scenario import Scenario

from scenegraph.graph import NodeSet
from scenegraph.scene_input import SceneInput
from scenegraph.schema import SCHEMA

F64 = npt.NDArray[np.float64]


def _window(a: npt.NDArray[np.generic], start: int, stop: int, fill: object) -> npt.NDArray:
    """Columns ``start..stop-1`` of ``a`` ``[N, T]``, padded with ``fill`` outside ``[0, T)``."""
    n, t = a.shape
    out = np.full((n, stop - start), fill, dtype=a.dtype)
    lo, hi = max(start, 0), min(stop, t)
    if hi > lo:
        out[:, lo - start : hi - start] = a[:, lo:hi]
    return out


def build_agents(
    scn: Scenario | SceneInput, history_steps: int = 11, future_steps: int = 80
) -> NodeSet:
    """Agent nodes of ``scn`` (fields: :data:`scenegraph.schema.AGENT_FIELDS`).

    Raises ``ValueError`` naming the scenario, track and field when a valid state holds NaN
    or inf, or when ``current_time_index`` is outside the tracks' steps.
    """
    tr = scn.tracks
    cur = int(scn.current_time_index)
    if tr.num_tracks and not (0 <= cur < tr.num_steps):
        raise ValueError(
            f"scenario {scn.scenario_id}: current_time_index {cur} outside [0, {tr.num_steps})"
        )
    h0 = cur - history_steps + 1
    valid_h = _window(tr.valid, h0, cur + 1, False)
    keep = np.flatnonzero(valid_h.any(axis=1))
    valid_h = valid_h[keep]
    n = keep.size

    def hist(a: npt.NDArray) -> F64:
        return _window(np.asarray(a, dtype=np.float64)[keep], h0, cur + 1, 0.0)

    x, y, th = hist(tr.center_x), hist(tr.center_y), hist(tr.heading)
    vx, vy = hist(tr.velocity_x), hist(tr.velocity_y)
    for name, arr in (("center_x", x), ("center_y", y), ("heading", th),
                      ("velocity_x", vx), ("velocity_y", vy)):  # fmt: skip
        bad = valid_h & ~np.isfinite(arr)
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise ValueError(
                f"scenario {scn.scenario_id}: track {int(tr.object_id[keep[i]])} has a "
                f"non-finite {name} at valid step {h0 + int(t)}"
            )
    # last valid history step of every agent
    t0 = history_steps - 1 - np.argmax(valid_h[:, ::-1], axis=1)
    rows = np.arange(n)
    x0, y0, th0 = x[rows, t0], y[rows, t0], th[rows, t0]
    c, s = np.cos(th0)[:, None], np.sin(th0)[:, None]

    def rot(dx: F64, dy: F64) -> tuple[F64, F64]:
        return c * dx + s * dy, -s * dx + c * dy

    pair = np.zeros_like(valid_h)
    pair[:, 1:] = valid_h[:, 1:] & valid_h[:, :-1]
    ddx, ddy = rot(np.diff(x, axis=1, prepend=0.0), np.diff(y, axis=1, prepend=0.0))
    rvx, rvy = rot(vx, vy)
    dth = th - th0[:, None]
    vh = valid_h
    with np.errstate(invalid="ignore"):
        feats = [
            np.where(pair, ddx, 0.0),
            np.where(pair, ddy, 0.0),
            np.where(vh, rvx, 0.0),
            np.where(vh, rvy, 0.0),
            np.where(vh, np.cos(dth), 0.0),
            np.where(vh, np.sin(dth), 0.0),
            vh.astype(np.float64),
        ]
    history = np.stack(
        feats,
        axis=-1,
    ).astype(np.float32)

    static = np.stack(
        [
            np.asarray(tr.length, np.float64)[keep, h0 + t0] if n else np.zeros(0),
            np.asarray(tr.width, np.float64)[keep, h0 + t0] if n else np.zeros(0),
            np.asarray(tr.height, np.float64)[keep, h0 + t0] if n else np.zeros(0),
        ],
        axis=-1,
    ).reshape(n, 3)
    static = np.nan_to_num(static, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)

    fv = _window(tr.valid[keep], cur + 1, cur + 1 + future_steps, False)
    fx = _window(np.asarray(tr.center_x, np.float64)[keep], cur + 1, cur + 1 + future_steps, 0.0)
    fy = _window(np.asarray(tr.center_y, np.float64)[keep], cur + 1, cur + 1 + future_steps, 0.0)
    fv &= np.isfinite(fx) & np.isfinite(fy)
    gx, gy = rot(fx - x0[:, None], fy - y0[:, None])
    future = np.stack([np.where(fv, gx, 0.0), np.where(fv, gy, 0.0)], axis=-1).astype(np.float32)

    visible = tr.valid[keep, cur].astype(bool) if tr.num_tracks else np.zeros(0, dtype=bool)
    ttp = np.asarray(scn.tracks_to_predict, dtype=np.int64)
    to_predict = np.isin(keep, ttp)
    is_sdc = keep == int(scn.sdc_track_index)
    pose = np.stack([x0, y0, th0], axis=-1).reshape(n, 3)
    return NodeSet(
        SCHEMA.agents,
        {
            "history": history.reshape(n, history_steps, 7),
            "static": static,
            "object_type": np.asarray(tr.object_type, np.int8)[keep],
            "pose": pose.astype(np.float64),
            "future": future.reshape(n, future_steps, 2),
            "future_valid": fv.reshape(n, future_steps),
            "visible": visible,
            "to_predict": to_predict,
            "is_sdc": is_sdc,
            "object_id": np.asarray(tr.object_id, np.int64)[keep],
            "track_index": keep.astype(np.int32),
        },
    )
