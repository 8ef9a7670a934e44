"""highway-env adapter: image + velocity observations from the real simulator.

The simulator is Farama's ``highway-env`` (``HighwayEnv``, the ``highway-v0`` scene) driven
with ``ContinuousAction`` (normalised ``[acceleration, steering]`` in ``[-1, 1]^2``, mapped by
highway-env to ``[-5, 5] m/s^2`` and ``[-pi/4, pi/4] rad``) at a 10 Hz policy frequency.

Observation (paper Sec. "Simulation"): the 300x150 RGB frame that highway-env renders for
``render_mode="rgb_array"``, resized to 64x64x3 uint8 (0-255) by :func:`resize_frame` (the one
place the resize happens), plus the ego velocity ``(vx, vy)`` [m/s] as float32: highway-env's
world frame, x along the road and y across it toward the right-hand lanes, each bounded by
``Vehicle.MAX_SPEED`` (40 m/s) plus one frame of the largest acceleration, 40.5 m/s at 10 Hz
(:func:`envs.highway.gym_wrapper.velocity_bound`).

Action: float32 [2] in [-1, 1]^2 (clipped), normalised ``[acceleration, steering]`` as above.
Reward: highway-env's own, normalised to [0, 1] with its default weights. ``step``'s info:
``crashed``, ``offroad`` (bools), ``speed`` (the ego's signed speed along its heading, m/s),
``steps`` (control steps taken). The gymnasium view is ``mqvae/Highway-v0``
(:mod:`envs.highway.gym_wrapper`); docs/envs.md tabulates it.

Episode: at most ``max_steps`` = 200 control steps (20 s); it *terminates* on a collision or
when the ego leaves the road (``offroad_terminal``), and is *truncated* at ``max_steps``.
The adapter counts steps itself instead of relying on highway-env's float ``time >= duration``
test, which accumulates ``0.1`` 200 times and can miss the last step.

Choices that differ from highway-env's defaults, and why:

* ``simulation_frequency = 10`` (default 15): highway-env runs ``sim // policy`` physics
  frames of ``1/sim`` s per control step, so 15 Hz with a 10 Hz policy would advance only
  1/15 s per 0.1 s step. 10 Hz gives one 0.1 s frame per control step and is the cheapest
  consistent choice.
* ``vehicles_count = 10`` (default 50): the IDM/MOBIL neighbour search is O(N^2) per frame;
  10 other cars fill the 54 m visible window densely enough while keeping a step cheap.
* The Kinematics observation is replaced by the ego velocity: highway-env builds it with
  pandas (about 9 ms of a 13 ms step here), and the task does not use it.
* Rendering: ``SDL_VIDEODRIVER=dummy`` yields black frames; the adapter refuses that value.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from envs.quiet import ensure_sdl_runtime_dir

IMG_SHAPE = (64, 64, 3)
FRAME_SHAPE = (150, 300, 3)  # H, W, C of highway-env's rgb_array render at 300x150
VEHICLES_COUNT = 10
POLICY_FREQUENCY = 10
SIMULATION_FREQUENCY = 10
MAX_STEPS = 200
ACTION_DIM = 2

_FORCED_CONFIG_KEYS = ("action", "policy_frequency", "screen_width", "screen_height", "offroad_terminal")


def resize_frame(frame: np.ndarray) -> np.ndarray:
    """Resize a rendered frame to the 64x64x3 uint8 observation.

    Args:
        frame: uint8 ``[150, 300, 3]`` RGB frame from highway-env's ``rgb_array`` render
            (any ``[H, W, 3]`` uint8 frame is accepted).

    Returns:
        uint8 ``[64, 64, 3]``. PIL's Lanczos filter (the former ``Image.ANTIALIAS``) low-passes
        before subsampling, so thin lane markings and distant cars are averaged rather than
        aliased away. The 2:1 frame is squashed to a square, as in the paper.
    """
    from PIL import Image  # Pillow loads with the first frame: importing envs.highway for its constants skips it

    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        raise ValueError(f"frame: dtype must be uint8, got {frame.dtype}")
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"frame: shape must be [H, W, 3], got {frame.shape}")
    img = Image.fromarray(frame, mode="RGB").resize((IMG_SHAPE[1], IMG_SHAPE[0]), Image.Resampling.LANCZOS)
    return np.asarray(img, dtype=np.uint8)


def default_env_config(vehicles_count: int = VEHICLES_COUNT, max_steps: int = MAX_STEPS, **overrides) -> dict:
    """The highway-env config used by the task (see module docstring for the choices)."""
    if vehicles_count < 0:
        raise ValueError(f"vehicles_count: must be >= 0, got {vehicles_count}")
    if max_steps <= 0:
        raise ValueError(f"max_steps: must be > 0, got {max_steps}")
    cfg = {
        "action": {"type": "ContinuousAction"},
        "observation": {"type": "Kinematics"},  # replaced by the ego velocity, see _ImageHighwayEnv
        "policy_frequency": POLICY_FREQUENCY,
        "simulation_frequency": SIMULATION_FREQUENCY,
        "vehicles_count": int(vehicles_count),
        "lanes_count": 4,
        "screen_width": FRAME_SHAPE[1],
        "screen_height": FRAME_SHAPE[0],
        "offroad_terminal": True,
        # never let highway-env truncate before the adapter's own step count does
        "duration": max_steps / POLICY_FREQUENCY + 1.0,
    }
    for k in overrides:
        if k in _FORCED_CONFIG_KEYS and overrides[k] != cfg[k]:
            raise ValueError(f"{k}: the highway task fixes {k}={cfg[k]!r}; got {overrides[k]!r}")
    cfg.update(overrides)
    if cfg["simulation_frequency"] % cfg["policy_frequency"]:
        raise ValueError(
            f"simulation_frequency: must be a multiple of policy_frequency={cfg['policy_frequency']}, "
            f"got {cfg['simulation_frequency']}"
        )
    return cfg


def _env_class():
    """``HighwayEnv`` with the ego-velocity observation (imported lazily: GPU hosts lack highway-env)."""
    from gymnasium import spaces  # gymnasium is optional for the adapter: needed only once an env is made

    ensure_sdl_runtime_dir()  # else SDL prints "XDG_RUNTIME_DIR is invalid" (harmless, envs/quiet.py)
    # highway-env (and pygame) load only when a simulator is made: GPU hosts lack highway-env
    from highway_env.envs.common.observation import ObservationType
    from highway_env.envs.highway_env import HighwayEnv  # as above: only when a simulator is made

    class EgoVelocityObservation(ObservationType):
        def space(self):
            return spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)

        def observe(self):
            v = self.observer_vehicle
            return np.asarray(v.velocity, dtype=np.float32) if v is not None else np.zeros(2, np.float32)

    class ImageHighwayEnv(HighwayEnv):
        def define_spaces(self) -> None:
            super().define_spaces()
            self.observation_type = EgoVelocityObservation(self)
            self.observation_space = self.observation_type.space()

    return ImageHighwayEnv


class HighwayAdapter:
    """One highway-env instance with the task's observation and episode rules.

    ``reset(seed) -> obs`` and ``step(action) -> (obs, reward, terminated, truncated, info)``,
    with ``obs = {"img": uint8 [64, 64, 3], "vec": float32 [2]}``. ``env`` is the underlying
    highway-env object (the expert reads the true state from it, see
    :func:`envs.highway.kinematics.state_from_env`).
    """

    action_dim = ACTION_DIM
    action_low = -1.0
    action_high = 1.0

    def __init__(self, seed: int | None = None, vehicles_count: int = VEHICLES_COUNT, max_steps: int = MAX_STEPS, **config):
        if os.environ.get("SDL_VIDEODRIVER") == "dummy":
            raise RuntimeError(
                "SDL_VIDEODRIVER=dummy makes highway-env render black frames; unset it or use 'offscreen'"
            )
        self.max_steps = int(max_steps)
        self.config = default_env_config(vehicles_count=vehicles_count, max_steps=max_steps, **config)
        self.env = _env_class()(config=self.config, render_mode="rgb_array")
        self.seed = seed
        self.steps = 0
        self.episode_seed: int | None = None
        self._last_obs: dict | None = None
        self._done = True
        if seed is not None:
            self.reset(seed)

    # -- observation -------------------------------------------------------------------
    def render_frame(self) -> np.ndarray:
        """The raw uint8 ``[150, 300, 3]`` frame of the current state."""
        frame = self.env.render()
        if frame is None or frame.shape != FRAME_SHAPE:
            raise RuntimeError(f"highway-env render: expected a {FRAME_SHAPE} frame, got {None if frame is None else frame.shape}")
        return frame

    def observe(self) -> dict:
        v = self.env.vehicle
        return {"img": resize_frame(self.render_frame()), "vec": np.asarray(v.velocity, dtype=np.float32)}

    # -- episode -----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dict:
        """Start an episode. With a seed, the episode (road, cars, their behaviour) is a fixed
        function of it; ``None`` continues highway-env's generator from its current state."""
        if seed is not None:
            seed = int(seed)
            if not 0 <= seed < 2**32:
                raise ValueError(f"seed: must be in [0, 2**32), got {seed}")
        self.env.reset(seed=seed)
        self.episode_seed = seed
        self.steps = 0
        self._done = False
        self._last_obs = self.observe()
        return self._last_obs

    def step(self, action) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        """Apply a normalised action ``[acceleration, steering]`` (clipped to ``[-1, 1]``)."""
        if self._done:
            raise RuntimeError("step: the episode has ended (or never started); call reset() first")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action: must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action: must be finite, got {action}")
        action = np.clip(action, self.action_low, self.action_high)
        _, reward, terminated, _, _ = self.env.step(action)
        self.steps += 1
        ego = self.env.vehicle
        crashed = bool(ego.crashed)
        offroad = not bool(ego.on_road)
        terminated = bool(terminated)
        truncated = (not terminated) and self.steps >= self.max_steps
        self._done = terminated or truncated
        self._last_obs = self.observe()
        info = {"crashed": crashed, "offroad": offroad, "speed": float(ego.speed), "steps": self.steps}
        return self._last_obs, float(reward), terminated, truncated, info

    @property
    def last_obs(self) -> dict | None:
        return self._last_obs

    def true_state(self):
        """The simulator's state as a :class:`envs.highway.kinematics.TrueState` (for the expert)."""
        from envs.highway.kinematics import state_from_env  # the JAX kinematics model: only the expert asks

        return state_from_env(self.env)

    def close(self) -> None:
        self.env.close()


def make_env(seed: int | None = None, vehicles_count: int = VEHICLES_COUNT, max_steps: int = MAX_STEPS, **config) -> HighwayAdapter:
    """Build the task's environment; with ``seed`` it is already reset to that episode."""
    return HighwayAdapter(seed=seed, vehicles_count=vehicles_count, max_steps=max_steps, **config)


# purposes of episode seeds: collection splits and evaluation never share an episode
SEED_PURPOSES = {"train": 0, "val": 1, "test": 2, "eval": 3}


def episode_seed(seed: int, purpose: str, index: int) -> int:
    """Simulator seed of episode ``index`` for ``purpose`` in SEED_PURPOSES (a 32-bit int).

    Every episode's scene is a fixed function of ``(seed, purpose, index)``, independent of
    how many steps earlier episodes ran (highway-env's own generator would carry over).
    """
    if purpose not in SEED_PURPOSES:
        raise ValueError(f"purpose: must be one of {sorted(SEED_PURPOSES)}, got {purpose!r}")
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index: must be >= 0, got seed={seed}, index={index}")
    return int(np.random.SeedSequence([int(seed), SEED_PURPOSES[purpose], int(index)]).generate_state(1)[0])
