"""Interactions matter in the synthetic scenes (issue 2's acceptance statistics).

Over 500 seeded scenes (the ``small`` preset: same dynamics as ``womd`` on a smaller map):
at least 30 % of the to-predict vehicles end more than 5 m from the constant-velocity
extrapolation of their current state at 8 s, and at least 20 % have a leader ahead in their
lane (the agent ahead along the lanes they drive, within 80 m, from the simulation's ground
truth) that brakes harder than 1 m/s^2 at some step of the 8 s future.
"""

from __future__ import annotations

import numpy as np
from womd_io.scenario import ObjectType
from womd_io.synthetic import SynthConfig, generate_scene
from womd_io.synthetic.selection import constant_velocity_error

NUM_SCENES = 500
SEED = 20240


def test_interactions_shape_the_futures() -> None:
    cfg = SynthConfig.preset("small")
    far, braking, moving_far = [], [], []
    total = 0
    for i in range(NUM_SCENES):
        sc = generate_scene(SEED, cfg, index=i)
        s, truth = sc.scenario, sc.truth
        tr = s.tracks
        cur = s.current_time_index
        xy = tr.xy()
        vel = np.stack([tr.velocity_x, tr.velocity_y], axis=-1).astype(np.float64)
        err = constant_velocity_error(xy, vel, tr.valid, cur, 0.1)
        k = s.tracks_to_predict
        k = k[tr.object_type[k] == ObjectType.VEHICLE]
        ok = np.isfinite(err[k])  # valid now and at 8 s (all but rare fallback choices)
        total += k.size
        k = k[ok]
        far.extend((err[k] > 5.0).tolist())
        lead_acc = truth.leader_accel[k, cur + 1 :]
        braking.extend(np.any(lead_acc < -1.0, axis=1).tolist())  # NaN (no leader) is False
        # the same statistic over every moving vehicle, for reference (not selection-biased)
        mv = (truth.kind == 0) & np.isfinite(err) & (np.hypot(*(xy[:, -1] - xy[:, cur]).T) > 2.0)
        moving_far.extend((err[mv] > 5.0).tolist())
    n = len(far)
    assert n >= 0.99 * total
    assert n > 2000  # about 6 vehicles to predict per scene
    frac_far = float(np.mean(far))
    frac_brake = float(np.mean(braking))
    print(f"far {frac_far:.3f} brake {frac_brake:.3f} n {n} moving_far {np.mean(moving_far):.3f}")
    assert frac_far >= 0.30, frac_far
    assert frac_brake >= 0.20, frac_brake
    assert float(np.mean(moving_far)) >= 0.30
