"""stretch-reach: the paper's Stretch RE1 reaching task in MJX (see env.py and docs/stretch_reach.md).

Public API: :class:`StretchReach` (brax-style functional env), :func:`feedback_action` (collection
controller), :func:`collect` / :func:`collect_main` (dataset), :func:`evaluate` (closed-loop trials),
:class:`StretchReachGym` (gymnasium wrapper, imported lazily), :class:`Renderer` (in-jit camera).
"""

from .collect import PRESETS, collect, collect_main
from .env import (DEFAULT_OPTIONS, ENV_VERSION, HAS_BRAX, MAX_STEPS, SUCCESS_REWARD, TARGET_OFFSET,
                  TARGET_Z_RANGE, STEP_KEY, XML_PATH, Y_RANGE, Z_RANGE, State, StretchReach, feedback_action, load_mj_model)
from .evaluate import FeedbackPolicy, evaluate
from .render import Renderer


def register_brax(name: str = "stretch_reach") -> None:
    """Register :class:`StretchReach` with ``brax.envs`` (needs brax)."""
    if not HAS_BRAX:
        raise ImportError("register_brax: brax is not installed (the env itself does not need it)")
    from brax import envs

    envs.register_environment(name, StretchReach)


try:  # the gymnasium id; gymnasium is optional for the functional env
    from .gym_wrapper import register as _register_gym
except ImportError:  # pragma: no cover - depends on the installation
    pass
else:
    _register_gym()


def __getattr__(name):
    if name == "StretchReachGym":  # gymnasium is imported only when asked for
        from .gym_wrapper import StretchReachGym

        return StretchReachGym
    raise AttributeError(name)
