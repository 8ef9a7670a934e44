"""highway-env task: image observations, expert data collection, closed-loop evaluation.

* :func:`make_env` / :class:`HighwayAdapter`: highway-env (``ContinuousAction``, 10 Hz, 200
  steps, crash or off-road ends an episode) with ``{"img": uint8 [64,64,3], "vec": float32 [2]}``
  observations; :func:`resize_frame` is the one frame-resize function.
* :mod:`envs.highway.kinematics`: pure-JAX model of highway-env's kinematics on the true state;
  :mod:`envs.highway.truestate`: the flat true state read in numpy, and the ego features
  stored as a dataset's ``state``.
* :class:`ExpertPolicy`: CEM on that model (the data-collecting expert); :class:`RandomPolicy`.
* :func:`collect` / :func:`collect_main`: resumable expert data collection, in parallel worker
  processes (:mod:`envs.highway.vector`; the episode runners: :mod:`envs.highway.runners`) by
  default.
* :func:`evaluate`: closed-loop episodes of any policy ``(img, vec) -> (action, info)``;
  :func:`evaluate_parallel`: many episodes in flight, one batched plan per step.

highway-env, JAX and the planner are imported lazily where possible (GPU hosts lack highway-env).
"""

from envs.highway.adapter import (
    FRAME_SHAPE, IMG_SHAPE, MAX_STEPS, VEHICLES_COUNT, HighwayAdapter, default_env_config, episode_seed,
    make_env, resize_frame,
)
from envs.highway.collect import PRESETS, collect, collect_main, resolve_options
from envs.highway.evaluate import evaluate, evaluate_main, evaluate_parallel, run_episode, summarize

# The gymnasium id, registered here because gymnasium.make("envs.highway:mqvae/Highway-v0") imports
# exactly this module before it looks the id up (register() is idempotent: re-imports are silent).
# Registering needs gymnasium only; highway-env is imported when the env is made.
try:
    from envs.highway.gym_wrapper import register as _register_gym
except ModuleNotFoundError as e:  # gymnasium is optional for the adapter; any other failure is a bug
    if (e.name or "").partition(".")[0] != "gymnasium":
        raise
else:
    _register_gym()


def __getattr__(name):
    if name in ("ExpertPolicy", "RandomPolicy"):
        from envs.highway import expert  # the expert pulls in JAX and the planner: loaded on first use

        return getattr(expert, name)
    raise AttributeError(f"module 'envs.highway' has no attribute {name!r}")


__all__ = [
    "FRAME_SHAPE", "IMG_SHAPE", "MAX_STEPS", "VEHICLES_COUNT", "HighwayAdapter", "default_env_config",
    "episode_seed", "make_env", "resize_frame", "PRESETS", "collect", "collect_main", "resolve_options",
    "evaluate", "evaluate_main", "evaluate_parallel", "run_episode", "summarize", "ExpertPolicy", "RandomPolicy",
]
