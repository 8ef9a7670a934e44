"""The run config's machinery: the one ``--set`` parser, reading and writing ``config.json``,
validation, stage hashes and the seeds of every random stream.

A :class:`~mqvae_jax.experiment.schema.RunConfig` holds one section per stage, each the owning
layer's config (:mod:`mqvae_jax.experiment.schema`); :func:`mqvae_jax.experiment.presets.make_config`
builds a task's preset; :func:`apply_overrides` applies ``--set a.b=value`` strings, coerced by the
field's type; :func:`validate` rejects a bad config before any work starts, naming the key.

Each stage is skipped on rerun when :func:`stage_hash` (a hash of the config sections that stage
reads) and the fingerprints of its inputs are unchanged.

Override values: ``int``, ``float``, ``bool`` (true/false/1/0/yes/no), ``str``, and tuples written
as comma lists (``evaluate.target_heights=0.2,0.3``) or JSON lists. An empty tuple is ``[]``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.experiment.errors import ConfigError, field_error
from mqvae_jax.experiment.schema import (  # noqa: F401  (the schema, re-exported: config.RunConfig etc.)
    ITERATIONS_MODES, MASKINGS, METHODS, PRESET_NAMES, SECTIONS, STAGES, AnalyzeConfig, EvalConfig, MethodsConfig,
    ReportConfig, RunConfig, TrainStageConfig, WorldStageConfig, run_config, section_classes, task_of,
)
from mqvae_jax.experiment.validation import validate_run

#: Which config sections each stage reads (its hash covers these and the task / seed).
STAGE_SECTIONS = {
    "collect": ("collect",),
    "train-vae": ("train", "methods"),
    "analyze": ("analyze",),
    "train-world": ("world",),
    "evaluate": ("evaluate",),
    "report": ("report",),
}


# --------------------------------------------------------------------------- seeds

#: Every random stream of a run, by purpose, offset from the run's ``seed``: the one place seeds
#: are derived (the offsets are the ones every earlier run used, so results stay reproducible).
SEED_OFFSETS = {
    "collect": 0,  # + collect.seed: the dataset (collect.seed moves only the dataset, seed moves everything)
    "subsample": 0,  # the training subsample of train.max_train
    "vae": 0,  # + 1000 * method index + train.seed: the base seed of a method's train.num_seeds VAE seeds
    "analyze": 7,  # which test tuples are reconstructed (Fig. 7)
    # + combination index + 1000 * world-model seed index + 100000 * the VAE seed's place in the
    # closed loop (0: the median model) + world.seed: world-model init and data order
    "world": 100,
    "windows": 11,  # which test windows the H-step predictions show (Fig. 14)
    "evaluate": 500,  # targets / scenes of the closed-loop trials, the same for every policy
}


def run_seed(cfg: RunConfig, purpose: str, *, method_index: int = 0, combo_index: int = 0,
             world_seed: int = 0, vae_unit: int = 0) -> int:
    """The integer seed of ``purpose`` (a key of :data:`SEED_OFFSETS`) in run ``cfg``."""
    if purpose not in SEED_OFFSETS:
        raise KeyError(f"purpose: unknown seed purpose {purpose!r}; expected one of {sorted(SEED_OFFSETS)}")
    base = cfg.seed + SEED_OFFSETS[purpose]
    if purpose == "collect":
        return base + cfg.collect.seed
    if purpose == "vae":
        return base + 1000 * method_index + cfg.train.seed
    if purpose == "world":
        return base + combo_index + 1000 * world_seed + 100_000 * vae_unit + cfg.world.seed
    return base


# --------------------------------------------------------------------------- coercion


def to_dict(obj) -> dict:
    """Plain JSON-able dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(obj)))


def _as_list(key: str, value: Any) -> list:
    if isinstance(value, str):
        s = value.strip()
        if s.startswith("["):
            try:
                return json.loads(s)
            except json.JSONDecodeError as e:
                raise ConfigError(key, f"invalid JSON list {value!r} ({e})") from None
        return [] if s == "" else [v.strip() for v in s.strip("()").split(",") if v.strip()]
    if not isinstance(value, (list, tuple)):
        raise ConfigError(key, f"expected a list, got {value!r}")
    return list(value)


def _coerce_union(key: str, value: Any, tp) -> Any:
    args = typing.get_args(tp)
    if type(None) in args and (value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null"))):
        return None
    errors = []
    for alt in (a for a in args if a is not type(None)):
        try:
            return _coerce(key, value, alt)
        except ConfigError as e:
            errors.append(str(e).split(": ", 1)[1])
    raise ConfigError(key, " or ".join(errors))


def _coerce(key: str, value: Any, tp) -> Any:
    """Convert ``value`` (a Python value or an override string) to ``tp``; ConfigError if not."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(key, value, tp)
    if origin is tuple:
        (elem,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        return tuple(_coerce(f"{key}[{i}]", v, elem) for i, v in enumerate(_as_list(key, value)))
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


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _build(cls, kwargs: Mapping, key: str):
    """``cls(**kwargs)``; a rule its ``__post_init__`` enforces becomes a ConfigError on ``key.field``."""
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise field_error(key, e, cls) from None


def _section_from(cls, d: Mapping, key: str, base=None):
    """A config dataclass ``cls`` from a (possibly partial) dict, on top of ``base``'s values."""
    if not isinstance(d, Mapping):
        raise ConfigError(key, f"expected a section (mapping), got {d!r}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {} if base is None else {n: getattr(base, n) for n in names}
    for k, v in d.items():
        if k not in names:
            raise ConfigError(f"{key}.{k}" if key else k, f"unknown key; expected one of {sorted(names)}")
        sub = getattr(base, k, None) if base is not None else None
        tp = type(sub) if dataclasses.is_dataclass(sub) else hints[k]
        if dataclasses.is_dataclass(tp):
            kwargs[k] = _section_from(tp, v, f"{key}.{k}" if key else k, sub)
        else:
            kwargs[k] = _coerce(f"{key}.{k}" if key else k, v, tp)
    return _build(cls, kwargs, key)


def from_dict(d: Mapping, base: RunConfig | None = None) -> RunConfig:
    """A :class:`RunConfig` from a (possibly partial) nested dict, on top of ``base`` (default: the
    task's defaults, :func:`~mqvae_jax.experiment.schema.run_config`); unknown keys raise
    :class:`ConfigError` naming them."""
    if not isinstance(d, Mapping):
        raise ConfigError("config", f"expected a mapping of sections, got {type(d).__name__}")
    name = d.get("task", base.task if base is not None else None)
    if not isinstance(name, str):
        raise ConfigError("task", f"expected a task name, got {name!r}")
    if base is None or base.task != name:
        base = run_config(task_of(name))
    return _section_from(RunConfig, {k: v for k, v in d.items()}, "", base)


def merge(*parts: Mapping) -> dict:
    """Nested dicts merged left to right (later values win; sections merge key by key)."""
    out: dict = {}
    for p in parts:
        for k, v in p.items():
            out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def load_config(path) -> RunConfig:
    """Read a resolved config (``config.json`` of a run, or a file with a ``config`` key)."""
    d = json.loads(Path(path).read_text())
    if isinstance(d, Mapping) and isinstance(d.get("config"), Mapping):
        d = d["config"]
    return validate(from_dict(d))


def save_config(cfg: RunConfig, path, **extra) -> None:
    """Write the resolved config as JSON (with ``extra`` top-level fields such as overrides)."""
    payload = {**extra, "config": to_dict(cfg), "stage_hashes": {s: stage_hash(cfg, s) for s in STAGES}}
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True))


# --------------------------------------------------------------------------- overrides


def apply_overrides(cfg, overrides: Sequence[str], prefix: str = ""):
    """Apply ``a.b=value`` strings in order to a tree of config dataclasses (a :class:`RunConfig`,
    or any frozen one such as :class:`~mqvae_jax.core.losses.QVAEConfig`); returns a new tree. The
    one ``--set`` parser of the project: ``mqvae run`` and ``mqvae train`` both use it.

    Unknown keys, sections assigned a value, values of the wrong type and values a section's own
    rules refuse raise :class:`ConfigError` naming the key (``prefix`` is prepended to it).
    """
    for item in overrides:
        if "=" not in item:
            raise ConfigError(item, "override must look like section.key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        if isinstance(cfg, RunConfig) and parts == ["task"]:
            raise ConfigError("task", "is the command's TASK argument, not a --set key")
        cfg = _set_path(cfg, parts, value, prefix)
    return cfg


def _set_path(obj, parts: Sequence[str], value: str, prefix: str, done: Sequence[str] = ()):
    """``obj`` with the field at ``parts`` set to ``value`` (coerced to the field's type), rebuilt
    with :func:`dataclasses.replace` so frozen dataclasses work too."""
    p, here = parts[0], prefix + ".".join([*done, parts[0]])
    names = {f.name for f in dataclasses.fields(obj)}
    if p not in names:
        raise ConfigError(here, f"unknown key; expected one of {sorted(names)}")
    cur = getattr(obj, p)
    tp = type(cur) if dataclasses.is_dataclass(cur) else _hints(type(obj))[p]
    section = prefix + ".".join(done)
    if len(parts) == 1:
        if dataclasses.is_dataclass(tp):
            sub = sorted(f.name for f in dataclasses.fields(tp))
            raise ConfigError(here, f"is a section; set one of its keys {sub}")
        new = _coerce(here, value, tp)
    elif not dataclasses.is_dataclass(tp):
        raise ConfigError(here, f"is a value, not a section (cannot set {'.'.join(parts)})")
    else:
        new = _set_path(cur, parts[1:], value, prefix, [*done, p])
    try:
        return dataclasses.replace(obj, **{p: new})
    except ValueError as e:
        raise field_error(section, e, type(obj)) from None


def copy_config(cfg: RunConfig) -> RunConfig:
    return copy.deepcopy(cfg)


# --------------------------------------------------------------------------- validation


def validate(cfg: RunConfig) -> RunConfig:
    """Every section's own rules, then the rules across sections
    (:mod:`mqvae_jax.experiment.validation`); raise :class:`ConfigError` naming the first bad key.
    Returns ``cfg``."""
    return validate_run(cfg)


# --------------------------------------------------------------------------- hashing

#: The keys each section had before the sections became the layers' own configs: a stage's hash
#: covers these (with these values where a task's section no longer has them) and, of the keys
#: added since, the ones set away from their default, so the runs made before keep their hashes.
LEGACY_KEYS = {
    "collect": {"preset": "quick", "sizes": [], "seed": 0, "explore_prob": 0.0, "random_goal_prob": 0.0,
                "workers": 0, "camera_exposure": 1.0, "camera_light_jitter": 0.0, "camera_sensor_noise": 0.0},
    "train": dict.fromkeys(("methods", "num_seeds", "epochs", "batch_size", "learning_rate", "latent_dim", "k_dof",
                            "checkpoint_every", "keep_checkpoints", "max_train", "compute_dtype", "vec_standardize",
                            "workers")),
    "analyze": dict.fromkeys(("threshold", "num_recon", "split", "batch_size", "probe", "probe_mlp_steps",
                              "probe_seeds", "minimal_max_loss", "minimal_steps")),
    "world": dict.fromkeys(("maskings", "dyn_hidden", "rew_hidden", "dyn_lr", "rew_lr", "batch_size", "epochs",
                            "predict_delta", "horizon", "num_pred", "num_seeds", "ensemble_size", "standardize_input",
                            "nll_beta", "workers")),
    "evaluate": {**dict.fromkeys(("combos", "budget_s", "budget_scale", "cpu_constrained", "num_candidates",
                                  "horizon", "max_iterations", "elite_ratio", "smoothing", "init_std", "max_steps",
                                  "iterations_mode", "fixed_iterations", "replay_from", "propagation",
                                  "disagreement_penalty", "parallel_episodes", "env_workers", "calibration_episodes",
                                  "plan_devices")),
                 "target_heights": [0.2, 0.3, 0.4], "trials": 5, "episodes": 300},
    "methods": dict.fromkeys(("q", "q_c", "zeta", "beta", "gamma")),
    "report": dict.fromkeys(("dpi",)),
}
#: Of those, the ones that were left out of the hash at these defaults already.
_LATER_FIELDS = {
    "train": {"compute_dtype": "float32", "vec_standardize": False, "workers": 0},
    "analyze": {"probe": True, "probe_mlp_steps": 1500, "probe_seeds": 0, "minimal_max_loss": 0.005,
                "minimal_steps": 3000},
    "collect": {"camera_exposure": 1.0, "camera_light_jitter": 0.0, "camera_sensor_noise": 0.0,
                "random_goal_prob": 0.0},
    "evaluate": {"budget_scale": 1.0, "iterations_mode": "budget", "fixed_iterations": 0, "replay_from": "",
                 "propagation": "expectation", "disagreement_penalty": 0.0, "parallel_episodes": 1, "env_workers": 0,
                 "calibration_episodes": 0, "plan_devices": 1},
    "world": {"ensemble_size": 1, "standardize_input": False, "nll_beta": 0.0, "workers": 0},
}
#: Of those, the ones added after the report's hash came to cover the whole config (``all``):
#: at their default they stay out of ``all`` too (the earlier ones are in it, as they were).
_LATER_REPORT_FIELDS = {"world": ("ensemble_size", "standardize_input", "nll_beta", "workers"),
                        "train": ("workers",),
                        "evaluate": ("propagation", "disagreement_penalty", "parallel_episodes", "env_workers",
                                     "calibration_episodes", "plan_devices"),
                        "collect": ("random_goal_prob",)}


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def _legacy_value(v):
    """A value as the legacy schema held it: a per-component tuple of equal values (the CEM's
    ``init_std`` broadcast over the action) is the scalar it was written as."""
    if isinstance(v, list) and v and all(isinstance(x, float) for x in v) and len(set(v)) == 1:
        return v[0]
    return v


def _section_view(sec: str, values: dict, defaults: dict) -> dict:
    """A section as its stage hash sees it (see :data:`LEGACY_KEYS`)."""
    legacy = LEGACY_KEYS.get(sec)
    if legacy is None:
        return values
    out = {}
    for k, old in legacy.items():
        if k in values:
            out[k] = _legacy_value(values[k]) if sec == "evaluate" and k == "init_std" else values[k]
        elif old is not None:
            out[k] = old  # a key the task's section no longer has, at the value every run had
    out.update({k: v for k, v in values.items() if k not in legacy and v != defaults.get(k)})
    return out


def _hash_view(cfg: RunConfig) -> dict:
    """The config dict every stage hash is taken from."""
    d = to_dict(cfg)
    defaults = to_dict(run_config(task_of(cfg.task)))
    out = {k: d[k] for k in ("task", "preset", "seed", "label")}
    for sec in SECTIONS:
        if sec == "methods":
            out[sec] = {m: _section_view("methods", d[sec][m], defaults[sec][m]) for m in d[sec]}
        else:
            out[sec] = _section_view(sec, d[sec], defaults[sec])
    return out


def stage_config(cfg: RunConfig, stage: str) -> dict:
    """The part of ``cfg`` that ``stage`` reads (what its hash covers)."""
    if stage not in STAGE_SECTIONS:
        raise ConfigError("stage", f"unknown stage {stage!r}; expected one of {list(STAGES)}")
    d = _hash_view(cfg)
    out = {"task": d["task"], "seed": d["seed"]}
    for sec in STAGE_SECTIONS[stage]:
        out[sec] = d[sec]
    for sec, defaults in _LATER_FIELDS.items():
        # fields added after runs were made: at their default they stay out of the hash
        if isinstance(out.get(sec), dict):
            out[sec] = {k: v for k, v in out[sec].items() if not (k in defaults and v == defaults[k])}
    if isinstance(out.get("collect"), dict):
        # what does not change the data (how many processes collect, tested) is left out, so a
        # collection resumes across calls with any value
        out["collect"] = {k: v for k, v in out["collect"].items() if k not in ("workers", *cfg.collect.NOT_HASHED)}
    if isinstance(out.get("evaluate"), dict):
        # nor how many processes step the evaluation's simulators
        out["evaluate"] = {k: v for k, v in out["evaluate"].items() if k != "env_workers"}
    for sec in ("train", "world"):
        # nor how many processes train the methods / combinations (mqvae_jax.experiment.parallel)
        if isinstance(out.get(sec), dict):
            out[sec] = {k: v for k, v in out[sec].items() if k != "workers"}
    if stage in ("analyze", "train-world") and cfg.evaluate.vae_seeds != 1:
        # how many VAE seeds get a mask and world models (at the default 1, out of the hash)
        out["vae_seeds"] = cfg.evaluate.vae_seeds
    if stage == "train-vae":
        # Only the trained methods' hyperparameters matter.
        out["methods"] = {m: d["methods"][m] for m in cfg.train.methods}
    if stage == "report":
        # The report prints the run's label / preset and the settings table.
        full = copy.deepcopy(d)
        for sec, names in _LATER_REPORT_FIELDS.items():
            for k in names:
                if k in full[sec] and full[sec][k] == _LATER_FIELDS[sec][k]:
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
