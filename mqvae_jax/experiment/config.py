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
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

TASKS = ("stretch-reach", "highway")
PRESET_NAMES = ("tiny", "quick", "paper", "paper-exact")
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


def validate(cfg: RunConfig) -> RunConfig:
    """Check every rule (:mod:`mqvae_jax.experiment.validation`); raise :class:`ConfigError`
    naming the first bad key. Returns ``cfg``."""
    from mqvae_jax.experiment.validation import validate_config

    return validate_config(cfg)


# --------------------------------------------------------------------------- hashing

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
    for sec in ("train", "world"):
        # nor how many processes train the methods / combinations (mqvae_jax.experiment.parallel)
        if isinstance(out.get(sec), dict):
            out[sec] = {k: v for k, v in out[sec].items() if k != "workers"}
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
