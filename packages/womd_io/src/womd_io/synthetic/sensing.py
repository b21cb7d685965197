"""What the self-driving car perceives: validity masks with range limits and occlusion gaps.

A state is valid when the agent exists (is on the map), lies within ``sensor_range`` of the
SDC and is not hidden behind a vehicle. Occlusion is line of sight from the SDC: each of the
``OCCLUDERS`` vehicles nearest the SDC at a step hides an agent farther away when the agent's whole
angular extent falls inside the occluder's (extents from discs of radius
``0.35 (length + width)``) and the occluder, seen from a sensor ``SENSOR_HEIGHT`` m above the
ground, covers more than 60 % of the agent's height: a roof-mounted lidar sees over a car
at a far target, but not over a truck or at a short target right behind a car.
A fraction ``dropout_probability`` of the tracks also loses one random run of
``dropout_length`` steps (missed detections), and gaps of a single step between valid states
are closed, as a tracker coasting through one missed frame would. The SDC is valid whenever
it exists.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .config import SynthConfig

F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

OCCLUDERS = 12
SENSOR_HEIGHT = 2.3


def validity(
    xy: F64,
    exists: B,
    radius: F64,
    height: F64,
    is_vehicle: B,
    sdc: int,
    rng: np.random.Generator,
    cfg: SynthConfig,
) -> B:
    """``[N, T]`` validity of ``N`` agents over the ``T`` recorded steps.

    ``xy`` ``[T, N, 2]`` positions (any value where ``exists`` ``[T, N]`` is False),
    ``radius`` / ``height`` ``[N]`` the agents' occluding/visible radius and height, ``is_vehicle`` ``[N]`` which
    agents can occlude, ``sdc`` the index of the observer.
    """
    steps, n = exists.shape
    sensor = rng.uniform(*cfg.sensor_range)
    rel = xy - xy[:, sdc : sdc + 1, :]  # [T, N, 2]
    rel = np.where(exists[..., None], rel, 1e6)
    rng_dist = np.hypot(rel[..., 0], rel[..., 1])  # [T, N]
    visible = exists & (rng_dist <= sensor)
    if cfg.occlusion and n > 2:
        occ_ok = is_vehicle[None, :] & exists
        occ_ok[:, sdc] = False
        dist_occ = np.where(occ_ok, rng_dist, np.inf)
        k = min(OCCLUDERS, n - 1)
        near = np.argpartition(dist_occ, k - 1, axis=1)[:, :k]  # [T, k]
        r_o = np.take_along_axis(dist_occ, near, axis=1)  # [T, k]
        rad_o = radius[near]
        ang = np.arctan2(rel[..., 1], rel[..., 0])  # [T, N]
        ang_o = np.take_along_axis(ang, near, axis=1)
        half_o = np.arcsin(np.clip(rad_o / np.maximum(r_o, 1e-3), 0.0, 1.0))  # [T, k]
        half_a = np.arcsin(np.clip(radius[None, :] / np.maximum(rng_dist, 1e-3), 0.0, 1.0))
        dphi = np.abs((ang[:, :, None] - ang_o[:, None, :] + np.pi) % (2 * np.pi) - np.pi)
        behind = rng_dist[:, :, None] > (r_o + rad_o)[:, None, :] + radius[None, :, None] + 0.5
        h_o = height[near][:, None, :]
        ratio = rng_dist[:, :, None] / np.maximum(r_o, 1e-3)[:, None, :]
        h_block = np.where(
            h_o >= SENSOR_HEIGHT, np.inf, SENSOR_HEIGHT - (SENSOR_HEIGHT - h_o) * ratio
        )
        tall = h_block > 0.6 * height[None, :, None]
        hidden = behind & tall & (dphi + half_a[:, :, None] < half_o[:, None, :])
        hidden &= np.isfinite(r_o)[:, None, :]
        hidden &= near[:, None, :] != np.arange(n)[None, :, None]
        visible &= ~hidden.any(axis=2)
    valid = visible.T.copy()  # [N, T]
    # random missed detections
    drop = rng.random(n) < cfg.dropout_probability
    lo, hi = cfg.dropout_length
    length = rng.integers(lo, hi + 1, size=n)
    start = rng.integers(0, max(steps - 1, 1), size=n)
    t = np.arange(steps)[None, :]
    gap = drop[:, None] & (t >= start[:, None]) & (t < (start + length)[:, None])
    valid &= ~gap
    # close single-step gaps
    ex = exists.T
    fill = ~valid[:, 1:-1] & valid[:, :-2] & valid[:, 2:] & ex[:, 1:-1]
    valid[:, 1:-1] |= fill
    valid[sdc] = ex[sdc]
    return valid
