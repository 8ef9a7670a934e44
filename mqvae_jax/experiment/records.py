"""What a stage's outputs hold, by content: the files' sha256 manifest (checked for "up to date")
and the content digests a stage's fingerprint is made of, independent of timestamps and of how
a file was serialised (npz arrays, JSON values without timings, orbax folders by the checksums
the training engine saved with them)."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from mqvae_jax.experiment.layout import STAGE_FILE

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
        import numpy as np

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
