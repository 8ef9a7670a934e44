"""stretch-reach: the paper's Stretch RE1 reaching task in MJX (see env.py and docs/stretch_reach.md).

Public API: :class:`StretchReach` (brax-style functional env), :func:`feedback_action` (collection
controller), :func:`collect` / :func:`collect_main` (dataset), :func:`evaluate` (closed-loop trials),
:class:`StretchReachGym` (gymnasium wrapper, imported lazily), :class:`Renderer` (in-jit camera).
"""

from .collect import PRESETS, collect, collect_main
from .env import (DEFAULT_OPTIONS, ENV_VERSION, HAS_BRAX, MAX_STEPS, SUCCESS_REWARD, TARGET_OFFSET,
                  TARGET_Z_RANGE, STEP_KEY, XML_PATH, Y_RANGE, Z_RANGE, State, StretchReach, feedback_action, load_mj_model)
from .evaluate import FeedbackPolicy, evaluate, evaluate_parallel
from .render import Renderer


def register_brax(name: str = "stretch_reach") -> None:
    """Register :class:`StretchReach` with ``brax.envs`` (needs brax)."""
    if not HAS_BRAX:
        raise ImportError("register_brax: brax is not installed (the env itself does not need it)")
    from brax import envs  # brax is optional (HAS_BRAX above): only registering with it needs it

    envs.register_environment(name, StretchReach)


# The gymnasium id, registered here because gymnasium.make("envs.stretch_reach:mqvae/StretchReach-v0")
# imports exactly this module before it looks the id up (register() is idempotent: re-imports are silent).
try:
    from .gym_wrapper import register as _register_gym
except ModuleNotFoundError as e:  # gymnasium is optional for the functional env; any other failure is a bug
    if (e.name or "").partition(".")[0] != "gymnasium":
        raise
else:
    _register_gym()


def __getattr__(name):
    if name == "StretchReachGym":  # gymnasium is imported only when asked for
        from .gym_wrapper import StretchReachGym

        return StretchReachGym
    raise AttributeError(name)


__all__ = [
    "PRESETS", "collect", "collect_main", "DEFAULT_OPTIONS", "ENV_VERSION", "HAS_BRAX", "MAX_STEPS", "SUCCESS_REWARD",
    "TARGET_OFFSET", "TARGET_Z_RANGE", "STEP_KEY", "XML_PATH", "Y_RANGE", "Z_RANGE", "State", "StretchReach",
    "feedback_action", "load_mj_model", "FeedbackPolicy", "evaluate", "evaluate_parallel", "Renderer", "register_brax",
]  # StretchReachGym is left out: a star import would pull in gymnasium (optional here)
