"""What a stage's outputs hold, by content: the files' sha256 manifest (checked for "up to date")
and the content digests a stage's fingerprint is made of, independent of timestamps and of how
a file was serialised (npz arrays, JSON values without timings, orbax folders by the checksums
the training engine saved with them).

Whether a stage's record still holds (:func:`stage_status`) and whether a stage may read its
upstream stages (:func:`check_inputs`): each upstream stage must be up to date under the config
in use (its recorded config hash, inputs and output manifest), or the stage is refused with one
line naming the stage, the changed key or file and the command that reruns it.
"""

from __future__ import annotations

import hashlib
import json
import shlex
import sys
from pathlib import Path
from typing import Collection, Mapping

import numpy as np

from mqvae_jax.experiment.artifacts import (
    EXPORT_FILE, STAGE_FILE, override_text, read_export, read_stage_record,
)
from mqvae_jax.experiment.config import diff_from, stage_config, stage_hash
from mqvae_jax.experiment.errors import StageError
from mqvae_jax.experiment.presets import make_config

ATTEMPT_FILE = "attempt.json"
BOOKKEEPING = (STAGE_FILE, ATTEMPT_FILE)


def command_line(argv=None) -> str:
    """The command that ran, as a user types it: ``mqvae ...`` for the console script and for
    ``python -m mqvae_jax``, else the program's file name; never a local path (records and
    reports are committed)."""
    argv = list(sys.argv if argv is None else argv)
    if not argv:
        return ""
    head = Path(argv[0])
    name = "mqvae" if head.name == "mqvae" or (head.name == "__main__.py" and head.parent.name == "mqvae_jax") else head.name
    return " ".join([name, *argv[1:]])


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def output_manifest(folder: Path) -> dict:
    """``{relative path: {size, sha256}}`` of every file under ``folder`` but the stage's own
    bookkeeping files (what is checked for integrity)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name not in BOOKKEEPING and not p.name.endswith(".tmp"):
            rel = p.relative_to(folder).as_posix()
            out[rel] = {"size": p.stat().st_size, "sha256": _sha256_file(p)}
    return out


#: JSON keys whose values are measurements of the run, not results: left out of the content
#: fingerprint so that an identical rerun fingerprints identically (train-vae ``summary.json``:
#: timings and how much this call trained; collect ``meta.json``: ``seconds``).
VOLATILE_KEYS = frozenset({"train_wall_s", "images_per_s", "first_epoch_s_incl_compile", "epochs_run_this_call",
                           "resumed_from_epoch", "seconds", "wall_s", "started", "finished"})


TENSORBOARD_PREFIX = "events.out.tfevents"


def _drop_volatile(obj):
    if isinstance(obj, dict):
        return {k: _drop_volatile(v) for k, v in obj.items() if k not in VOLATILE_KEYS}
    if isinstance(obj, list):
        return [_drop_volatile(v) for v in obj]
    return obj


def _orbax_dirs(folder: Path) -> list[Path]:
    """Orbax checkpoint folders under ``folder`` (they hold ``_CHECKPOINT_METADATA``)."""
    return sorted({p.parent for p in folder.rglob("_CHECKPOINT_METADATA")}, key=lambda p: len(p.parts))


def _orbax_digest(d: Path) -> str:
    """Content of an orbax folder by the checksums the training engine saved with it
    (:mod:`mqvae_jax.vae.checkpoints`): a checkpoint step's ``meta`` item, a median model's
    ``params_checksum`` in ``model.json``. Orbax's own bytes carry timestamps and random file
    names, so they are hashed only for folders written before the checksums existed."""
    meta = d / "meta" / "metadata"
    if meta.is_file():
        try:
            m = json.loads(meta.read_text())
            if m.get("checksums"):
                return _digest_json({k: m.get(k) for k in ("epoch", "fingerprint", "num_seeds", "checksums")})
        except json.JSONDecodeError:
            pass
    model = d.parent / "model.json"
    if d.name == "params" and model.is_file():
        try:
            c = json.loads(model.read_text()).get("params_checksum")
            if c:
                return c
        except json.JSONDecodeError:
            pass
    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(d).as_posix().encode())
            h.update(_sha256_file(p).encode())
    return h.hexdigest()


def _digest_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _content_digest(p: Path) -> str:
    """What a file holds, independent of how it was serialised: the arrays of an ``.npz``
    (zip entries carry timestamps), the values of ``.json`` / ``.jsonl`` without
    :data:`VOLATILE_KEYS`, the bytes of anything else."""
    if p.suffix == ".npz":
        h = hashlib.sha256()
        try:
            with np.load(p, allow_pickle=False) as f:
                for k in sorted(f.files):
                    a = np.ascontiguousarray(f[k])
                    h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
                    h.update(a.tobytes())
            return h.hexdigest()
        except Exception:  # noqa: BLE001 -- unreadable: fall back to the bytes
            return _sha256_file(p)
    if p.suffix in (".json", ".jsonl"):
        try:
            text = p.read_text()
            vals = json.loads(text) if p.suffix == ".json" else [json.loads(x) for x in text.splitlines() if x.strip()]
            return _digest_json(_drop_volatile(vals))
        except (json.JSONDecodeError, UnicodeDecodeError):
            return _sha256_file(p)
    return _sha256_file(p)


def content_manifest(folder: Path) -> dict:
    """``{relative path: content digest}`` of a stage's outputs; an orbax folder is one entry
    (see :func:`_orbax_digest`). What the stage's fingerprint is made of."""
    orbax = _orbax_dirs(folder)
    out = {d.relative_to(folder).as_posix() + "/": _orbax_digest(d) for d in orbax}
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.name in BOOKKEEPING or p.name.endswith(".tmp"):
            continue
        if p.name.startswith(TENSORBOARD_PREFIX):
            # a view of metrics.jsonl / history.json (fingerprinted), whose name and bytes carry
            # the host and wall times: left out, so an identical rerun fingerprints identically
            continue
        if any(d in p.parents for d in orbax):
            continue
        out[p.relative_to(folder).as_posix()] = _content_digest(p)
    return out


# --------------------------------------------------------------------------- is a record still valid

#: Upstream stages each stage reads (its inputs). ``report`` reads whichever are complete.
STAGE_DEPS: dict[str, tuple[str, ...]] = {
    "collect": (),
    "train-vae": ("collect",),
    "analyze": ("collect", "train-vae"),
    "train-world": ("collect", "train-vae", "analyze"),
    "evaluate": ("train-vae", "analyze", "train-world"),
    "report": (),
}
OPTIONAL_DEPS = {"report": ("collect", "train-vae", "analyze", "train-world", "evaluate")}


def outputs_intact(folder: Path, manifest: Mapping, left_out: Mapping | None = None) -> str | None:
    """``None`` when every recorded output is there with its size and (outside orbax folders,
    which are verified by their own checksums when read) its sha256; else what is wrong. A file
    that ``left_out`` lists with the recorded sha256 (an exported run folder, read by the report
    only) counts as there."""
    orbax = {d.relative_to(folder).as_posix() + "/" for d in _orbax_dirs(folder)} if folder.is_dir() else set()
    for rel, info in manifest.items():
        p = folder / rel
        if not p.is_file():
            if (left_out or {}).get(rel, {}).get("sha256") == info["sha256"]:
                continue  # exported without it
            return f"{p} is missing"
        if p.stat().st_size != info["size"]:
            return f"{p} changed size"
        if not any(rel.startswith(o) for o in orbax) and _sha256_file(p) != info["sha256"]:
            return f"{p} changed content (sha256)"
    return None


#: A key one stage config has and the other lacks (a field at its default is left out of a hash).
ABSENT = "its default"


def config_change(old: Mapping, new: Mapping, prefix: str = "") -> tuple[str, object, object] | None:
    """The first ``(key, recorded, current)`` leaf where two stage configs differ (:data:`ABSENT`
    for a key one of them lacks)."""
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, ABSENT), new.get(k, ABSENT)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            found = config_change(a, b, f"{prefix}{k}.")
            if found:
                return found
        elif a != b or (k in old) != (k in new):
            return f"{prefix}{k}", a, b
    return None


def _config_why(rec: Mapping, cfg, stage: str) -> str:
    found = config_change(rec["config"], stage_config(cfg, stage)) if isinstance(rec.get("config"), Mapping) else None
    if found is None:
        return "it was built with another config"
    key, old, new = found
    key = key.removeprefix("all.")  # the report's hash covers the whole config under "all"
    shown = lambda v: v if v is ABSENT else repr(v)
    return f"it was built with another config ({key}: {shown(old)} there, {shown(new)} now)"


def stage_status(root, cfg, stage: str, *, force: bool = False, left_out: Mapping | None = None) -> tuple[str, dict]:
    """``(status, inputs)``: status ``"done"`` (skippable), ``"stale"`` (config or an input
    changed, or an output is missing or altered), ``"new"`` (never completed) or ``"blocked"``
    (an upstream stage is not complete). ``inputs`` maps upstream stage -> fingerprint; a
    ``"stale"`` status carries the reason under ``"why"``. A malformed record is a
    :class:`StageError`, of the stage's own record only without ``force``."""
    root = Path(root)
    inputs = {}
    for dep in STAGE_DEPS[stage]:
        rec = read_stage_record(root, dep)
        if rec is None:
            return "blocked", {"missing": dep}
        inputs[dep] = rec["fingerprint"]
    for dep in OPTIONAL_DEPS.get(stage, ()):
        rec = read_stage_record(root, dep)
        if rec is not None:
            inputs[dep] = rec["fingerprint"]
    try:
        rec = read_stage_record(root, stage)
    except StageError:
        if not force:
            raise
        rec = None  # rerun anyway: the record is replaced
    if rec is None:
        return "new", inputs
    if rec["config_hash"] != stage_hash(cfg, stage):
        return "stale", {**inputs, "why": _config_why(rec, cfg, stage)}
    recorded = rec.get("inputs", {})
    changed = sorted(d for d in set(inputs) | set(recorded) if inputs.get(d) != recorded.get(d))
    if changed:
        return "stale", {**inputs, "why": f"upstream stage {changed[0]!r} changed since it ran"}
    why = outputs_intact(root / stage, rec["outputs"], left_out)
    if why:
        return "stale", {**inputs, "why": why}
    return "done", inputs


def rerun_command(cfg, root, stage: str) -> str:
    """``mqvae run TASK --preset P --out ROOT [--set ...] --stages STAGE``: ``stage`` rerun with
    ``cfg`` (its keys that differ from the preset as ``--set``)."""
    changes = diff_from(cfg, make_config(cfg.task, cfg.preset))
    sets = [f"--set {shlex.quote(override_text(k, v))}" for k, v, _ in changes]
    return " ".join(["mqvae run", cfg.task, "--preset", cfg.preset, "--out", shlex.quote(str(root)), *sets,
                     "--stages", stage])


def _left_out(export: Mapping | None, stage: str) -> dict:
    """The files of ``stage`` an exported run folder was exported without (stage-relative)."""
    prefix = f"{stage}/"
    return {k[len(prefix):]: v for k, v in ((export or {}).get("left_out") or {}).items() if k.startswith(prefix)}


def _exported_refusal(root: Path, export: Mapping, stage: str) -> StageError:
    """Why ``stage`` cannot run in an exported run folder: the first file it needs that was left out."""
    for s in [*reversed(STAGE_DEPS[stage]), stage]:
        rec = read_stage_record(root, s)
        gone = [k for k in _left_out(export, s) if rec is not None and k in rec["outputs"]]
        if gone:  # arrays first: the datasets, latents and world models a stage reads
            first = min(gone, key=lambda k: (not k.endswith(".npz"), k))
            return StageError(f"{root} is an exported run folder without {s}/{first}; rerun from the full "
                              f"run ({export['source']}; {EXPORT_FILE} lists what was left out)")
    return StageError(f"{root} is an exported run folder ({EXPORT_FILE}): only its report can be regenerated; rerun "
                      f"stage {stage!r} from the full run ({export['source']})")


def check_inputs(root, cfg, stage: str, skip: Collection[str] = ()) -> dict | None:
    """Refuse ``stage`` (:class:`StageError`) unless every upstream stage it reads that is recorded
    (all of :data:`STAGE_DEPS`, those of :data:`OPTIONAL_DEPS` that ran), outside ``skip``, is up
    to date under ``cfg``: its config hash, its own inputs and its outputs on disk. In an exported
    run folder only the report runs, accepting the files it was exported without. Returns the
    folder's ``EXPORT.json`` (None for a full run folder)."""
    root = Path(root)
    export = read_export(root)
    if export is not None and stage != "report":
        raise _exported_refusal(root, export, stage)
    for dep in [*STAGE_DEPS[stage], *OPTIONAL_DEPS.get(stage, ())]:
        if dep in skip or read_stage_record(root, dep) is None:
            continue  # to run first, or missing: stage_status reports a missing required one
        status, info = stage_status(root, cfg, dep, left_out=_left_out(export, dep))
        if status == "done":
            continue
        why = info.get("why") or f"its upstream stage {info.get('missing')!r} is gone"
        fix = (f"the export cannot be repaired: export the full run ({export['source']}) again" if export
               else f"`{rerun_command(cfg, root, dep)}` reruns it")
        raise StageError(f"stage {stage!r} needs stage {dep!r} of {root} up to date: {why}; {fix}")
    return export
