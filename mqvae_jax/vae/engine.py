"""The compiled training programs: one guarded t-Adam step, one epoch (``lax.scan`` over steps)
and the validation metrics of one seed, each ``vmap``-ed over seeds and sharded over devices.

Keys derive from ``(seed, epoch)`` only (``jax.random.fold_in`` of named purposes: 0 init, 1 data
order and reparameterisation, 2 validation), so a resumed run reproduces an uninterrupted one.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Mapping, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils

from mqvae_jax.core.latent import ACTIVE_THRESHOLD, active_mask, hoyer_sparsity
from mqvae_jax.core.losses import QVAEConfig, mqvae_terms, vae_log_densities, vae_objective
from mqvae_jax.core.networks import VAE, check_compute_dtype, image_to_unit
from mqvae_jax.core.optim import tadam
from mqvae_jax.vae.config import GUARD_TERMS, TRAIN_METRICS, TrainConfig

@flax.struct.dataclass
class TrainState:
    """Per-seed training state; in a run every leaf has a leading seed axis ``[S, ...]``.

    ``alive`` is False once the seed produced a non-finite value; ``div_epoch`` (1-based),
    ``div_step`` (0-based within the epoch) and ``div_term`` (index into
    :data:`GUARD_TERMS`) say where; all three are -1 while alive. ``steps`` counts the
    optimisation steps applied.
    """

    params: Any
    opt_state: Any
    alive: jax.Array
    div_epoch: jax.Array
    div_step: jax.Array
    div_term: jax.Array
    steps: jax.Array


def _seed_root(seed_value):
    return jax.random.key(seed_value)


def _init_key(seed_value):
    return jax.random.fold_in(_seed_root(seed_value), 0)


def _epoch_key(seed_value, epoch0):
    # Derived from (seed, epoch) only: resuming at any epoch gives the same stream.
    return jax.random.fold_in(jax.random.fold_in(_seed_root(seed_value), 1), epoch0)


def _val_key(seed_value):
    return jax.random.fold_in(_seed_root(seed_value), 2)


def _tree_all_finite(tree) -> jax.Array:
    """True iff every entry of every leaf is finite.

    One sum per leaf instead of an ``all(isfinite)`` per leaf: a NaN or inf anywhere makes
    the total non-finite (inf - inf is NaN), and the sums fuse into the producers, which
    keeps the compiled step small. Finite values can only overflow the float32 sum at
    magnitudes ~1e38, which is a divergence too.
    """
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.asarray(True)
    total = sum(jnp.sum(x.astype(jnp.float32)) for x in leaves)
    return jnp.isfinite(total)


def _tree_where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def make_optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """t-Adam with the run's learning rate, moments and degrees of freedom."""
    return tadam(tc.learning_rate, b1=tc.b1, b2=tc.b2, eps=tc.eps, k_dof=tc.k_dof)


def make_model(latent_dim: int, vec_dim: int, img_shape=(64, 64, 3), conv_impl: str = "xla",
               compute_dtype: str = "float32", vec_norm=None, likelihoods: Mapping | None = None) -> VAE:
    """The VAE of a run; ``vec_norm``: ``(loc, scale)`` of the vector observation, or ``None``;
    ``likelihoods``: the VAE's likelihood fields (``QVAEConfig.model_likelihoods()`` or a saved
    model description's), the paper's defaults for those left out."""
    check_compute_dtype(compute_dtype)
    loc, scale = (None, None) if vec_norm is None else (tuple(map(float, vec_norm[0])), tuple(map(float, vec_norm[1])))
    lik = {k: (float(v) if k.endswith("_sigma") else str(v)) for k, v in (likelihoods or {}).items()}
    return VAE(latent_dim=int(latent_dim), vec_dim=int(vec_dim), img_shape=tuple(int(v) for v in img_shape),
               conv_impl=conv_impl, dtype=jnp.dtype(compute_dtype), vec_loc=loc, vec_scale=scale, **lik)


def vector_norm(vec) -> tuple[tuple, tuple]:
    """``(loc, scale)`` standardising the training split's vector observation: per-component mean
    and std (floored at 1e-6 of the largest, so a constant component stays finite)."""
    v = np.asarray(vec, np.float64)
    std = v.std(axis=0)
    std = np.maximum(std, 1e-6 * max(float(std.max()), 1e-12))
    return tuple(float(x) for x in v.mean(axis=0)), tuple(float(x) for x in std)


_TRUNC_STD = 0.87962566103423978  # std of a standard normal truncated to [-2, 2] (flax/JAX constant)


def init_params(model: VAE, key: jax.Array, img_shape, vec_dim):
    """Parameters with flax's default initialisation, drawn from one random call.

    Flax draws every kernel with its own key (one threefry program per layer, which
    dominates the XLA compile time on CPU); here all kernels come from one
    ``truncated_normal(-2, 2)`` draw, split and scaled per leaf exactly as flax's
    ``lecun_normal`` does (std ``sqrt(1/fan_in)``, ``fan_in`` = all axes but the last),
    biases are 0 and LayerNorm scales 1 -- the same distribution as ``model.init``.
    Any other kind of parameter falls back to ``model.init``.
    """
    img = jnp.zeros((1,) + tuple(img_shape), jnp.float32)
    vec = jnp.zeros((1, vec_dim), jnp.float32)
    k_param, k_sample = jax.random.split(key)
    shapes = jax.eval_shape(model.init, k_param, img, vec, k_sample)
    paths = jax.tree_util.tree_leaves_with_path(shapes)
    names = [getattr(p[-1], "key", None) for p, _ in paths]
    if any(n not in ("kernel", "bias", "scale") for n in names):
        return model.init(k_param, img, vec, k_sample)
    sizes = [s.size for (_, s), n in zip(paths, names) if n == "kernel"]
    z = jax.random.truncated_normal(k_param, -2.0, 2.0, (sum(sizes),), jnp.float32)
    leaves, offset = [], 0
    for (_, s), n in zip(paths, names):
        if n == "kernel":
            fan_in = math.prod(s.shape[:-1])
            w = z[offset: offset + s.size].reshape(s.shape) * (math.sqrt(1.0 / fan_in) / _TRUNC_STD)
            leaves.append(w.astype(s.dtype))
            offset += s.size
        else:
            leaves.append(jnp.full(s.shape, 1.0 if n == "scale" else 0.0, s.dtype))
    return jax.tree.unflatten(jax.tree.structure(shapes), leaves)


def init_state(model: VAE, tx, seed_value, img_shape, vec_dim, active=True) -> TrainState:
    """State of one seed (no seed axis); ``vmap`` it over seed values."""
    params = init_params(model, _init_key(seed_value), img_shape, vec_dim)
    m1 = jnp.asarray(-1, jnp.int32)
    return TrainState(
        params=params, opt_state=tx.init(params), alive=jnp.asarray(active, bool),
        div_epoch=m1, div_step=m1, div_term=m1, steps=jnp.zeros((), jnp.int32),
    )


def train_step(state: TrainState, batch: Mapping[str, jax.Array], key: jax.Array, *,
               model: VAE, qvae_config: QVAEConfig, tx, epoch=0, step=0):
    """One guarded t-Adam step of one seed: ``(state, batch, key) -> (state, metrics)``.

    Pure and jit-able; bind ``model``, ``qvae_config`` and ``tx`` with ``functools.partial``.
    VAE, beta-VAE and q-VAE differ only in ``qvae_config``.

    Args:
      state: :class:`TrainState` of one seed (no seed axis).
      batch: ``img`` uint8 ``[B,H,W,C]``, ``vec`` float32 ``[B,Dv]``.
      key: PRNG key of the reparameterised sample.
      epoch, step: 1-based epoch and 0-based step, recorded if this step diverges.
    Returns:
      ``(state, metrics)``: metrics hold the batch means of :data:`TRAIN_METRICS`, ``ok``
      (the step was applied) and ``finite`` (``[len(GUARD_TERMS)]`` bool).
    """
    objective = functools.partial(vae_objective, model=model, config=qvae_config)
    (loss, m), grads = jax.value_and_grad(objective, has_aux=True)(state.params, batch, key)
    updates, new_opt = tx.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    checks = {
        "z_mean": jnp.all(jnp.isfinite(m["z_mean"])),
        **{t: jnp.isfinite(m[t]) for t in GUARD_TERMS[1:9]},
        "loss": jnp.isfinite(loss),
        "grad": _tree_all_finite(grads),
        "update": _tree_all_finite(new_params),
    }
    finite = jnp.stack([checks[t] for t in GUARD_TERMS])
    all_ok = jnp.all(finite)
    ok = state.alive & all_ok
    newly_dead = state.alive & ~all_ok
    first_bad = jnp.argmin(finite).astype(jnp.int32)  # first False in GUARD_TERMS order
    epoch = jnp.asarray(epoch, jnp.int32)
    step = jnp.asarray(step, jnp.int32)
    new_state = TrainState(
        params=_tree_where(ok, new_params, state.params),
        opt_state=_tree_where(ok, new_opt, state.opt_state),
        alive=ok,
        div_epoch=jnp.where(newly_dead, epoch, state.div_epoch),
        div_step=jnp.where(newly_dead, step, state.div_step),
        div_term=jnp.where(newly_dead, first_bad, state.div_term),
        steps=state.steps + ok.astype(jnp.int32),
    )
    metrics = {"loss": loss, **{k: m[k] for k in TRAIN_METRICS if k != "loss"}, "ok": ok, "finite": finite}
    return new_state, metrics


def _seed_epoch(state, seed_index, epoch0, img, vec, *, model, qvae_config, tx, batch_size,
                steps, base_seed, plant_nan):
    """One epoch of one seed: permutation from its own key, ``lax.scan`` over steps."""
    seed_value = base_seed + seed_index
    k_perm, k_steps = jax.random.split(_epoch_key(seed_value, epoch0))
    n = img.shape[0]
    perm = jax.random.permutation(k_perm, n)[: steps * batch_size].reshape(steps, batch_size)
    step_keys = jax.random.split(k_steps, steps)

    def body(st, xs):
        idx, k, s = xs
        b_vec = vec[idx]
        if plant_nan is not None:
            si, ep, sp = plant_nan
            hit = (seed_index == si) & (epoch0 == ep - 1) & (s == sp)
            b_vec = jnp.where(hit, jnp.nan, b_vec)
        batch = {"img": img[idx], "vec": b_vec}
        st, m = train_step(st, batch, k, model=model, qvae_config=qvae_config, tx=tx,
                           epoch=epoch0 + 1, step=s)
        return st, {k_: m[k_] for k_ in TRAIN_METRICS + ("ok",)}

    state, per_step = jax.lax.scan(body, state, (perm, step_keys, jnp.arange(steps, dtype=jnp.int32)))
    okf = per_step["ok"].astype(jnp.float32)
    n_ok = jnp.sum(okf)
    out = {
        f"train_{k}": jnp.sum(jnp.where(per_step["ok"], per_step[k], 0.0)) / jnp.maximum(n_ok, 1.0)
        for k in TRAIN_METRICS
    }
    out["train_steps_ok"] = n_ok.astype(jnp.int32)
    return state, out


def _per_sample_eval(params, img_u8, vec, key, *, model, qvae_config):
    """Per-sample validation quantities of one batch (``[B]`` each, ``z_mean [B,|Z|]``)."""
    img = image_to_unit(img_u8)
    out, log_like, log_pz, log_pz_x = vae_log_densities(params, img, vec, key, model=model, config=qvae_config)
    terms = mqvae_terms({c: log_like[c] for c in qvae_config.class_names}, log_pz, log_pz_x, qvae_config)
    mu, log_s = out["z_mean"], out["z_log_std"]
    kl = 0.5 * jnp.sum(mu * mu + jnp.exp(2.0 * log_s) - 1.0 - 2.0 * log_s, axis=-1)
    rec = model.apply(params, mu, method=VAE.decode)  # deterministic reconstruction at E[z|x]
    lik = model.likelihoods()
    return {
        "loss": terms["loss"], "recon": terms["recon"], "prior_factor": terms["prior_factor"],
        "reg": terms["reg"], "entropy": terms["entropy"], "log_pz": log_pz, "log_pz_x": log_pz_x,
        "kl": kl, "S": terms["S"], "log_px_img": log_like["img"], "log_px_vec": log_like["vec"],
        "img_mse": jnp.mean((lik["img"].mean(rec) - img) ** 2, axis=(1, 2, 3)),
        "img_nll": -lik["img"].log_prob(img, rec),
        "vec_mse": jnp.mean((lik["vec"].mean(rec) - vec) ** 2, axis=-1),
        "vec_nll": -lik["vec"].log_prob(vec, rec),
        "z_mean": mu,
    }


def _seed_eval(params, seed_index, img_pad, vec_pad, *, model, qvae_config, n_val, eval_bs, base_seed,
               active_threshold=ACTIVE_THRESHOLD):
    """Validation metrics of one seed over the (padded) validation split."""
    nb = img_pad.shape[0] // eval_bs
    key = _val_key(base_seed + seed_index)
    keys = jax.random.split(key, nb)
    xs = (img_pad.reshape((nb, eval_bs) + img_pad.shape[1:]), vec_pad.reshape(nb, eval_bs, -1), keys)
    per = jax.lax.map(lambda x: _per_sample_eval(params, x[0], x[1], x[2], model=model, qvae_config=qvae_config), xs)
    per = jax.tree.map(lambda a: a.reshape((nb * eval_bs,) + a.shape[2:])[:n_val], per)
    z = per.pop("z_mean")
    out = {k: jnp.mean(v) for k, v in per.items()}
    # the paper's sparsity measures of the encoder means, per seed inside the vmapped program
    out["hoyer"] = hoyer_sparsity(z)
    out["active_dims"] = jnp.sum(active_mask(z, active_threshold)).astype(jnp.int32)
    return out


class Programs(NamedTuple):
    """Compiled programs of a run layout (cached per model/config/shape/devices)."""

    init: Callable  # (seed_index [S], active [S]) -> TrainState
    epoch: Callable  # (state, seed_index, epoch0, img, vec) -> (state, train metrics)
    evaluate: Callable  # (params, seed_index, img_pad, vec_pad) -> val metrics
    mesh: jax.sharding.Mesh
    seed_sharding: jax.sharding.NamedSharding
    replicated: jax.sharding.NamedSharding
    steps: int
    num_seeds_padded: int


def _numeric_key(tc: TrainConfig) -> tuple:
    return (tc.batch_size, tc.learning_rate, tc.seed, tc.k_dof, tc.b1, tc.b2, tc.eps, tc.plant_nan, tc.active_threshold)


@functools.lru_cache(maxsize=16)
def _programs(qvae_config: QVAEConfig, numeric: tuple, latent_dim: int, vec_dim: int, img_shape: tuple,
              n_train: int, n_val: int, num_seeds: int, eval_bs: int, device_ids: tuple,
              conv_impl: str, compute_dtype: str = "float32", vec_norm=None) -> Programs:
    batch_size, lr, base_seed, k_dof, b1, b2, eps, plant_nan, active_threshold = numeric
    tc = TrainConfig(batch_size=batch_size, learning_rate=lr, seed=base_seed, k_dof=k_dof, b1=b1, b2=b2, eps=eps)
    lik = qvae_config.model_likelihoods()  # from the objective's config, so the model and the loss agree
    model = make_model(latent_dim, vec_dim, img_shape, conv_impl, compute_dtype, vec_norm, lik)
    eval_model = make_model(latent_dim, vec_dim, img_shape, conv_impl, vec_norm=vec_norm, likelihoods=lik)  # float32
    tx = make_optimizer(tc)
    by_id = {d.id: d for d in jax.devices()}
    devices = [by_id[i] for i in device_ids]
    mesh = jax.sharding.Mesh(np.array(devices), ("seed",))
    seed_sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    repl = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    steps = n_train // batch_size
    s_pad = -(-num_seeds // len(devices)) * len(devices)

    init = jax.jit(
        jax.vmap(lambda si, act: init_state(eval_model, tx, base_seed + si, img_shape, vec_dim, act)),
        in_shardings=(seed_sh, seed_sh), out_shardings=seed_sh,
    )
    epoch_fn = functools.partial(
        _seed_epoch, model=model, qvae_config=qvae_config, tx=tx, batch_size=batch_size, steps=steps,
        base_seed=base_seed, plant_nan=plant_nan,
    )
    epoch = jax.jit(
        jax.vmap(epoch_fn, in_axes=(0, 0, None, None, None)),
        in_shardings=(seed_sh, seed_sh, repl, repl, repl), out_shardings=(seed_sh, seed_sh),
        donate_argnums=(0,),
    )
    eval_fn = functools.partial(_seed_eval, model=eval_model, qvae_config=qvae_config, n_val=n_val, eval_bs=eval_bs,
                                base_seed=base_seed, active_threshold=active_threshold)
    evaluate = jax.jit(
        jax.vmap(eval_fn, in_axes=(0, 0, None, None)),
        in_shardings=(seed_sh, seed_sh, repl, repl), out_shardings=seed_sh,
    )
    return Programs(init, epoch, evaluate, mesh, seed_sh, repl, steps, s_pad)


def select_devices(max_devices: int | None = None) -> list:
    """Devices the seed axis is sharded over (all of them, or the first ``max_devices``)."""
    devs = jax.devices()
    return devs[: max_devices] if max_devices else devs


def build_programs(qvae_config: QVAEConfig, tc: TrainConfig, *, vec_dim: int, img_shape=(64, 64, 3),
                   n_train: int, n_val: int = 2, devices=None, vec_norm=None) -> Programs:
    """The jitted init / epoch / evaluate programs for a run layout (used by benchmarks);
    ``vec_norm``: ``(loc, scale)`` when ``tc.vec_standardize`` (:func:`vector_norm`)."""
    devices = devices if devices is not None else select_devices(tc.max_devices)
    eval_bs = min(tc.eval_batch_size, n_val)
    return _programs(qvae_config, _numeric_key(tc), tc.latent_dim, vec_dim, tuple(img_shape), n_train, n_val,
                     tc.num_seeds, eval_bs, tuple(d.id for d in devices), tc.conv_impl, tc.compute_dtype,
                     vec_norm)


def put_global(x, sharding):
    """numpy -> global jax.Array with ``sharding`` (works single- and multi-process)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def to_host(tree):
    if jax.process_count() > 1:
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def seed_inputs(progs: Programs, num_seeds: int):
    """``(seed_index [S_pad], active [S_pad])`` on device; padded seeds are inactive."""
    idx = np.arange(progs.num_seeds_padded, dtype=np.int32)
    return put_global(idx, progs.seed_sharding), put_global(idx < num_seeds, progs.seed_sharding)

