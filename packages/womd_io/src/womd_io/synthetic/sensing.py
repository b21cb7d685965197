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
        # only states in range can be hidden: work on those (t, agent) pairs
        tt, aa = np.nonzero(visible)
        r_a = rng_dist[tt, aa]  # [M]
        ang_a = np.arctan2(rel[tt, aa, 1], rel[tt, aa, 0])
        no = near[tt]  # [M, k]
        ro = r_o[tt]
        rado = rad_o[tt]
        ang_o = np.arctan2(rel[tt[:, None], no, 1], rel[tt[:, None], no, 0])
        half_o = np.arcsin(np.minimum(rado / np.maximum(ro, 1e-3), 1.0))  # [M, k]
        rad_a = radius[aa]
        half_a = np.arcsin(np.minimum(rad_a / np.maximum(r_a, 1e-3), 1.0))  # [M]
        dphi = np.abs((ang_a[:, None] - ang_o + np.pi) % (2 * np.pi) - np.pi)
        behind = r_a[:, None] > ro + rado + rad_a[:, None] + 0.5  # False for inf (no occluder)
        h_o = height[no]
        h_block = np.where(
            h_o >= SENSOR_HEIGHT, np.inf, SENSOR_HEIGHT - (SENSOR_HEIGHT - h_o) * r_a[:, None] / ro
        )
        tall = h_block > 0.6 * height[aa][:, None]
        hidden = behind & tall & (dphi + half_a[:, None] < half_o) & (no != aa[:, None])
        visible[tt[hidden.any(axis=1)], aa[hidden.any(axis=1)]] = False
    valid = visible.T.copy()  # [N, T]
    # random missed detections
    drop: B = np.asarray(rng.random(n) < cfg.dropout_probability)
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
