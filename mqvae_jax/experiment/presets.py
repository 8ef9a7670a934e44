"""The run presets, built from each task's paper settings (:meth:`envs.task.Task.paper_settings`).

* ``paper``: the paper's settings for the task (its tables; where the paper is silent, the task's
  choices, which it names);
* ``paper-exact``: ``paper`` without our changes to what the paper specifies
  (:meth:`envs.task.Task.paper_deviations`);
* ``quick``: the README's main job, end to end on a 2-core CPU in about 10 minutes: few seeds,
  epochs and trials, the paper's CEM and real-time budget; the report labels every deviation;
* ``tiny``: seconds-scale settings for tests and the walkthrough notebook.

A smaller preset is the paper's with the generic changes below, then the task's own
(:meth:`envs.task.Task.preset_settings`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

from mqvae_jax.core.losses import QVAEConfig
from envs.registry import task_names
from mqvae_jax.experiment.config import apply_overrides, from_dict, merge, task_of, validate
from mqvae_jax.experiment.errors import ConfigError
from mqvae_jax.experiment.schema import PRESET_NAMES, RunConfig

#: What every paper preset sets where neither the paper nor the task does (ours): checkpoints every
#: 10 epochs, the last 2 kept.
RUN_DEFAULTS = {"train": {"checkpoint_every": 10, "keep_checkpoints": 2}}

#: The generic part of the smaller presets.
GENERIC = {
    "quick": {
        "label": "quick: CPU-sized settings (few seeds, epochs and trials), NOT the paper's scale",
        # Few t-Adam steps per seed: a 10x learning rate makes them count (labelled in the report).
        "train": {"num_seeds": 2, "epochs": 12, "batch_size": 32, "learning_rate": 1e-3, "checkpoint_every": 4},
        "world": {"num_seeds": 1},
        "analyze": {"probe_mlp_steps": 500, "minimal_steps": 1000},  # CPU-sized probe fits
    },
    "tiny": {
        "label": "tiny: test-sized settings, numbers are meaningless",
        "collect": {"preset": "quick", "sizes": (64, 16, 24)},
        # one process, so that the tests' tiny runs are the reference the worker-process test compares with
        "train": {"num_seeds": 2, "epochs": 1, "batch_size": 32, "max_train": 0, "checkpoint_every": 1, "workers": 1,
                  "methods": ("beta_vae", "qvae"), "latent_dim": 8},
        "analyze": {"num_recon": 3, "probe_mlp_steps": 50, "minimal_steps": 50},
        "world": {"epochs": 3, "batch_size": 32, "num_pred": 2, "num_seeds": 2, "workers": 1, "horizon": 2},
        "evaluate": {"combos": ("beta_vae:unmasked", "qvae:masked"), "num_candidates": 64, "max_iterations": 2,
                     "budget_s": 5.0,  # generous: tests must not depend on the machine's speed
                     "elite_ratio": 0.1},
        "report": {"dpi": 60},
    },
}


def paper_config(task: str) -> RunConfig:
    """The paper's settings for ``task``."""
    t = task_of(task)
    return from_dict(merge({"task": task, "preset": "paper"}, RUN_DEFAULTS, t.paper_settings()))


def paper_exact_config(paper: RunConfig) -> RunConfig:
    """The ``paper-exact`` preset: ``paper`` with every paper deviation of the task set back."""
    dev = task_of(paper.task).paper_deviations()
    cfg = apply_overrides(paper, [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in dev.items()])
    label = ("paper-exact: the paper's settings without our changes to them ("
             + (", ".join(f"{k}={v}" for k, v in dev.items()) or "none on this task")
             + "); where the paper is silent, the paper preset's choices")
    return cfg.replace(preset="paper-exact", label=label)


def make_config(task: str, preset: str = "quick") -> RunConfig:
    """The ``preset`` config for ``task`` (see the module docstring)."""
    if preset not in PRESET_NAMES:
        raise ConfigError("preset", f"unknown preset {preset!r}; expected one of {list(PRESET_NAMES)}")
    cfg = paper_config(task)
    if preset == "paper":
        return cfg
    if preset == "paper-exact":
        return paper_exact_config(cfg)
    small = merge(GENERIC[preset], task_of(task).preset_settings(preset))
    if preset == "tiny":  # a short horizon, whatever the paper's
        small = merge({"evaluate": {"horizon": min(cfg.evaluate.horizon, 3)}}, small)
    return from_dict(merge({"preset": preset}, small), base=cfg)


def qvae_preset(task: str, method: str) -> QVAEConfig:
    """The paper's :class:`QVAEConfig` of ``method`` in {vae, beta_vae, qvae} on ``task``."""
    methods = task_of(task).paper_settings()["methods"]
    if method not in methods:
        raise KeyError(f"method: unknown method {method!r}; expected one of {sorted(methods)}")
    return QVAEConfig(**methods[method]).validate()


def qvae_presets() -> dict[str, dict[str, QVAEConfig]]:
    """Every registered task's paper configs, ``{task: {method: QVAEConfig}}``."""
    return {t: {m: qvae_preset(t, m) for m in task_of(t).paper_settings()["methods"]} for t in task_names()}


def cem_config(task: str, **overrides):
    """The planner's :class:`~mqvae_jax.plan.cem.CEMConfig` of the paper preset for ``task``
    (``overrides`` replace fields)."""
    return dataclasses.replace(paper_config(task).evaluate.cem(), **overrides)


def world_config(task: str, **overrides):
    """The :class:`~mqvae_jax.world.model.WorldModelConfig` of the paper preset for ``task``
    (Table A2's layers; ``overrides`` replace fields)."""
    return dataclasses.replace(paper_config(task).world.layer(seed=0), **overrides)


def paper_numbers(task: str) -> dict:
    """The numbers the paper reports for ``task`` (set beside a run's in its report)."""
    return dict(task_of(task).report.paper)


def config_from_args(task: str, preset: str, overrides: Sequence[str] = ()) -> RunConfig:
    """Preset + overrides, validated (what the CLI does)."""
    return validate(apply_overrides(make_config(task, preset), overrides))
