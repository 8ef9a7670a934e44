"""The rules of a :class:`~mqvae_jax.experiment.config.RunConfig` (what
:func:`mqvae_jax.experiment.config.validate` checks): one function per section, each rule
raising :class:`~mqvae_jax.experiment.config.ConfigError` with the key and the rule."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from mqvae_jax.experiment.config import (
    ITERATIONS_MODES, MASKINGS, METHODS, PRESET_NAMES, TASKS, ConfigError, MethodConfig, RunConfig,
)


def _require(cond: bool, key: str, message: str):
    if not cond:
        raise ConfigError(key, message)


def validate_config(cfg: RunConfig) -> RunConfig:
    """Check every rule; raise :class:`ConfigError` naming the first bad key. Returns ``cfg``."""
    _require(cfg.task in TASKS, "task", f"unknown task {cfg.task!r}; expected one of {list(TASKS)}")
    _require(cfg.preset in PRESET_NAMES, "preset", f"unknown preset {cfg.preset!r}; expected one of {list(PRESET_NAMES)}")
    _require(cfg.seed >= 0, "seed", f"must be >= 0, got {cfg.seed}")
    for check in (_validate_collect, _validate_train, _validate_methods, _validate_analyze, _validate_world,
                  _validate_evaluate):
        check(cfg)
    _require(cfg.report.dpi >= 20, "report.dpi", f"must be >= 20, got {cfg.report.dpi}")
    return cfg


def _validate_collect(cfg: RunConfig) -> None:
    c = cfg.collect
    _require(c.seed >= 0, "collect.seed", f"must be >= 0, got {c.seed}")
    _require(0.0 <= c.explore_prob <= 1.0, "collect.explore_prob", f"must be in [0, 1], got {c.explore_prob}")
    _require(cfg.task == "stretch-reach" or c.explore_prob == 0.0, "collect.explore_prob",
             "applies to stretch-reach only (highway's expert adds N(0, I) action noise); must be 0")
    _require(0.0 <= c.random_goal_prob <= 1.0, "collect.random_goal_prob",
             f"must be in [0, 1], got {c.random_goal_prob}")
    _require(cfg.task == "stretch-reach" or c.random_goal_prob == 0.0, "collect.random_goal_prob",
             "applies to stretch-reach only (highway's expert plans on the true state); must be 0")
    _require(c.preset in ("quick", "paper"), "collect.preset",
             f"must be quick or paper (the environments' collection presets), got {c.preset!r}")
    _require(c.camera_exposure > 0 and math.isfinite(c.camera_exposure), "collect.camera_exposure",
             f"must be finite and > 0, got {c.camera_exposure}")
    _require(0.0 <= c.camera_light_jitter < 1.0, "collect.camera_light_jitter",
             f"must be in [0, 1), got {c.camera_light_jitter}")
    _require(c.camera_sensor_noise >= 0 and math.isfinite(c.camera_sensor_noise), "collect.camera_sensor_noise",
             f"must be finite and >= 0, got {c.camera_sensor_noise}")
    _require(cfg.task == "stretch-reach" or not c.env_options(), "collect.camera_exposure",
             "the camera options apply to stretch-reach only (highway renders its own frames); keep the defaults")
    _require(c.workers >= 0, "collect.workers", f"must be >= 0 (0: the core count), got {c.workers}")
    _require(cfg.task == "highway" or c.workers == 0, "collect.workers",
             "applies to highway only (stretch-reach collects in one batched simulation); must be 0")
    if c.sizes:
        _require(len(c.sizes) == 3 and all(n >= 1 for n in c.sizes), "collect.sizes",
                 f"needs three positive counts (train, val, test) or [] for the preset's, got {list(c.sizes)}")
        _require(c.sizes[1] >= 2, "collect.sizes", "the validation split needs >= 2 tuples")


def _validate_train(cfg: RunConfig) -> None:
    t = cfg.train
    _require(len(t.methods) > 0, "train.methods", "needs at least one method")
    for m in t.methods:
        _require(m in METHODS, "train.methods", f"unknown method {m!r}; expected some of {list(METHODS)}")
    _require(len(set(t.methods)) == len(t.methods), "train.methods", f"duplicate methods in {list(t.methods)}")
    for name, low in (("num_seeds", 1), ("epochs", 1), ("batch_size", 1), ("latent_dim", 2),
                      ("checkpoint_every", 1), ("keep_checkpoints", 1)):
        v = getattr(t, name)
        _require(v >= low, f"train.{name}", f"must be >= {low}, got {v}")
    _require(t.max_train >= 0, "train.max_train", f"must be >= 0 (0 = whole split), got {t.max_train}")
    _finite_pos(t.learning_rate, "train.learning_rate")
    _require(t.k_dof > 0, "train.k_dof", f"must be > 0, got {t.k_dof}")
    _require(t.workers >= 0, "train.workers",
             f"must be >= 0 (0: one process per method on a CPU backend), got {t.workers}")
    _require(t.compute_dtype in ("float32", "bfloat16"), "train.compute_dtype",
             f"must be 'float32' or 'bfloat16', got {t.compute_dtype!r}")


def _validate_methods(cfg: RunConfig) -> None:
    """Each trained method's q-VAE config, by :meth:`QVAEConfig.validate` (the sparsity condition);
    the error's ``field`` says which key to blame."""
    from mqvae_jax.core.losses import SparsityConditionError

    for m in cfg.train.methods:
        try:
            getattr(cfg.methods, m).to_qvae().validate()
        except SparsityConditionError as e:
            fields = {f.name for f in dataclasses.fields(MethodConfig)}
            key = f"methods.{m}.{e.field}" if e.field in fields else f"methods.{m}"
            raise ConfigError(key, str(e).split(": ", 1)[1]) from None


def _validate_analyze(cfg: RunConfig) -> None:
    a = cfg.analyze
    _finite_pos(a.threshold, "analyze.threshold")
    _require(a.num_recon >= 1, "analyze.num_recon", f"must be >= 1, got {a.num_recon}")
    _require(a.split in ("train", "val", "test"), "analyze.split", f"must be train, val or test, got {a.split!r}")
    _require(a.batch_size >= 1, "analyze.batch_size", f"must be >= 1, got {a.batch_size}")
    _require(a.probe_mlp_steps >= 1, "analyze.probe_mlp_steps", f"must be >= 1, got {a.probe_mlp_steps}")
    _require(a.probe_seeds >= 0, "analyze.probe_seeds", f"must be >= 0 (0: every seed), got {a.probe_seeds}")
    _require(0.0 <= a.minimal_max_loss < 1.0, "analyze.minimal_max_loss", f"must be in [0, 1), got {a.minimal_max_loss}")
    _require(a.minimal_steps >= 0, "analyze.minimal_steps", f"must be >= 0 (0: skip), got {a.minimal_steps}")


def _validate_world(cfg: RunConfig) -> None:
    w = cfg.world
    _require(len(w.maskings) > 0, "world.maskings", "needs at least one of masked / unmasked")
    for k in w.maskings:
        _require(k in MASKINGS, "world.maskings", f"unknown masking {k!r}; expected some of {list(MASKINGS)}")
    _require(len(set(w.maskings)) == len(w.maskings), "world.maskings", "duplicates")
    for name in ("dyn_hidden", "rew_hidden"):
        h = getattr(w, name)
        _require(len(h) >= 1 and all(u >= 1 for u in h), f"world.{name}",
                 f"needs >= 1 hidden layer of >= 1 unit, got {list(h)}")
    _finite_pos(w.dyn_lr, "world.dyn_lr")
    _finite_pos(w.rew_lr, "world.rew_lr")
    for name in ("batch_size", "epochs", "horizon", "num_pred", "num_seeds"):
        v = getattr(w, name)
        _require(v >= 1, f"world.{name}", f"must be >= 1, got {v}")
    _require(not (w.standardize_input and w.predict_delta), "world.standardize_input",
             "needs world.predict_delta=false (a delta head would add the standardised state)")
    _require(w.workers >= 0, "world.workers",
             f"must be >= 0 (0: one process per combination on a CPU backend), got {w.workers}")
    _require(math.isfinite(w.nll_beta) and 0.0 <= w.nll_beta <= 1.0, "world.nll_beta",
             f"must be in [0, 1] (0: the paper's NLL, 1: the means' squared-error gradient), got {w.nll_beta}")
    _require(w.ensemble_size >= 1, "world.ensemble_size",
             f"must be >= 1 (1: one model, the paper), got {w.ensemble_size}")


def _validate_plan_devices(cfg: RunConfig) -> None:
    """``evaluate.plan_devices``: a split the planner can make without changing the plan."""
    e, w = cfg.evaluate, cfg.world
    _require(e.plan_devices >= 1, "evaluate.plan_devices", f"must be >= 1, got {e.plan_devices}")
    _require(e.num_candidates % e.plan_devices == 0, "evaluate.plan_devices",
             f"must divide evaluate.num_candidates = {e.num_candidates}, got {e.plan_devices}")
    if w.ensemble_size > 1 and e.propagation == "ts_inf" and e.plan_devices > 1:
        _require((e.num_candidates // e.plan_devices) % w.ensemble_size == 0, "evaluate.plan_devices",
                 f"with ts_inf each device's {e.num_candidates // e.plan_devices} candidates must be a "
                 f"multiple of world.ensemble_size = {w.ensemble_size} (candidate k follows member k mod E), "
                 f"got plan_devices={e.plan_devices}")
    _require(e.plan_devices == 1 or e.parallel_episodes == 1 or e.iterations_mode == "calibrate",
             "evaluate.plan_devices",
             f"applies to episodes planned one at a time; with parallel_episodes > 1 only iterations_mode=calibrate "
             f"has them (its budgeted episodes), got plan_devices={e.plan_devices} with "
             f"iterations_mode={e.iterations_mode!r}")


def _validate_evaluate(cfg: RunConfig) -> None:
    e, t, w = cfg.evaluate, cfg.train, cfg.world
    _require(len(e.combos) > 0, "evaluate.combos", "needs at least one method:masking pair")
    for c in e.combos:
        _require(c.count(":") == 1, "evaluate.combos", f"entries look like method:masking, got {c!r}")
        m, k = c.split(":")
        _require(m in t.methods, "evaluate.combos", f"{c!r}: method {m!r} is not trained (train.methods = {list(t.methods)})")
        _require(k in w.maskings, "evaluate.combos", f"{c!r}: masking {k!r} has no world model (world.maskings = {list(w.maskings)})")
    _require(len(set(e.combos)) == len(e.combos), "evaluate.combos", "duplicates")
    _finite_pos(e.budget_s, "evaluate.budget_s")
    _finite_pos(e.budget_scale, "evaluate.budget_scale")
    _require(e.num_candidates >= 2, "evaluate.num_candidates", f"must be >= 2, got {e.num_candidates}")
    _require(0.0 < e.elite_ratio <= 1.0, "evaluate.elite_ratio", f"must be in (0, 1], got {e.elite_ratio}")
    _require(0.0 <= e.smoothing < 1.0, "evaluate.smoothing", f"must be in [0, 1), got {e.smoothing}")
    _finite_pos(e.init_std, "evaluate.init_std")
    for name in ("horizon", "max_iterations", "trials", "episodes", "max_steps"):
        v = getattr(e, name)
        _require(v >= 1, f"evaluate.{name}", f"must be >= 1, got {v}")
    _require(e.iterations_mode in ITERATIONS_MODES, "evaluate.iterations_mode",
             f"must be one of {list(ITERATIONS_MODES)}, got {e.iterations_mode!r}")
    if e.iterations_mode == "fixed":
        _require(1 <= e.fixed_iterations <= e.max_iterations, "evaluate.fixed_iterations",
                 f"must be in [1, evaluate.max_iterations = {e.max_iterations}] with iterations_mode=fixed, "
                 f"got {e.fixed_iterations}")
    else:
        _require(e.fixed_iterations == 0, "evaluate.fixed_iterations",
                 f"applies to iterations_mode=fixed only; must be 0 with {e.iterations_mode!r}, got {e.fixed_iterations}")
    if e.iterations_mode == "replay":
        _require((Path(e.replay_from) / "evaluate" / "summary.json").is_file(), "evaluate.replay_from",
                 f"must be a run folder holding evaluate/summary.json (iterations_mode=replay), got {e.replay_from!r}")
    else:
        _require(e.replay_from == "", "evaluate.replay_from",
                 f"applies to iterations_mode=replay only; must be empty with {e.iterations_mode!r}")
    from mqvae_jax.world.ensemble import PROPAGATIONS

    _require(e.propagation in PROPAGATIONS, "evaluate.propagation",
             f"must be one of {list(PROPAGATIONS)}, got {e.propagation!r}")
    _require(math.isfinite(e.disagreement_penalty) and e.disagreement_penalty >= 0, "evaluate.disagreement_penalty",
             f"must be finite and >= 0, got {e.disagreement_penalty}")
    if w.ensemble_size == 1:
        _require(e.propagation == "expectation", "evaluate.propagation",
                 f"applies to ensembles (world.ensemble_size > 1); one model must keep 'expectation', "
                 f"got {e.propagation!r}")
        _require(e.disagreement_penalty == 0, "evaluate.disagreement_penalty",
                 f"applies to ensembles (world.ensemble_size > 1); must be 0 with one model, "
                 f"got {e.disagreement_penalty}")
    _require(e.parallel_episodes >= 1, "evaluate.parallel_episodes", f"must be >= 1, got {e.parallel_episodes}")
    if e.parallel_episodes > 1:
        _require(cfg.task == "highway", "evaluate.parallel_episodes",
                 f"applies to highway only (stretch-reach runs its trials one at a time), got {e.parallel_episodes}")
        _require(e.iterations_mode in ("fixed", "replay", "calibrate"), "evaluate.parallel_episodes",
                 f"> 1 needs iterations_mode fixed, replay or calibrate (a batch of episodes has no per-episode "
                 f"real-time clock), got iterations_mode={e.iterations_mode!r}")
    if e.iterations_mode == "calibrate":
        _require(cfg.task == "highway", "evaluate.iterations_mode",
                 "calibrate applies to highway only (stretch-reach's trials are ordered by target height)")
        _require(1 <= e.calibration_episodes <= e.episodes, "evaluate.calibration_episodes",
                 f"must be in [1, evaluate.episodes = {e.episodes}] with iterations_mode=calibrate, "
                 f"got {e.calibration_episodes}")
    else:
        _require(e.calibration_episodes == 0, "evaluate.calibration_episodes",
                 f"applies to iterations_mode=calibrate only; must be 0 with {e.iterations_mode!r}, "
                 f"got {e.calibration_episodes}")
    _validate_plan_devices(cfg)
    _require(e.env_workers >= 0, "evaluate.env_workers", f"must be >= 0 (0: in this process), got {e.env_workers}")
    _require(e.env_workers == 0 or e.parallel_episodes > 1, "evaluate.env_workers",
             f"applies to evaluate.parallel_episodes > 1 only; must be 0 with one episode at a time, got {e.env_workers}")
    if cfg.task == "stretch-reach":
        _require(len(e.target_heights) > 0, "evaluate.target_heights", "needs at least one height")
        for h in e.target_heights:
            # The object is placed in z in [0.15, 0.45] m (paper, Experiment / Task).
            _require(0.15 <= h <= 0.45, "evaluate.target_heights", f"{h} m is outside the object range [0.15, 0.45] m")


def _finite_pos(v: float, key: str):
    _require(math.isfinite(v) and v > 0, key, f"must be finite and > 0, got {v}")
