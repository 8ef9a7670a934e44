"""A ``gymnasium.Env`` view of the highway task (:class:`envs.highway.adapter.HighwayAdapter`).

Registered as ``mqvae/Highway-v0`` when :mod:`envs.highway` is imported (with gymnasium
installed; highway-env is imported only when the env is made), so the module-prefixed id works
in a fresh interpreter (gymnasium imports the module before it looks the id up)::

    env = gymnasium.make("envs.highway:mqvae/Highway-v0", vehicles_count=10, max_steps=200)

Keyword arguments go to :class:`HighwayAdapter` (``vehicles_count``, ``max_steps``, highway-env
config overrides). Spaces, reward, episode end and info keys: :class:`HighwayGym` and
docs/envs.md.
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
    # highway-env (and pygame) load only when an env is made: registering the id needs gymnasium only
    from highway_env.envs.common.action import ContinuousAction
    from highway_env.vehicle.kinematics import Vehicle  # as above: highway-env only once an env is made

    a_max = max(abs(a) for a in ContinuousAction.ACCELERATION_RANGE)
    return float(max(abs(Vehicle.MAX_SPEED), abs(Vehicle.MIN_SPEED)) + a_max / config["simulation_frequency"])


class HighwayGym(gym.Env):
    """highway-env's ``highway-v0`` scene as the paper's image task, 10 Hz control.

    Observation, ``Dict``:

    * ``img``: uint8 [64, 64, 3], RGB 0-255: highway-env's 300x150 top-down render squashed to a
      square (:func:`envs.highway.adapter.resize_frame`).
    * ``vec``: float32 [2] = (vx, vy), the ego velocity in m/s in highway-env's world frame (x
      along the road, y across it, toward the right-hand lanes). Both in [-v, v] with
      v = :func:`velocity_bound` (40.5 m/s with the task's 10 Hz simulation).

    Action: float32 [2] in [-1, 1] (clipped): normalised [acceleration, steering], which
    highway-env's ``ContinuousAction`` maps to [-5, 5] m/s^2 and [-pi/4, pi/4] rad.

    Reward: highway-env's, in [0, 1] with its default weights: 0.4 x speed (forward speed mapped
    from [20, 30] m/s to [0, 1]) + 0.1 x lane (1 in the right-most lane) - 1 x collision, mapped
    from [-1, 0.5] to [0, 1] and zeroed off the road; so in [2/3, 1] while driving, at most 1/3 on
    a crash. ``terminated`` on a collision or leaving the road; ``truncated`` after ``max_steps``
    (200, i.e. 20 s) steps otherwise.

    Info, the same keys from ``reset`` and ``step``: ``crashed`` (bool), ``offroad`` (bool),
    ``speed`` (float, m/s: the ego's signed speed along its heading) and ``steps`` (int, control
    steps taken). Every value exists at reset: the initial state's (steps 0, not crashed, on
    the road).
    """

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
        return obs, self._reset_info()

    def _reset_info(self) -> dict:
        """The keys :meth:`HighwayAdapter.step` reports, read from the freshly reset scene (gymnasium
        expects one info structure from reset and step; a user indexing ``info["speed"]`` after
        reset must not fail)."""
        ego = self.adapter.env.vehicle
        return {"crashed": bool(ego.crashed), "offroad": not bool(ego.on_road), "speed": float(ego.speed),
                "steps": self.adapter.steps}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.adapter.step(np.asarray(action, np.float32))
        return obs, reward, terminated, truncated, info

    def render(self):
        # a copy: drawing on the returned frame must not change the observation the caller holds
        return self.adapter.last_obs["img"].copy() if self.adapter.last_obs is not None else None

    def close(self):
        self.adapter.close()


def register() -> None:
    """Register :data:`HighwayGym.GYM_ID` with gymnasium (idempotent)."""
    if HighwayGym.GYM_ID not in gym.registry:
        gym.register(id=HighwayGym.GYM_ID, entry_point="envs.highway.gym_wrapper:HighwayGym")
