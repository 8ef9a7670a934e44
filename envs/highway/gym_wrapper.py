"""A ``gymnasium.Env`` view of the highway task (:class:`envs.highway.adapter.HighwayAdapter`).

Registered as ``mqvae/Highway-v0`` when :mod:`envs.highway` is imported (and gymnasium and
highway-env are installed). Observation ``{"img": uint8 [64, 64, 3], "vec": float32 [2]}`` (the
ego velocity), action float32 [2] in [-1, 1] (normalised acceleration, steering);
``terminated`` on a crash or leaving the road, ``truncated`` at ``max_steps``. Keyword
arguments go to :class:`HighwayAdapter`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.highway.adapter import ACTION_DIM, IMG_SHAPE, MAX_STEPS, VEHICLES_COUNT, HighwayAdapter


def velocity_bound(config: dict) -> float:
    """Largest |vx|, |vy| of the ego (m/s): highway-env clips the acceleration once the speed
    passes ``Vehicle.MAX_SPEED``, so the speed exceeds it by at most one frame of the largest
    acceleration (``ContinuousAction``'s 5 m/s^2 for ``1 / simulation_frequency`` s)."""
    from highway_env.envs.common.action import ContinuousAction
    from highway_env.vehicle.kinematics import Vehicle

    a_max = max(abs(a) for a in ContinuousAction.ACCELERATION_RANGE)
    return float(max(abs(Vehicle.MAX_SPEED), abs(Vehicle.MIN_SPEED)) + a_max / config["simulation_frequency"])


class HighwayGym(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    GYM_ID = "mqvae/Highway-v0"

    def __init__(self, render_mode: str | None = "rgb_array", vehicles_count: int = VEHICLES_COUNT,
                 max_steps: int = MAX_STEPS, **config):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: only 'rgb_array' is supported, got {render_mode!r}")
        self.adapter = HighwayAdapter(vehicles_count=vehicles_count, max_steps=max_steps, **config)
        self.render_mode = render_mode
        v = velocity_bound(self.adapter.config)
        self.observation_space = spaces.Dict({
            "img": spaces.Box(0, 255, IMG_SHAPE, np.uint8),
            "vec": spaces.Box(-v, v, (2,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        # highway-env draws the scene from its own generator; seed it from ours so that
        # reset(seed=s) is reproducible and reset() continues the seeded stream
        obs = self.adapter.reset(int(self.np_random.integers(2**32)))
        return obs, {"steps": 0}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.adapter.step(np.asarray(action, np.float32))
        return obs, reward, terminated, truncated, info

    def render(self):
        return self.adapter.last_obs["img"] if self.adapter.last_obs is not None else None

    def close(self):
        self.adapter.close()


def register() -> None:
    """Register :data:`HighwayGym.GYM_ID` with gymnasium (idempotent)."""
    if HighwayGym.GYM_ID not in gym.registry:
        gym.register(id=HighwayGym.GYM_ID, entry_point="envs.highway.gym_wrapper:HighwayGym")
