"""Checkpoints of a training run (orbax): the per-seed state, the run fingerprint that a resume
must match, and the median model saved on its own.

Every checkpoint's ``meta`` item records a content checksum of each state item
(:func:`state_checksums`: sha256 over every leaf's path, dtype, shape and bytes), and the median
model's ``model.json`` one of its parameters; a restore recomputes them and raises
:class:`~mqvae_jax.vae.config.CorruptCheckpointError` on a mismatch, because orbax's chunk files
carry no checksum of their own (a flipped byte in a compressed chunk decodes to wrong values
without an error). The same checksums are the content fingerprint the pipeline records for
these folders (orbax's file bytes carry timestamps and random names).
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
from pathlib import Path
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.core.likelihoods import MODEL_LIKELIHOOD_DEFAULTS
from mqvae_jax.core.losses import ADDED_FIELD_DEFAULTS
from mqvae_jax.core.networks import VAE
from mqvae_jax.vae.config import FORMAT_VERSION, RESUMABLE_FIELDS, CheckpointError, CorruptCheckpointError
from mqvae_jax.vae.engine import TrainState, init_state, to_host

def tree_checksum(tree) -> str:
    """sha256 over every leaf of ``tree`` (numpy / jax arrays): its path, dtype, shape and bytes."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def state_checksums(host_state: TrainState) -> dict[str, str]:
    """``{item: checksum}`` of a host training state: ``params``, ``opt_state`` and ``guard``
    (the alive flags, divergence records and step counts)."""
    return {"params": tree_checksum(host_state.params), "opt_state": tree_checksum(host_state.opt_state),
            "guard": tree_checksum([host_state.alive, host_state.div_epoch, host_state.div_step,
                                    host_state.div_term, host_state.steps])}


_NOISE_FILTER_INSTALLED = False


def quiet_orbax_event_loop_noise() -> None:
    """Drop the ``RuntimeError: Event loop is closed`` tracebacks a failed orbax restore prints.

    Source: when tensorstore fails to read a chunk, orbax's restore (run in a private asyncio
    loop) raises and closes that loop; tensorstore's C++ threads then complete the remaining
    futures and call ``loop.call_soon_threadsafe`` on the closed loop. Python reports each of
    those through ``sys.unraisablehook`` (hundreds of lines, after the real error). They carry
    no information (the read already failed and is reported as a CheckpointError), so this
    process-wide hook drops exactly that message and forwards everything else; it stays
    installed because the callbacks arrive after the restore returned.

    The same failed restore leaves the sibling read tasks' exceptions unretrieved (orbax gathers
    them and raises the first); when those tasks are garbage-collected, asyncio logs each as
    ``Task exception was never retrieved`` with the tensorstore error and its traceback. A filter
    on the ``asyncio`` logger drops exactly those records (the exception carries a tensorstore
    spec) and lets every other asyncio message through.
    """
    global _NOISE_FILTER_INSTALLED
    if _NOISE_FILTER_INSTALLED:
        return
    previous = sys.unraisablehook

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        previous(unraisable)

    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_unretrieved_tensorstore_error_filter)
    _NOISE_FILTER_INSTALLED = True


def _unretrieved_tensorstore_error_filter(record: logging.LogRecord) -> bool:
    """False (drop) for asyncio's report of a never-retrieved tensorstore read error."""
    exc = record.exc_info[1] if record.exc_info else None
    first_line = record.getMessage().split("\n", 1)[0]
    unretrieved = first_line.endswith("exception was never retrieved")  # Task ... / Future ...
    return not (unretrieved and exc is not None and "tensorstore_spec" in str(exc))


def dumps(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True)


def dataset_fingerprint(split: Mapping[str, np.ndarray]) -> str:
    """Cheap content hash: shapes, every vector, a strided subset of the images."""
    h = hashlib.blake2b(digest_size=16)
    img, vec = split["img"], split["vec"]
    h.update(repr((img.shape, vec.shape)).encode())
    h.update(np.ascontiguousarray(vec).tobytes())
    h.update(np.ascontiguousarray(img[:: max(1, img.shape[0] // 64)]).tobytes())
    return h.hexdigest()


def _without_defaults(d: Mapping, defaults: Mapping) -> dict:
    """``d`` without the fields that hold their default (fields added after runs were saved:
    those runs keep their fingerprint and still resume)."""
    return {k: v for k, v in d.items() if not (k in defaults and v == defaults[k])}


def run_fingerprint(resolved: Mapping) -> str:
    train_fields = _without_defaults({k: v for k, v in resolved["train"].items() if k not in RESUMABLE_FIELDS},
                                     {"compute_dtype": "float32", "vec_standardize": False})
    keep = {
        "qvae": _without_defaults(resolved["qvae"], ADDED_FIELD_DEFAULTS),
        "train": train_fields,
        "model": _without_defaults(resolved["model"], MODEL_LIKELIHOOD_DEFAULTS),
        "dataset": {k: resolved["dataset"][k] for k in ("n_train", "n_val", "train_fingerprint", "val_fingerprint")},
    }
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:32]


def diff_configs(old: Mapping, new: Mapping, prefix="") -> list[str]:
    diffs = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            diffs += diff_configs(a, b, f"{prefix}{k}.")
        elif a != b:
            diffs.append(f"{prefix}{k}: {a!r} (saved) vs {b!r} (now)")
    return diffs


def state_template(num_seeds: int, model: VAE, tx, img_shape, vec_dim, base_seed):
    """numpy zeros shaped like the unpadded per-seed state (restore target)."""
    shapes = jax.eval_shape(
        jax.vmap(lambda si: init_state(model, tx, base_seed + si, img_shape, vec_dim)),
        jnp.zeros((num_seeds,), jnp.int32),
    )
    return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)


def checkpoint_manager(ckpt_dir: Path, keep: int):
    import orbax.checkpoint as ocp  # orbax (~0.3 s) loads only when checkpoints are written or read

    return ocp.CheckpointManager(
        ckpt_dir.absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False),
        item_names=("state", "meta"),
    )


def save_checkpoint(mngr, epoch: int, state: TrainState, S: int, fingerprint: str):
    import orbax.checkpoint as ocp  # orbax (~0.3 s) loads only when checkpoints are written or read

    host_state = to_host(jax.tree.map(lambda x: x[:S], state))
    meta = {"epoch": int(epoch), "fingerprint": fingerprint, "format_version": FORMAT_VERSION, "num_seeds": S,
            "checksums": state_checksums(host_state)}
    mngr.save(int(epoch), args=ocp.args.Composite(state=ocp.args.StandardSave(host_state),
                                                   meta=ocp.args.JsonSave(meta)))
    mngr.wait_until_finished()


def restore_checkpoint(mngr, step, S, model, tx, img_shape, vec_dim, tc, fingerprint):
    """The verified host state of checkpoint ``step``.

    Raises :class:`CorruptCheckpointError` when it cannot be read or its content does not match
    the checksums saved with it, :class:`CheckpointError` when it belongs to another run.
    """
    import orbax.checkpoint as ocp  # orbax (~0.3 s) loads only when checkpoints are written or read

    quiet_orbax_event_loop_noise()
    where = f"{mngr.directory}/{step}"
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # noqa: BLE001 -- orbax raises many types for damaged files
        raise CorruptCheckpointError(f"checkpoint {where}: metadata unreadable ({type(e).__name__}: "
                                     f"{_first_line(e)})") from e
    if not isinstance(meta, Mapping) or meta.get("fingerprint") != fingerprint:
        raise CheckpointError(
            f"checkpoint {where}: belongs to another run (fingerprint {meta.get('fingerprint') if isinstance(meta, Mapping) else meta!r}, "
            f"expected {fingerprint}); use another folder, or start over"
        )
    template = state_template(S, model, tx, img_shape, vec_dim, tc.seed)
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(template)))["state"]
    except Exception as e:  # noqa: BLE001
        raise CorruptCheckpointError(f"checkpoint {where}: state unreadable or of the wrong shape "
                                     f"({type(e).__name__}: {_first_line(e)})") from e
    restored = jax.tree.map(np.asarray, restored)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(restored), jax.tree.leaves(template)):
        if a.shape != b.shape or a.dtype != b.dtype:
            raise CorruptCheckpointError(f"checkpoint {where}: {jax.tree_util.keystr(path)} has {a.dtype}{a.shape}, "
                                         f"expected {b.dtype}{b.shape}")
    stored = meta.get("checksums")
    if stored is not None:  # checkpoints written before checksums existed are read unverified
        now = state_checksums(restored)
        bad = [k for k in now if stored.get(k) != now[k]]
        if bad:
            raise CorruptCheckpointError(f"checkpoint {where}: {', '.join(bad)} content does not match the "
                                         f"checksum saved with it (corrupt file)")
    alive = restored.alive.astype(bool)
    bad = [i for i in range(S) if alive[i] and not all(np.all(np.isfinite(x[i])) for x in jax.tree.leaves(restored.params))]
    if bad:
        raise CorruptCheckpointError(f"checkpoint {where}: live seeds {bad} hold non-finite parameters (corrupt file)")
    return restored


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0][:300] if lines else ""


def save_median(out_dir: Path, params_host, model_meta: Mapping):
    import orbax.checkpoint as ocp  # orbax (~0.3 s) loads only when checkpoints are written or read

    mdir = out_dir / "median"
    mdir.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save((mdir / "params").absolute(), params_host, force=True)
        ckptr.wait_until_finished()
    atomic_write_text(mdir / "model.json", dumps({**dict(model_meta), "params_checksum": tree_checksum(params_host)}))

