"""Checkpoints of a training run (orbax): the per-seed state, the run fingerprint that a resume
must match, and the median model saved on its own.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.core.networks import VAE
from mqvae_jax.vae.config import FORMAT_VERSION, RESUMABLE_FIELDS, CheckpointError
from mqvae_jax.vae.engine import TrainState, init_state, to_host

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


def run_fingerprint(resolved: Mapping) -> str:
    train_fields = {k: v for k, v in resolved["train"].items() if k not in RESUMABLE_FIELDS}
    for field, default in (("compute_dtype", "float32"), ("vec_standardize", False)):
        if train_fields.get(field) == default:  # the default: runs saved before the field still resume
            train_fields.pop(field)
    keep = {
        "qvae": resolved["qvae"],
        "train": train_fields,
        "model": resolved["model"],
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
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        ckpt_dir.absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False),
        item_names=("state", "meta"),
    )


def save_checkpoint(mngr, epoch: int, state: TrainState, S: int, fingerprint: str):
    import orbax.checkpoint as ocp

    host_state = to_host(jax.tree.map(lambda x: x[:S], state))
    meta = {"epoch": int(epoch), "fingerprint": fingerprint, "format_version": FORMAT_VERSION, "num_seeds": S}
    mngr.save(int(epoch), args=ocp.args.Composite(state=ocp.args.StandardSave(host_state),
                                                   meta=ocp.args.JsonSave(meta)))
    mngr.wait_until_finished()


def restore_checkpoint(mngr, step, S, model, tx, img_shape, vec_dim, tc, fingerprint):
    import orbax.checkpoint as ocp

    where = f"{mngr.directory}/{step}"
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # noqa: BLE001 -- orbax raises many types for damaged files
        raise CheckpointError(f"checkpoint {where}: metadata unreadable ({type(e).__name__}: {e}); "
                              f"delete it or pass resume=False") from e
    if not isinstance(meta, Mapping) or meta.get("fingerprint") != fingerprint:
        raise CheckpointError(
            f"checkpoint {where}: belongs to another run (fingerprint {meta.get('fingerprint') if isinstance(meta, Mapping) else meta!r}, "
            f"expected {fingerprint}); use another out_dir or resume=False"
        )
    template = state_template(S, model, tx, img_shape, vec_dim, tc.seed)
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(template)))["state"]
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"checkpoint {where}: state unreadable or of the wrong shape "
                              f"({type(e).__name__}: {e}); delete it or pass resume=False") from e
    restored = jax.tree.map(np.asarray, restored)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(restored), jax.tree.leaves(template)):
        if a.shape != b.shape or a.dtype != b.dtype:
            raise CheckpointError(f"checkpoint {where}: {jax.tree_util.keystr(path)} has {a.dtype}{a.shape}, "
                                  f"expected {b.dtype}{b.shape}")
    alive = restored.alive.astype(bool)
    bad = [i for i in range(S) if alive[i] and not all(np.all(np.isfinite(x[i])) for x in jax.tree.leaves(restored.params))]
    if bad:
        raise CheckpointError(f"checkpoint {where}: live seeds {bad} hold non-finite parameters (corrupt file)")
    return restored


def save_median(out_dir: Path, params_host, model_meta: Mapping):
    import orbax.checkpoint as ocp

    mdir = out_dir / "median"
    mdir.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save((mdir / "params").absolute(), params_host, force=True)
        ckptr.wait_until_finished()
    atomic_write_text(mdir / "model.json", dumps(dict(model_meta)))

