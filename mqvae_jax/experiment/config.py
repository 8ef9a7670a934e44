"""The typed configuration of one pipeline run (``mqvae run TASK --preset P``).

A :class:`RunConfig` holds one dataclass per stage (``collect``, ``train``, ``analyze``,
``world``, ``evaluate``, ``report``) plus the q-VAE hyperparameters of every method
(``methods.<method>``, Tables comp_highway / comp_stretch). :func:`mqvae_jax.experiment.presets.make_config` builds the
preset for a task (``tiny`` for tests, ``quick`` for a 2-core CPU in minutes, ``paper`` for
the paper's settings); :func:`apply_overrides` applies ``--set a.b=value`` strings with type
checking; :func:`validate` rejects a bad config before any work starts, naming the key.

Each stage is skipped on rerun when :func:`stage_hash` (a hash of the config sections that
stage reads) and the fingerprints of its inputs are unchanged.

Override values: ``int``, ``float``, ``bool`` (true/false/1/0/yes/no), ``str``, and tuples
written as comma lists (``evaluate.target_heights=0.2,0.3``) or JSON lists. An empty tuple is
``[]``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

TASKS = ("stretch-reach", "highway")
PRESET_NAMES = ("tiny", "quick", "paper")
METHODS = ("vae", "beta_vae", "qvae")
MASKINGS = ("masked", "unmasked")
STAGES = ("collect", "train-vae", "analyze", "train-world", "evaluate", "report")
#: Which config sections each stage reads (its hash covers these and the task / seed).
STAGE_SECTIONS = {
    "collect": ("collect",),
    "train-vae": ("train", "methods"),
    "analyze": ("analyze",),
    "train-world": ("world",),
    "evaluate": ("evaluate",),
    "report": ("report",),
}


class ConfigError(ValueError):
    """An invalid run config; ``key`` is the dotted name of the offending field."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}")


from mqvae_jax.experiment.schema import (  # noqa: E402,F401  (the schema, re-exported: config.RunConfig etc.)
    ITERATIONS_MODES, AnalyzeConfig, CollectConfig, EvalConfig, MethodConfig, MethodsConfig, ReportConfig, RunConfig,
    TrainStageConfig, WorldStageConfig,
)


# --------------------------------------------------------------------------- seeds

#: Every random stream of a run, by purpose, offset from the run's ``seed``: the one place seeds
#: are derived (the offsets are the ones every earlier run used, so results stay reproducible).
SEED_OFFSETS = {
    "collect": 0,  # + collect.seed: the dataset (collect.seed moves only the dataset, seed moves everything)
    "subsample": 0,  # the training subsample of train.max_train
    "vae": 0,  # + 1000 * method index: the base seed of a method's train.num_seeds VAE seeds
    "analyze": 7,  # which test tuples are reconstructed (Fig. sim_recon)
    "world": 100,  # + combination index + 1000 * world-model seed index: world-model init and data order
    "windows": 11,  # which test windows the H-step predictions show (Fig. exp_pred)
    "evaluate": 500,  # targets / scenes of the closed-loop trials, the same for every policy
}


def run_seed(cfg: "RunConfig", purpose: str, *, method_index: int = 0, combo_index: int = 0,
             world_seed: int = 0) -> int:
    """The integer seed of ``purpose`` (a key of :data:`SEED_OFFSETS`) in run ``cfg``."""
    if purpose not in SEED_OFFSETS:
        raise KeyError(f"purpose: unknown seed purpose {purpose!r}; expected one of {sorted(SEED_OFFSETS)}")
    base = cfg.seed + SEED_OFFSETS[purpose]
    if purpose == "collect":
        return base + cfg.collect.seed
    if purpose == "vae":
        return base + 1000 * method_index
    if purpose == "world":
        return base + combo_index + 1000 * world_seed
    return base


# --------------------------------------------------------------------------- dict round trip


def to_dict(obj) -> dict:
    """Plain JSON-able dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(obj)))


def _type_hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _coerce(key: str, value: Any, tp) -> Any:
    """Convert ``value`` (a Python value or an override string) to ``tp``; ConfigError if not."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp):
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null")):
            return None
        (inner,) = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(key, value, inner)
    if origin is tuple:
        (elem,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        if isinstance(value, str):
            s = value.strip()
            if s.startswith("["):
                try:
                    value = json.loads(s)
                except json.JSONDecodeError as e:
                    raise ConfigError(key, f"invalid JSON list {value!r} ({e})") from None
            else:
                value = [] if s == "" else [v.strip() for v in s.strip("()").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list of {elem.__name__}, got {value!r}")
        return tuple(_coerce(f"{key}[{i}]", v, elem) for i, v in enumerate(value))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.strip().lower() in ("false", "0", "no", "off"):
            return False
        raise ConfigError(key, f"expected a bool (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(key, f"expected an int, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                pass
        raise ConfigError(key, f"expected an int, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(key, f"expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value.strip())
            except ValueError:
                pass
        raise ConfigError(key, f"expected a number, got {value!r}")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"{key}: unsupported config field type {tp}")


def from_dict(d: Mapping, cls=RunConfig, prefix: str = ""):
    """Build ``cls`` from a (possibly partial) nested dict; unknown keys raise ConfigError."""
    hints = _type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if k not in names:
            raise ConfigError(key, f"unknown key; expected one of {sorted(names)}")
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            if not isinstance(v, Mapping):
                raise ConfigError(key, f"expected a section (mapping), got {v!r}")
            kwargs[k] = from_dict(v, tp, prefix=f"{key}.")
        else:
            kwargs[k] = _coerce(key, v, tp)
    return cls(**kwargs)


def load_config(path) -> RunConfig:
    """Read a resolved config (``config.json`` of a run, or a file with a ``config`` key)."""
    d = json.loads(Path(path).read_text())
    if "config" in d and isinstance(d["config"], Mapping):
        d = d["config"]
    return validate(from_dict(d))


def save_config(cfg: RunConfig, path, **extra) -> None:
    """Write the resolved config as JSON (with ``extra`` top-level fields such as overrides)."""
    from mqvae_jax.core.data import atomic_write_text

    payload = {**extra, "config": to_dict(cfg), "stage_hashes": {s: stage_hash(cfg, s) for s in STAGES}}
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True))


# --------------------------------------------------------------------------- overrides


def apply_overrides(cfg, overrides: Sequence[str], prefix: str = ""):
    """Apply ``a.b=value`` strings in order to a tree of config dataclasses (a :class:`RunConfig`,
    or a frozen one such as :class:`~mqvae_jax.core.losses.QVAEConfig`); returns a new tree, ``cfg``
    is not changed. The one ``--set`` parser of the project: ``mqvae run`` and ``mqvae train``
    both use it.

    Unknown keys, sections assigned a value and values of the wrong type raise
    :class:`ConfigError` naming the key (``prefix`` is prepended to it in messages).
    """
    cfg = copy.deepcopy(cfg)  # sections the overrides do not touch must not be shared with the input
    for item in overrides:
        if "=" not in item:
            raise ConfigError(item, "override must look like section.key=value")
        key, value = item.split("=", 1)
        cfg = _set_path(cfg, key.strip().split("."), value, prefix)
    return cfg


def _set_path(obj, parts: Sequence[str], value: str, prefix: str, done: Sequence[str] = ()):
    """``obj`` with the field at ``parts`` set to ``value`` (coerced to the field's type), rebuilt
    with :func:`dataclasses.replace` so frozen dataclasses work too."""
    p, here = parts[0], prefix + ".".join([*done, parts[0]])
    names = {f.name for f in dataclasses.fields(obj)}
    if p not in names:
        raise ConfigError(here, f"unknown key; expected one of {sorted(names)}")
    tp = _type_hints(type(obj))[p]
    if len(parts) == 1:
        if dataclasses.is_dataclass(tp):
            sub = sorted(f.name for f in dataclasses.fields(tp))
            raise ConfigError(here, f"is a section; set one of its keys {sub}")
        return dataclasses.replace(obj, **{p: _coerce(here, value, tp)})
    if not dataclasses.is_dataclass(tp):
        raise ConfigError(here, f"is a value, not a section (cannot set {'.'.join(parts)})")
    return dataclasses.replace(obj, **{p: _set_path(getattr(obj, p), parts[1:], value, prefix, [*done, p])})


def copy_config(cfg: RunConfig) -> RunConfig:
    return from_dict(to_dict(cfg))


# --------------------------------------------------------------------------- validation


def _require(cond: bool, key: str, message: str):
    if not cond:
        raise ConfigError(key, message)


def validate(cfg: RunConfig) -> RunConfig:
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
    _require(w.ensemble_size >= 1, "world.ensemble_size",
             f"must be >= 1 (1: one model, the paper), got {w.ensemble_size}")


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


# --------------------------------------------------------------------------- hashing

_LATER_FIELDS = {
    "train": {"compute_dtype": "float32", "vec_standardize": False},
    "analyze": {"probe": True, "probe_mlp_steps": 1500, "probe_seeds": 0, "minimal_max_loss": 0.005,
                "minimal_steps": 3000},
    "collect": {"camera_exposure": 1.0, "camera_light_jitter": 0.0, "camera_sensor_noise": 0.0,
                "random_goal_prob": 0.0},
    "evaluate": {"budget_scale": 1.0, "iterations_mode": "budget", "fixed_iterations": 0, "replay_from": "",
                 "propagation": "expectation", "disagreement_penalty": 0.0, "parallel_episodes": 1, "env_workers": 0,
                 "calibration_episodes": 0},
    "world": {"ensemble_size": 1, "standardize_input": False},
}
#: Of those, the ones added after the report's hash came to cover the whole config (``all``):
#: at their default they stay out of ``all`` too (the earlier ones are in it, as they were).
_LATER_REPORT_FIELDS = {"world": ("ensemble_size", "standardize_input"),
                        "evaluate": ("propagation", "disagreement_penalty", "parallel_episodes", "env_workers",
                                     "calibration_episodes"),
                        "collect": ("random_goal_prob",)}


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def stage_config(cfg: RunConfig, stage: str) -> dict:
    """The part of ``cfg`` that ``stage`` reads (what its hash covers)."""
    if stage not in STAGE_SECTIONS:
        raise ConfigError("stage", f"unknown stage {stage!r}; expected one of {list(STAGES)}")
    d = to_dict(cfg)
    out = {"task": d["task"], "seed": d["seed"]}
    for sec in STAGE_SECTIONS[stage]:
        out[sec] = d[sec]
    for sec, defaults in _LATER_FIELDS.items():
        # fields added after runs were made: at their default they stay out of the hash, so
        # those runs keep their hashes
        if isinstance(out.get(sec), dict):
            out[sec] = {k: v for k, v in out[sec].items() if not (k in defaults and v == defaults[k])}
    if isinstance(out.get("collect"), dict):
        # how many processes collect does not change the data (tested), so a collection
        # resumes across calls with any value
        out["collect"] = {k: v for k, v in out["collect"].items() if k != "workers"}
    if isinstance(out.get("evaluate"), dict):
        # nor how many processes step the evaluation's simulators
        out["evaluate"] = {k: v for k, v in out["evaluate"].items() if k != "env_workers"}
    if stage == "train-vae":
        # Only the trained methods' hyperparameters matter.
        out["methods"] = {m: d["methods"][m] for m in cfg.train.methods}
    if stage == "report":
        # The report prints the run's label / preset and the settings table.
        full = copy.deepcopy(d)
        for sec, names in _LATER_REPORT_FIELDS.items():
            for k in names:
                if full[sec].get(k) == _LATER_FIELDS[sec][k]:
                    del full[sec][k]
        out["label"], out["preset"], out["all"] = d["label"], d["preset"], full
    return out


def stage_hash(cfg: RunConfig, stage: str) -> str:
    """16-hex-digit hash of :func:`stage_config`."""
    return _digest(stage_config(cfg, stage))


def diff_from(cfg: RunConfig, reference: RunConfig) -> list[tuple[str, Any, Any]]:
    """``[(key, value, reference_value)]`` for every leaf that differs (for the report's
    "settings vs paper" table)."""
    out = []

    def walk(a, b, prefix):
        for k in a:
            key = f"{prefix}{k}"
            if isinstance(a[k], dict):
                walk(a[k], b.get(k, {}), f"{key}.")
            elif a[k] != b.get(k):
                out.append((key, a[k], b.get(k)))

    walk(to_dict(cfg), to_dict(reference), "")
    return out
