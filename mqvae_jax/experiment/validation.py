"""Validating a :class:`~mqvae_jax.experiment.schema.RunConfig`: every section's own rules (each
config validates itself), then the few rules that span sections, each naming the key to change."""

from __future__ import annotations

from pathlib import Path

from mqvae_jax.experiment.errors import ConfigError, field_error
from mqvae_jax.experiment.schema import PRESET_NAMES, SECTIONS, RunConfig, section_classes, task_of


def _require(cond: bool, key: str, message: str):
    if not cond:
        raise ConfigError(key, message)


def validate_run(cfg: RunConfig) -> RunConfig:
    """Check every rule; raise :class:`ConfigError` naming the first bad key. Returns ``cfg``."""
    task = task_of(cfg.task)
    _require(cfg.preset in PRESET_NAMES, "preset", f"unknown preset {cfg.preset!r}; expected one of {list(PRESET_NAMES)}")
    _require(cfg.seed >= 0, "seed", f"must be >= 0, got {cfg.seed}")
    classes = section_classes(task)
    for sec in sorted(SECTIONS, key=lambda x: x != "train"):  # train first: it names the methods checked
        value = getattr(cfg, sec)
        _require(type(value) is classes[sec], sec,
                 f"is a {type(value).__name__}, not the {classes[sec].__name__} of task {cfg.task!r}")
        if sec == "methods":
            for m in cfg.train.methods:
                _check(f"methods.{m}", getattr(value, m))
        else:
            _check(sec, value)
    _cross_section(cfg, task)
    return cfg


def _check(key: str, section) -> None:
    try:
        section.validate()
    except ValueError as e:
        raise field_error(key, e, type(section)) from None


def _cross_section(cfg: RunConfig, task) -> None:
    e, t, w = cfg.evaluate, cfg.train, cfg.world
    for c in (e.combos if task.control else ()):  # a task without control never evaluates
        m, k = c.split(":")
        _require(m in t.methods, "evaluate.combos", f"{c!r}: method {m!r} is not trained (train.methods = {list(t.methods)})")
        _require(k in w.maskings, "evaluate.combos", f"{c!r}: masking {k!r} has no world model (world.maskings = {list(w.maskings)})")
    a = task.action
    _require(e.action_dim == a.dim, "evaluate.action_dim",
             f"must be the task's action size {a.dim} ({cfg.task}), got {e.action_dim}")
    _require(e.vae_seeds <= t.num_seeds, "evaluate.vae_seeds",
             f"must be in [1, train.num_seeds = {t.num_seeds}] (1: the median model only), got {e.vae_seeds}")
    if e.iterations_mode == "replay":
        _require((Path(e.replay_from) / "evaluate" / "summary.json").is_file(), "evaluate.replay_from",
                 f"must be a run folder holding evaluate/summary.json (iterations_mode=replay), got {e.replay_from!r}")
    if e.iterations_mode == "calibrate":
        n = task.episode_count(e.episodes_config())
        _require(1 <= e.calibration_episodes <= n,
                 "evaluate.calibration_episodes",
                 f"must be in [1, the {n} episodes per policy] with iterations_mode=calibrate, got {e.calibration_episodes}")
    if w.ensemble_size == 1:
        _require(e.propagation == "expectation", "evaluate.propagation",
                 f"applies to ensembles (world.ensemble_size > 1); one model must keep 'expectation', got {e.propagation!r}")
        _require(e.disagreement_penalty == 0, "evaluate.disagreement_penalty",
                 f"applies to ensembles (world.ensemble_size > 1); must be 0 with one model, got {e.disagreement_penalty}")
    elif e.propagation == "ts_inf" and e.plan_devices > 1:
        _require((e.num_candidates // e.plan_devices) % w.ensemble_size == 0, "evaluate.plan_devices",
                 f"with ts_inf each device's {e.num_candidates // e.plan_devices} candidates must be a multiple of "
                 f"world.ensemble_size = {w.ensemble_size} (candidate k follows member k mod E), "
                 f"got plan_devices={e.plan_devices}")
    _require(not (w.standardize_input and w.predict_delta), "world.standardize_input",
             "needs world.predict_delta=false (a delta head would add the standardised state)")
    _require(e.env_workers == 0 or task.env_workers, "evaluate.env_workers",
             f"applies to tasks whose simulators run in processes; {cfg.task} steps its batched episodes in one "
             "vmapped simulation, must be 0")
