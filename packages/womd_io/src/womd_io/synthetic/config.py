"""Configuration of the synthetic WOMD-schema scene generator.

Every range is a closed ``(low, high)`` interval that the generator samples uniformly per
scene (or per road, agent, ... where the field's docstring says so). Defaults (the ``womd``
preset) are calibrated so that scene sizes match the Waymo Open Motion Dataset: 91 steps at
10 Hz with the current step at index 10 (Ettinger et al., ICCV 2021, Sec. 3), about 60-260
tracks of which about 40-100 are valid at the current step, and 120-300 lanes sampled every
0.5 m. The SparScene paper's 80-scene evaluation batch holds 5,620 agents and 17,463 lanes,
i.e. about 70 agents with a valid history step and about 218 lanes per scene; the ``womd``
preset averages close to both (measured numbers are in ``docs/benchmarks.md``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

Range = tuple[float, float]
IntRange = tuple[int, int]


def _check_range(name: str, r: tuple[float, float], low: float | None = None) -> None:
    if len(r) != 2 or r[0] > r[1]:
        raise ValueError(f"SynthConfig.{name} must be a (low, high) pair with low <= high, got {r}")
    if low is not None and r[0] < low:
        raise ValueError(f"SynthConfig.{name} must be >= {low}, got {r}")


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of :func:`womd_io.synthetic.generate_scenario` (``womd`` preset defaults)."""

    # --- time (WOMD: 91 steps at 10 Hz, current index 10) ---
    num_steps: int = 91
    current_time_index: int = 10
    dt: float = 0.1
    burn_in_steps: int = 30  # simulated before the first recorded step so queues form
    sim_substeps: int = 2  # recorded steps per simulation step (0.2 s simulation steps)

    # --- road network: a grid of roads, intersections at the crossings ---
    grid_rows: IntRange = (1, 3)  # horizontal roads
    grid_cols: IntRange = (2, 3)  # vertical roads
    block_length: Range = (85.0, 150.0)  # distance between neighbouring intersections [m]
    stub_length: Range = (50.0, 110.0)  # road beyond the outermost intersections [m]
    stub_drop_probability: float = 0.25  # an outer leg is missing (T-junction)
    arterial_probability: float = 0.5  # per road: arterial (2-3 lanes/dir) or local (1-2)
    arterial_lanes: IntRange = (2, 3)
    local_lanes: IntRange = (1, 2)
    arterial_speed_mph: tuple[float, ...] = (30.0, 35.0, 40.0, 45.0)
    local_speed_mph: tuple[float, ...] = (20.0, 25.0, 30.0)
    lane_width: Range = (3.3, 3.8)
    lanes_per_scene: Range = (138.0, 300.0)  # target lane count per scene (mean ~218)
    piece_length: Range = (8.0, 80.0)  # allowed lengths of the pieces lanes are cut into [m]
    stop_sign_probability: float = 0.8  # local x local crossing: all-way stop, else signal
    warp_amplitude: Range = (0.0, 6.0)  # smooth bend of the whole map [m]
    warp_wavelength: Range = (250.0, 600.0)
    min_lanes: int = 120
    max_lanes: int = 300
    point_spacing: float = 0.5  # WOMD polylines are sampled about every 0.5 m

    # --- traffic signals (per intersection, 4 protected phases) ---
    green_time: Range = (10.0, 20.0)
    left_arrow_time: Range = (4.0, 7.0)
    yellow_time: float = 3.0
    all_red_time: float = 1.0

    # --- vehicles (IDM, Treiber et al. 2000) ---
    vehicle_density: Range = (46.0, 74.0)  # vehicles per km of lane at the start
    local_density_factor: float = 0.6  # local roads carry less traffic than arterials
    arrival_rate: Range = (0.03, 0.08)  # new vehicles per second per map-entry lane
    truck_fraction: float = 0.06
    desired_speed_factor: Range = (0.85, 1.15)  # times the speed limit, per vehicle
    max_accel: Range = (1.2, 2.2)  # IDM a [m/s^2]
    comfort_decel: Range = (1.5, 2.5)  # IDM b [m/s^2]
    time_headway: Range = (1.0, 1.8)  # IDM T [s]
    min_gap: Range = (1.5, 3.0)  # IDM s0 [m]
    speed_dip_rate: float = 0.05  # random slow-downs per vehicle per second
    speed_dip_factor: Range = (0.45, 0.8)  # desired speed during a slow-down, times normal
    speed_dip_duration: Range = (1.5, 3.5)  # [s]
    lane_change_rate: float = 0.04  # discretionary lane-change attempts per vehicle per second
    parked_per_km: Range = (18.0, 50.0)  # parked vehicles per km of local kerb

    # --- vulnerable road users ---
    pedestrians: IntRange = (6, 28)  # per scene
    pedestrian_speed: Range = (0.9, 1.6)
    standing_pedestrian_fraction: float = 0.3
    cyclists: IntRange = (1, 5)  # per scene
    cyclist_speed: Range = (3.5, 6.5)

    # --- sensing (validity) ---
    sensor_range: Range = (80.0, 110.0)  # around the SDC [m]
    occlusion: bool = True  # line-of-sight occlusion by vehicles
    dropout_probability: float = 0.15  # per track: one random gap of missing states
    dropout_length: IntRange = (2, 12)  # steps
    position_noise: float = 0.02  # [m] std of per-step detection noise
    heading_noise: float = 0.005  # [rad]

    # --- selection (WOMD tracks_to_predict) ---
    max_tracks_to_predict: int = 8
    global_offset: Range = (1000.0, 9000.0)  # |x|, |y| of the map origin [m]

    def __post_init__(self) -> None:
        if self.num_steps < 2:
            raise ValueError(f"SynthConfig.num_steps must be >= 2, got {self.num_steps}")
        if not 0 <= self.current_time_index < self.num_steps:
            raise ValueError(
                "SynthConfig.current_time_index must be in [0, num_steps), "
                f"got {self.current_time_index} for {self.num_steps} steps"
            )
        if self.dt <= 0:
            raise ValueError(f"SynthConfig.dt must be > 0, got {self.dt}")
        if self.sim_substeps < 1:
            raise ValueError(f"SynthConfig.sim_substeps must be >= 1, got {self.sim_substeps}")
        if self.burn_in_steps < 0:
            raise ValueError(f"SynthConfig.burn_in_steps must be >= 0, got {self.burn_in_steps}")
        for name in ("grid_rows", "grid_cols", "arterial_lanes", "local_lanes"):
            _check_range(name, getattr(self, name), low=1)
        for name in ("pedestrians", "cyclists", "dropout_length"):
            _check_range(name, getattr(self, name), low=0)
        for name in (
            "block_length", "stub_length", "lane_width", "piece_length", "warp_amplitude",
            "lanes_per_scene",
            "warp_wavelength", "green_time", "left_arrow_time", "vehicle_density",
            "arrival_rate", "desired_speed_factor", "max_accel", "comfort_decel",
            "time_headway", "min_gap", "parked_per_km", "speed_dip_factor", "speed_dip_duration", "pedestrian_speed", "cyclist_speed",
            "sensor_range", "global_offset",
        ):  # fmt: skip
            _check_range(name, getattr(self, name), low=0.0)
        if self.lane_width[0] <= 0 or self.piece_length[0] <= 2.0:
            raise ValueError("SynthConfig.lane_width must be > 0 and piece_length > 2 m")
        if self.block_length[0] < 60.0:
            raise ValueError(
                f"SynthConfig.block_length must be >= 60 m (room for two intersections), "
                f"got {self.block_length}"
            )
        if self.warp_wavelength[0] <= 0:
            raise ValueError("SynthConfig.warp_wavelength must be > 0")
        if self.min_lanes > self.max_lanes:
            raise ValueError(
                f"SynthConfig.min_lanes ({self.min_lanes}) > max_lanes ({self.max_lanes})"
            )
        if self.point_spacing <= 0:
            raise ValueError(f"SynthConfig.point_spacing must be > 0, got {self.point_spacing}")
        for name in (
            "stub_drop_probability", "arterial_probability", "stop_sign_probability",
            "truck_fraction", "standing_pedestrian_fraction", "dropout_probability",
        ):  # fmt: skip
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"SynthConfig.{name} must be a probability, got {p}")
        for name in ("local_density_factor", "speed_dip_rate", "lane_change_rate", "position_noise", "heading_noise"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"SynthConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.arterial_speed_mph or not self.local_speed_mph:
            raise ValueError("SynthConfig speed limit choices must not be empty")
        if self.max_tracks_to_predict < 0:
            raise ValueError("SynthConfig.max_tracks_to_predict must be >= 0")

    @property
    def total_steps(self) -> int:
        """Simulated steps: burn-in plus recorded steps."""
        return self.burn_in_steps + self.num_steps

    @staticmethod
    def preset(name: str) -> SynthConfig:
        """A named configuration: ``womd`` (the default, WOMD-sized scenes) or ``small``.

        ``small`` has the same dynamics on a smaller map with fewer agents (one road
        crossed by two or three, about 100 lanes, about 50 tracks): it is meant for tests.
        """
        try:
            return _PRESETS[name]
        except KeyError:
            raise ValueError(
                f"unknown SynthConfig preset {name!r}; choose one of {sorted(_PRESETS)}"
            ) from None

    @staticmethod
    def preset_names() -> tuple[str, ...]:
        return tuple(sorted(_PRESETS))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def config_hash(self) -> str:
        """A short stable hash of all fields (recorded next to generated shards)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


_PRESETS: dict[str, SynthConfig] = {
    "womd": SynthConfig(),
    "small": SynthConfig(
        grid_rows=(1, 1),
        grid_cols=(2, 3),
        block_length=(80.0, 120.0),
        stub_length=(45.0, 70.0),
        stub_drop_probability=0.0,
        lanes_per_scene=(70.0, 130.0),
        min_lanes=40,
        max_lanes=200,
        pedestrians=(4, 16),
        cyclists=(0, 3),
    ),
}
