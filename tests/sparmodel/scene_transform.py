"""Rigidly move a whole :class:`womd_io.scenario.Scenario` (rotation about the origin, then a
shift) for the symmetry test through the real scenegraph builder."""

from __future__ import annotations

import dataclasses

import numpy as np
from womd_io.scenario import Scenario


def transform_scenario(scn: Scenario, angle: float, shift: tuple[float, float]) -> Scenario:
    c, s = np.cos(angle), np.sin(angle)

    def xy(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return c * x - s * y + shift[0], s * x + c * y + shift[1]

    t = scn.tracks
    cx, cy = xy(t.center_x, t.center_y)
    vx = (c * t.velocity_x - s * t.velocity_y).astype(np.float32)
    vy = (s * t.velocity_x + c * t.velocity_y).astype(np.float32)
    heading = np.arctan2(np.sin(t.heading + angle), np.cos(t.heading + angle)).astype(np.float32)
    tracks = dataclasses.replace(
        t, center_x=cx, center_y=cy, velocity_x=vx, velocity_y=vy, heading=heading
    )
    feats = []
    for f in scn.map_features:
        p = f.points.copy()
        p[:, 0], p[:, 1] = xy(f.points[:, 0], f.points[:, 1])
        feats.append(dataclasses.replace(f, points=p))
    sig = scn.signal_states
    sp = sig.stop_point.copy()
    if len(sp):
        sp[:, 0], sp[:, 1] = xy(sig.stop_point[:, 0], sig.stop_point[:, 1])
    return dataclasses.replace(
        scn,
        tracks=tracks,
        map_features=tuple(feats),
        signal_states=dataclasses.replace(sig, stop_point=sp),
    )
