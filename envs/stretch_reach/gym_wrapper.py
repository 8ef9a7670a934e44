"""A ``gymnasium.Env`` for one stretch-reach environment (wraps the jitted functional env).

Registered as ``mqvae/StretchReach-v0`` when :mod:`envs.stretch_reach` is imported, so the
module-prefixed id works in a fresh interpreter (gymnasium imports the module before it looks
the id up)::

    env = gymnasium.make("envs.stretch_reach:mqvae/StretchReach-v0", target_z_range=(0.2, 0.3))

Keyword arguments go on to :class:`StretchReachGym` and from there to :class:`StretchReach`
(its ``DEFAULT_OPTIONS``). Spaces, reward, episode end and info keys: the class docstring and
docs/envs.md.
"""

from __future__ import annotations

import gymnasium as gym
import jax
import numpy as np
from gymnasium import spaces

from .env import STEP_KEY, StretchReach
from .render import Renderer


class StretchReachGym(gym.Env):
    """Single-environment gymnasium view of :class:`StretchReach` (1 Hz control).

    Observation, ``Dict``:

    * ``img``: uint8 [n, n, 3], n = ``image_size`` (64), RGB 0-255 from the head camera.
    * ``vec``: float32 [4] = (y, z, vy, vz) of the fingertip in the task frame: y, the arm's
      extension, in [0.86, 1.01] m; z, the lift height, in [-0.01, 0.51] m; vy in [-0.1, 0.1] m/s;
      vz in [-0.2, 0.2] m/s. The bounds are :meth:`StretchReach.vec_bounds`: the MJCF's joint
      ranges, 1 cm outside the workspace y in [0.87, 1.0] m, z in [0, 0.5] m, and twice the
      velocity servos' command range (+-0.05, +-0.1 m/s), which covers their transients.

    Action: float32 [2] in [-1, 1] (clipped), a velocity command ``(vy, vz) = a * (0.05, 0.1)``
    m/s for the arm (y) and the lift (z), held for the 1 s step; commands that would carry the tip
    out of the workspace within the step are reduced.

    Reward ``-(e + 0.3 v)`` <= 0, e the y-z distance (m) from the tip to the target point 2 cm
    above the object, v the tip speed (m/s). ``terminated`` = success (reward >= -0.02);
    ``truncated`` = ``max_steps`` (20) steps without success.

    Info, the same keys from ``reset`` and ``step``: ``success`` (bool), ``target_z`` (float, m:
    the object's height), ``steps`` (int, control steps taken), ``distance`` (float, m: e) and
    ``speed`` (float, m/s: v). Every value exists at reset: the initial state's (success False,
    steps 0, speed 0 at rest).

    ``reset(seed=..., options={"target_z": h})`` fixes the object height. ``render()`` returns the
    camera image (``render_size`` picks a larger one for videos).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}
    GYM_ID = "mqvae/StretchReach-v0"

    def __init__(self, render_mode: str | None = "rgb_array", render_size: int | None = None,
                 env: StretchReach | None = None, **options):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: only 'rgb_array' is supported, got {render_mode!r}")
        if env is not None and options:
            raise ValueError(f"StretchReachGym: pass either env or options, not both (got options {sorted(options)})")
        self.env = env if env is not None else StretchReach(**options)
        self.render_mode = render_mode
        self.render_size = render_size
        n = self.env.options["image_size"]
        self.observation_space = spaces.Dict({
            "img": spaces.Box(0, 255, (n, n, 3), np.uint8),
            "vec": spaces.Box(*self.env.vec_bounds(), (4,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._reset = self.env.jit_reset
        self._reset_t = self.env.jit_reset_with_target
        self._step = self.env.jit_step
        self._big = None
        self._state = None
        self._key = jax.random.PRNGKey(0)

    def _obs(self):
        img, vec = self.env.observation(self._state)
        return {"img": np.asarray(img), "vec": np.asarray(vec, np.float32)}

    def _info(self):
        s = self._state
        return {"success": bool(float(s.info["success"]) > 0), "target_z": float(s.info["target_z"]),
                "steps": int(s.info[STEP_KEY]), "distance": float(s.metrics["distance"]),
                "speed": float(s.metrics["speed"])}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, k = jax.random.split(self._key)
        if options and "target_z" in options:
            self._state = self._reset_t(k, float(options["target_z"]))
        else:
            self._state = self._reset(k)
        return self._obs(), self._info()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("StretchReachGym: call reset() before step()")
        a = np.asarray(action, np.float32).reshape(2)
        self._state = self._step(self._state, a)
        success = bool(float(self._state.info["success"]) > 0)
        truncated = (not success) and int(self._state.info[STEP_KEY]) >= self.env.options["max_steps"]
        return self._obs(), float(self._state.reward), success, truncated, self._info()

    def render(self):
        if self._state is None:
            raise RuntimeError("StretchReachGym: call reset() before render()")
        if self.render_size is None or self.render_size == self.env.options["image_size"]:
            return np.asarray(self._state.obs["img"])
        if self._big is None:
            r = Renderer(self.env.mj_model, "head_rgb", self.render_size, self.render_size, fovy=self.env.options["fovy"])
            self._big = jax.jit(r.render)
        d = self._state.pipeline_state
        return np.asarray(self._big(d.geom_xpos, d.geom_xmat))


def register() -> None:
    """Register :data:`StretchReachGym.GYM_ID` with gymnasium (idempotent)."""
    if StretchReachGym.GYM_ID not in gym.registry:
        gym.register(id=StretchReachGym.GYM_ID, entry_point="envs.stretch_reach.gym_wrapper:StretchReachGym")
