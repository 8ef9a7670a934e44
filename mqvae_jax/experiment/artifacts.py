"""Reading a run folder's artifacts: one loader per kind of file, each naming the file and the rule
it breaks in the project's own error, never a library traceback (``BadZipFile``,
``JSONDecodeError``, a ``KeyError`` or ``TypeError`` on a malformed field).

* JSON records (summaries, analyses, episodes): :func:`read_record`, and the typed loaders
  (:func:`load_train_summary`, :func:`load_analysis_record`, :func:`load_world_summary`,
  :func:`load_episodes`, :func:`load_evaluate_summary`) that check the fields their readers use;
  :class:`StageError` (exit code 6);
* ``.npz`` arrays (latents, test evaluations, reconstructions): :func:`load_arrays`,
  :func:`load_latents`; :class:`StageError`;
* the dataset's ``meta.json``: :func:`load_dataset_meta`; :class:`DatasetError` (exit code 3);
* ``stage.json``: :func:`read_stage_record`, whose output paths must be relative and inside the
  stage's folder; :class:`StageError`;
* ``EXPORT.json`` of an exported run folder (:mod:`mqvae_jax.experiment.export`): :func:`read_export`;
* ``config.json``: :func:`load_run_config`, a mapping whose config equals its preset + overrides;
  :class:`ConfigError` (exit code 2).

The pipeline compares every recorded output with its sha256 before a stage reads it
(:func:`mqvae_jax.experiment.records.stage_status`), so these checks catch what the manifest
cannot: a file written by an older version, or read outside a stage.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Any, Mapping

import numpy as np

from mqvae_jax.core.data import SPLITS, DatasetError, load_meta
from mqvae_jax.experiment.config import (
    LEGACY_KEYS,
    apply_overrides,
    diff_from,
    from_dict,
    validate,
)
from mqvae_jax.experiment.errors import ConfigError, StageError
from mqvae_jax.experiment.presets import make_config
from mqvae_jax.experiment.schema import (
    PRESET_NAMES,
    RunConfig,
    section_classes,
    task_of,
)

STAGE_FILE = "stage.json"
EXPORT_FILE = "EXPORT.json"
CONFIG_FILE = "config.json"

_KINDS = {"int": (int,), "number": (int, float), "str": (str,), "list": (list,), "mapping": (dict,),
          "bool": (bool,)}
_WORDS = {"int": "an integer", "number": "a number", "str": "a string", "list": "a list", "mapping": "an object",
          "bool": "true or false"}
_REQUIRED = object()
_SHA256 = re.compile(r"[0-9a-f]{64}")


def expect(value, kind: str, path, key: str, error=StageError, nullable: bool = False):
    """``value`` when it is of ``kind`` (a key of :data:`_KINDS`; a bool is no number), else
    ``error("PATH: KEY: expected ..., got ...")``."""
    if value is None and nullable:
        return None
    ok = isinstance(value, _KINDS[kind]) and not (kind in ("int", "number") and isinstance(value, bool))
    if not ok:
        shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
        raise error(f"{path}: {key}: expected {_WORDS[kind]}{' or null' if nullable else ''}, got {shown}")
    return value


def entry(rec: Mapping, key: str, kind: str, path, *, default=_REQUIRED, nullable: bool = False, error=StageError):
    """``rec[key]`` checked by :func:`expect`; a missing key is ``default`` or, without one, an error."""
    if key not in rec:
        if default is _REQUIRED:
            raise error(f"{path}: no {key!r} entry; it was altered or written by another version: rerun the "
                        f"stage that wrote it")
        return default
    return expect(rec[key], kind, path, key, error, nullable)


def read_record(path, *, optional: bool = False, error=StageError) -> dict | None:
    """The JSON object in ``path`` (None for a missing file when ``optional``)."""
    path = Path(path)
    if not path.is_file():
        if optional:
            return None
        raise error(f"{path}: missing; rerun the stage that writes it")
    try:
        rec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path}: not valid JSON ({e}); it was altered or cut: rerun the stage that wrote it") from None
    except OSError as e:
        raise error(f"{path}: cannot be read ({e.strerror})") from None
    if not isinstance(rec, dict):
        raise error(f"{path}: expected a JSON object, got {type(rec).__name__}; rerun the stage that wrote it")
    return rec


def load_arrays(path, keys=(), *, optional: bool = False) -> dict | None:
    """The arrays of the ``.npz`` file ``path`` (never pickles), each of ``keys`` required."""
    path = Path(path)
    if not path.is_file():
        if optional:
            return None
        raise StageError(f"{path}: missing; rerun the stage that writes it")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError) as e:
        raise StageError(f"{path}: not a readable .npz file ({e}); rerun the stage that wrote it") from None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise StageError(f"{path}: no array {missing[0]!r} (it holds {sorted(arrays)}); rerun the stage that wrote it")
    return arrays


def load_latents(path) -> dict:
    """analyze's ``latents.npz``: the encoder means of every split and ``z_fill``."""
    keys = [f"{s}_{w}z_mean" for s in SPLITS for w in ("", "next_")] + ["z_fill"]
    return load_arrays(path, keys)


def load_dataset_meta(folder) -> dict:
    """The dataset's ``meta.json`` (:func:`mqvae_jax.core.data.load_meta`) with its ``sizes``
    (split -> tuples) and ``state_names`` checked; :class:`DatasetError` names the field."""
    meta = load_meta(folder)
    p = Path(folder) / "meta.json"
    if not isinstance(meta, dict):
        raise DatasetError(f"{p}: expected a JSON object, got {type(meta).__name__}")
    sizes = entry(meta, "sizes", "mapping", p, default={}, nullable=True, error=DatasetError) or {}
    for split, n in sizes.items():
        if expect(n, "int", p, f"sizes.{split}", DatasetError) < 0:
            raise DatasetError(f"{p}: sizes.{split}: must be >= 0, got {n}")
    names = entry(meta, "state_names", "list", p, default=[], nullable=True, error=DatasetError) or []
    for i, n in enumerate(names):
        expect(n, "str", p, f"state_names[{i}]", DatasetError)
    return meta


def _int_list(rec, key, path, default=_REQUIRED) -> list:
    vals = entry(rec, key, "list", path, default=default)
    for i, v in enumerate(vals or []):
        expect(v, "int", path, f"{key}[{i}]")
    return vals


def _records(rec, key, path, default=_REQUIRED) -> list:
    vals = entry(rec, key, "list", path, default=default)
    for i, v in enumerate(vals or []):
        expect(v, "mapping", path, f"{key}[{i}]")
    return vals


def load_train_summary(path, optional: bool = False) -> dict | None:
    """train-vae's ``<method>/summary.json``: ``median_seed`` (int or null), ``seeds``, ``diverged``."""
    rec = read_record(path, optional=optional)
    if rec is None:
        return None
    entry(rec, "median_seed", "int", path, nullable=True)
    _int_list(rec, "seeds", path, default=[])
    for i, d in enumerate(_records(rec, "diverged", path, default=[])):
        expect(d.get("seed"), "int", path, f"diverged[{i}].seed")
    return rec


def load_analysis_record(path) -> dict:
    """analyze's ``analysis.json``: the ``mask`` (one bool per latent dim), its ``threshold``."""
    rec = read_record(path)
    mask = entry(rec, "mask", "list", path)
    for i, v in enumerate(mask):
        expect(v, "bool", path, f"mask[{i}]")
    entry(rec, "threshold", "number", path)
    _int_list(rec, "closed_loop_seeds", path, default=[])
    return rec


def load_world_summary(path, optional: bool = True) -> dict | None:
    """train-world's ``<combo>/summary.json``: ``world_seeds`` (each with its ``seed_index``),
    ``vae_units``, ``skipped``."""
    rec = read_record(path, optional=optional)
    if rec is None:
        return None
    for ws in _records(rec, "world_seeds", path, default=[]):
        entry(ws, "seed_index", "int", path)
    for u in _records(rec, "vae_units", path, default=[]):
        entry(u, "vae_seed", "int", path, nullable=True)
        for ws in _records(u, "world_seeds", path, default=[]):
            entry(ws, "seed_index", "int", path)
    entry(rec, "skipped", "str", path, default=None, nullable=True)
    return rec


def load_episodes(path, optional: bool = False) -> dict | None:
    """evaluate's ``<combo>/episodes.json`` (and a resume marker): its ``records``."""
    rec = read_record(path, optional=optional)
    if rec is not None:
        _records(rec, "records", path)
    return rec


def load_evaluate_summary(path, optional: bool = True) -> dict | None:
    """evaluate's ``summary.json``: ``combos`` (name -> summary)."""
    rec = read_record(path, optional=optional)
    if rec is not None:
        for name, summ in entry(rec, "combos", "mapping", path, default={}).items():
            expect(summ, "mapping", path, f"combos.{name}")
    return rec


def confined(rel: str) -> bool:
    """``rel`` is a relative POSIX path that stays inside its folder (no ``..``, no root)."""
    p = PurePosixPath(rel)
    return bool(rel) and not p.is_absolute() and "\\" not in rel and ".." not in p.parts and p.parts[:1] != ("",)


def read_stage_record(root, stage: str) -> dict | None:
    """``ROOT/<stage>/stage.json`` checked (None when the stage never completed): its hashes, its
    inputs and an output manifest whose paths are relative and inside the stage folder."""
    path = Path(root) / stage / STAGE_FILE
    if not path.exists():
        return None
    fix = f"`mqvae {stage} --out {root} --force` reruns the stage"
    err = lambda m: StageError(f"{m}; {fix}")
    rec = read_record(path, error=err)
    entry(rec, "config_hash", "str", path, error=err)
    entry(rec, "fingerprint", "str", path, error=err)
    for dep, fp in entry(rec, "inputs", "mapping", path, default={}, error=err).items():
        expect(fp, "str", path, f"inputs.{dep}", err)
    for rel, info in entry(rec, "outputs", "mapping", path, error=err).items():
        if not confined(rel):
            raise err(f"{path}: output entry {rel!r} is not a relative path inside {stage}/")
        expect(info, "mapping", path, f"outputs.{rel}", err)
        entry(info, "size", "int", path, error=err)
        if not _SHA256.fullmatch(str(entry(info, "sha256", "str", path, error=err))):
            raise err(f"{path}: outputs.{rel}.sha256: not a sha256 digest")
    if "config" in rec:
        expect(rec["config"], "mapping", path, "config", err)
    return rec


def read_export(root) -> dict | None:
    """``ROOT/EXPORT.json`` of an exported run folder (None for a full one): ``source`` and
    ``left_out`` (run-relative path -> ``{size, sha256}`` as its stage recorded it)."""
    path = Path(root) / EXPORT_FILE
    if not path.exists():
        return None
    rec = read_record(path)
    entry(rec, "source", "str", path)
    for rel, info in entry(rec, "left_out", "mapping", path).items():
        if not confined(rel):
            raise StageError(f"{path}: left_out entry {rel!r} is not a relative path inside the run folder")
        expect(info, "mapping", path, f"left_out.{rel}")
        entry(info, "size", "int", path)
        entry(info, "sha256", "str", path)
    return rec


# --------------------------------------------------------------------------- config.json


def _config_fields(path: Path, d) -> tuple[str, str, list[str], Mapping]:
    """``(task, preset, overrides, config)`` of a ``config.json``'s JSON value, shape-checked."""
    err = lambda m: ConfigError(str(path), m)
    if not isinstance(d, dict):
        raise err(f"expected a JSON object with task, preset, overrides and config, got {type(d).__name__}; "
                  "the file was altered: give TASK and --preset, or delete the run folder")
    for key in ("task", "preset", "config"):
        if key not in d:
            raise err(f"no {key!r} key; the file was altered: give TASK and --preset, or delete the run folder")
    task = d["task"]
    if not isinstance(task, str):
        raise err(f"task: expected a task name, got {task!r}")
    try:
        task_of(task)
    except ConfigError as e:
        raise err(str(e)) from None
    preset = d["preset"]
    if preset not in PRESET_NAMES:
        raise err(f"preset: unknown preset {preset!r}; expected one of {list(PRESET_NAMES)}")
    overrides = d.get("overrides", [])
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise err(f"overrides: expected a list of KEY=VALUE strings, got {overrides!r}")
    if not isinstance(d["config"], dict):
        raise err(f"config: expected an object of sections, got {type(d['config']).__name__}")
    return task, preset, list(overrides), d["config"]


def _without_legacy(raw: Mapping, task: str) -> dict:
    """``raw`` without the keys a section no longer has that hold the value every run had
    (:data:`mqvae_jax.experiment.config.LEGACY_KEYS`: the stage hashes count them at that value,
    so an old run folder loads unchanged)."""
    classes = section_classes(task_of(task))
    out = dict(raw)
    for sec, legacy in LEGACY_KEYS.items():
        if sec not in classes or not isinstance(raw.get(sec), Mapping) or not dataclasses.is_dataclass(classes[sec]):
            continue
        names = {f.name for f in dataclasses.fields(classes[sec])}
        out[sec] = {k: v for k, v in raw[sec].items()
                    if k in names or legacy.get(k) is None or json.dumps(v) != json.dumps(legacy[k])}
    return out


def _saved_config(path: Path, raw: Mapping, expected: RunConfig) -> RunConfig:
    """The saved config section on top of ``expected`` (a key it lacks keeps the preset's value)."""
    try:
        return validate(from_dict(_without_legacy(raw, expected.task), base=expected))
    except ConfigError as e:
        if "unknown key" in str(e):
            raise ConfigError(str(path), f"config.{e.key}: a key task {expected.task} no longer has; delete it "
                                         "from the file to keep the run (its stages rerun only if the key was not "
                                         "at its old default), or start a new run folder") from None
        raise ConfigError(str(path), f"config.{e}") from None


def override_text(key: str, v: Any) -> str:
    """``key=value`` as ``--set`` parses it back to ``v`` (bools lower case, lists as comma lists
    or JSON)."""
    if isinstance(v, bool):
        text = str(v).lower()
    elif isinstance(v, (list, tuple)):
        plain = v and all(isinstance(x, (int, float, str)) and "," not in str(x) for x in v)
        text = ",".join(map(str, v)) if plain else json.dumps(v)
    else:
        text = "none" if v is None else str(v)
    return f"{key}={text}"


def load_run_config(out) -> tuple[RunConfig, str, str, list[str]]:
    """``(cfg, task, preset, overrides)`` of ``OUT/config.json``: a mapping with a ``config``
    mapping, a known task and preset, a config that validates and equals its preset + overrides
    (the file records the config, it is not a place to change it: a differing key is refused,
    never rewritten). :class:`ConfigError` names the file and the first bad key."""
    path = Path(out) / CONFIG_FILE
    if not path.is_file():
        raise ConfigError(str(path), "missing: not a run folder (each mqvae command on a run folder writes it)")
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise ConfigError(str(path), f"cannot be read ({e.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(str(path), f"not valid JSON ({e}); give TASK and --preset, or delete the run "
                                     "folder") from None
    task, preset, overrides, raw = _config_fields(path, d)
    if raw.get("task", task) != task:
        raise ConfigError(str(path), f"config.task is {raw['task']!r} but task is {task!r}")
    try:
        expected = validate(apply_overrides(make_config(task, preset), overrides))
    except ConfigError as e:
        raise ConfigError(str(path), f"overrides: {e}") from None
    saved = _saved_config(path, raw, expected)
    # ``label`` is the preset's description of itself, not a setting: a folder made when it read
    # differently (e.g. before the paper's tables were cited by number) keeps its own
    diffs = [d for d in diff_from(saved, expected) if d[0] != "label"]
    if diffs:
        key, have, want = diffs[0]
        sets = " ".join(f"--set {shlex.quote(o)}" for o in [*overrides, override_text(key, have)])
        raise ConfigError(str(path), f"config.{key} is {have!r} but preset {preset} with its overrides gives "
                                     f"{want!r}; the file is not read for settings: pass the change with --set "
                                     f"(`mqvae run {task} --preset {preset} --out {out} {sets}`), or delete "
                                     "the run folder")
    return saved, task, preset, overrides
