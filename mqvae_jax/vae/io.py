"""Using a trained VAE: load the median model (or any seed), encode, reconstruct."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.likelihoods import MODEL_LIKELIHOOD_DEFAULTS
from mqvae_jax.core.networks import VAE, image_to_unit
from mqvae_jax.vae.checkpoints import (
    checkpoint_manager, quiet_orbax_event_loop_noise, restore_checkpoint, tree_checksum,
)
from mqvae_jax.vae.config import CheckpointError, TrainConfig
from mqvae_jax.vae.engine import make_model, make_optimizer


def model_vec_norm(model_entry):
    """``(loc, scale)`` recorded in a model description (``model.json`` / ``config.json``'s ``model``), or ``None``."""
    vn = model_entry.get("vec_norm")
    return None if vn is None else (tuple(vn[0]), tuple(vn[1]))


def model_likelihoods(model_entry) -> dict:
    """The likelihood fields recorded in a model description; a description saved before they
    existed has none, and its model is built with the defaults (the paper's likelihoods)."""
    return {k: model_entry[k] for k in MODEL_LIKELIHOOD_DEFAULTS if k in model_entry}


def model_from_entry(model_entry, conv_impl: str = "xla") -> VAE:
    """The VAE a model description (``model.json`` / ``config.json``'s ``model``) describes."""
    return make_model(model_entry["latent_dim"], model_entry["vec_dim"], model_entry["img_shape"], conv_impl,
                      vec_norm=model_vec_norm(model_entry), likelihoods=model_likelihoods(model_entry))


def load_vae(out_dir, seed: int | None = None) -> tuple[VAE, Any]:
    """``(model, params)`` of a run's median model (``out_dir/median``), or of any ``seed`` of the
    run (an integer seed value as listed in ``summary.json``'s ``seeds``), read from the final
    checkpoint; the median seed's params read this way equal the median model's exactly.

    Raises :class:`CheckpointError` when it is missing, unreadable, or does not match the
    architecture recorded beside it.
    """
    import orbax.checkpoint as ocp  # orbax (~0.3 s) loads only when a model is read, not to encode with one in memory

    if seed is not None:
        return _load_seed(Path(out_dir), int(seed))
    mdir = Path(out_dir) / "median"
    mpath = mdir / "model.json"
    if not mpath.exists():
        summ = Path(out_dir) / "summary.json"
        why = ""
        if summ.exists():
            try:
                if json.loads(summ.read_text()).get("median_seed") is None:
                    why = " (every seed diverged)"
            except json.JSONDecodeError:
                pass
        raise CheckpointError(f"{mpath}: no median model in {out_dir}{why}; train it with train_vae first")
    try:
        mm = json.loads(mpath.read_text())
        model = model_from_entry(mm)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{mpath}: corrupt model description ({type(e).__name__}: {e})") from e
    shapes = jax.eval_shape(
        lambda k: model.init(k, jnp.zeros((1,) + tuple(model.img_shape)), jnp.zeros((1, model.vec_dim)), k),
        jax.random.key(0),
    )
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    quiet_orbax_event_loop_noise()
    try:
        with ocp.StandardCheckpointer() as ckptr:
            params = ckptr.restore((mdir / "params").absolute(), template)
    except Exception as e:  # noqa: BLE001
        first = (str(e).strip().splitlines() or [""])[0][:300]
        raise CheckpointError(f"{mdir / 'params'}: median parameters unreadable or not matching the "
                              f"architecture in model.json ({type(e).__name__}: {first})") from e
    params = jax.tree.map(np.asarray, params)
    if mm.get("params_checksum") is not None and tree_checksum(params) != mm["params_checksum"]:
        raise CheckpointError(f"{mdir / 'params'}: median parameters do not match the checksum in model.json "
                              f"(corrupt file); retrain (mqvae run ... --force train-vae)")
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(params), jax.tree.leaves(template)):
        if tuple(np.shape(a)) != b.shape:
            raise CheckpointError(f"{mdir / 'params'}: {jax.tree_util.keystr(path)} has shape {np.shape(a)}, "
                                  f"model.json implies {b.shape}")
        if not np.all(np.isfinite(np.asarray(a))):
            raise CheckpointError(f"{mdir / 'params'}: {jax.tree_util.keystr(path)} holds non-finite values")
    return model, jax.tree.map(jnp.asarray, params)


@functools.partial(jax.jit, static_argnames=("model",))
def _encode_batch(model, params, img_u8, vec):
    return model.apply(params, image_to_unit(img_u8), jnp.asarray(vec, jnp.float32), method=VAE.encode)


@functools.partial(jax.jit, static_argnames=("model",))
def _reconstruct_batch(model, params, img_u8, vec):
    mean, _ = model.apply(params, image_to_unit(img_u8), jnp.asarray(vec, jnp.float32), method=VAE.encode)
    out = model.apply(params, mean, method=VAE.decode_mean)
    return out["img"], out["vec"]


def _batched(fn, model, params, img_uint8, vec, batch_size):
    img_uint8, vec = np.asarray(img_uint8), np.asarray(vec, np.float32)
    if img_uint8.dtype != np.uint8 or img_uint8.ndim != 4:
        raise ValueError(f"img_uint8: expected uint8 [N,H,W,C], got {img_uint8.dtype} {img_uint8.shape}")
    if vec.ndim != 2 or vec.shape[0] != img_uint8.shape[0]:
        raise ValueError(f"vec: expected [N={img_uint8.shape[0]}, Dv], got {vec.shape}")
    n = img_uint8.shape[0]
    bs = max(1, min(batch_size, n))
    outs = []
    for s in range(0, n, bs):
        im, v = img_uint8[s: s + bs], vec[s: s + bs]
        k = im.shape[0]
        if k < bs:  # pad to one shape: one compilation
            im = np.concatenate([im, np.zeros((bs - k,) + im.shape[1:], im.dtype)])
            v = np.concatenate([v, np.zeros((bs - k,) + v.shape[1:], v.dtype)])
        res = jax.device_get(fn(model, params, im, v))
        outs.append(tuple(np.asarray(r)[:k] for r in res))
    return tuple(np.concatenate(parts) for parts in zip(*outs))


def encode_dataset(model: VAE, params, img_uint8, vec, batch_size: int = 1024):
    """Encoder means and log-stds of a dataset: numpy ``(z_mean [N,|Z|], z_log_std [N,|Z|])``."""
    return _batched(_encode_batch, model, params, img_uint8, vec, batch_size)


def reconstruct(model: VAE, params, img_uint8, vec, batch_size: int = 1024):
    """Reconstruction at ``z = E[z|x]``: numpy ``(img [N,H,W,C] in [0,1], vec [N,Dv])``.

    Both are the means of the model's likelihoods (:meth:`mqvae_jax.core.networks.VAE.decode_mean`):
    for the continuous Bernoulli the distribution's mean of the decoder logits (not their
    sigmoid), for a Gaussian image the sigmoid of the logits, for the vector the Gaussian mean.
    """
    return _batched(_reconstruct_batch, model, params, img_uint8, vec, batch_size)



def _load_seed(out_dir: Path, seed: int) -> tuple[VAE, Any]:
    """Seed ``seed``'s parameters from the run's final checkpoint (every seed of a run is there)."""
    cpath = out_dir / "config.json"
    try:
        resolved = json.loads(cpath.read_text())
        tc = TrainConfig.from_dict(resolved["train"])
        mm = resolved["model"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{cpath}: no readable run configuration ({type(e).__name__}: {e})") from e
    seeds = [tc.seed + i for i in range(tc.num_seeds)]
    if seed not in seeds:
        raise CheckpointError(f"seed: {seed} is not a seed of {out_dir} (its seeds are {seeds[0]}..{seeds[-1]})")
    model = model_from_entry(mm)
    mngr = checkpoint_manager(out_dir / "checkpoints", tc.keep_checkpoints)
    try:
        step = mngr.latest_step()
        if step != tc.epochs:
            raise CheckpointError(f"{out_dir}/checkpoints: the final checkpoint (epoch {tc.epochs}) is missing "
                                  f"(latest: {step}); finish the run first")
        state = restore_checkpoint(mngr, step, tc.num_seeds, model, make_optimizer(tc), tuple(mm["img_shape"]),
                                   mm["vec_dim"], tc, resolved.get("fingerprint"))
    finally:
        mngr.close()
    i = seeds.index(seed)
    if not bool(state.alive[i]):
        raise CheckpointError(f"seed: {seed} diverged in {out_dir} (summary.json lists where); it has no final model")
    return model, jax.tree.map(lambda x: jnp.asarray(x[i]), state.params)
