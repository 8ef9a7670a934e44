"""The static constants of the highway kinematics model: :class:`ModelConfig`.

Read by the road-level model (:mod:`envs.highway.kinematics`, which re-exports it) and by the
per-vehicle rules it applies (:mod:`envs.highway.vehicles`); it lives below both so that each
imports it without importing the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ModelConfig:
    """Static constants of the model (highway-env 1.12 values; hashable, so usable as a jit static)."""

    dt: float = 0.1                 # physics frame [s] = 1 / simulation_frequency
    frames: int = 1                 # physics frames per control step = sim_freq // policy_freq
    lanes_count: int = 4
    lane_width: float = 4.0
    road_length: float = 10000.0
    speed_limit: float = 30.0
    length: float = 5.0             # Vehicle.LENGTH
    width: float = 2.0              # Vehicle.WIDTH
    max_speed: float = 40.0
    min_speed: float = -40.0
    acceleration_range: tuple = (-5.0, 5.0)
    steering_range: tuple = (-math.pi / 4, math.pi / 4)
    # IDMVehicle / ControlledVehicle
    idm_acc_max: float = 6.0
    idm_comfort_acc_max: float = 3.0
    idm_comfort_acc_min: float = -5.0
    idm_distance_wanted: float = 10.0   # 5 m + LENGTH
    idm_time_wanted: float = 1.5
    max_steering_angle: float = math.pi / 3
    kp_lateral: float = 1.0 / 0.6
    kp_heading: float = 1.0 / 0.2
    # HighwayEnv reward
    collision_reward: float = -1.0
    right_lane_reward: float = 0.1
    high_speed_reward: float = 0.4
    reward_speed_range: tuple = (20.0, 30.0)
    normalize_reward: bool = True
    offroad_terminal: bool = True

    @classmethod
    def from_env_config(cls, cfg: dict) -> "ModelConfig":
        sim, pol = int(cfg["simulation_frequency"]), int(cfg["policy_frequency"])
        if sim % pol:
            raise ValueError(f"simulation_frequency: must be a multiple of policy_frequency, got {sim} and {pol}")
        return cls(
            dt=1.0 / sim, frames=sim // pol, lanes_count=int(cfg.get("lanes_count", 4)),
            collision_reward=float(cfg.get("collision_reward", -1.0)),
            right_lane_reward=float(cfg.get("right_lane_reward", 0.1)),
            high_speed_reward=float(cfg.get("high_speed_reward", 0.4)),
            reward_speed_range=tuple(float(v) for v in cfg.get("reward_speed_range", (20.0, 30.0))),
            normalize_reward=bool(cfg.get("normalize_reward", True)),
            offroad_terminal=bool(cfg.get("offroad_terminal", True)),
        )
