"""Training the world model: the ``(s, a, s', r)`` tuples it learns from and NLL fitting.

:func:`latent_transitions` builds the tuples from the VAE's encoder means (restricted to the
mask's dimensions, or all of them). :func:`train_world_models` fits dynamics and reward by
negative log-likelihood with Adam (Table A3: lr 1e-3 dynamics, 3e-4 reward, batch 512, one
optimiser each, same minibatches), ``E`` members in one compiled program (``vmap`` over the
members, every epoch inside ``lax.scan``); :func:`train_world_model` is one member of it and
:func:`bootstrap_rows` the resample an ensemble member trains on.

Reading of the paper where it is silent (recorded here so results can be judged):

* Each network keeps the parameters of its best validation-NLL epoch (``history`` records
  which epoch that was); with no validation split the last epoch is kept.
* No input normalisation: the encoder means are already ~N(0, 1) on active dimensions.

A non-finite loss, gradient or update freezes a member at its last finite parameters (the
divergence guard; ``history["diverged_epoch"]``).
"""

from __future__ import annotations

import functools
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mqvae_jax.world.model import (WorldModel, WorldModelConfig, fold_input_standardization, init_world_model,
                                   beta_nll_terms, input_standardization, nll_terms)

# --------------------------------------------------------------------------- data


def latent_transitions(z_mean, next_z_mean, action, reward, mask=None) -> dict:
    """World-model tuples ``(s, a, s', r)`` from encoder means.

    ``z_mean``, ``next_z_mean``: ``[N, |Z|]`` encoder means of ``x`` and ``x'``; ``action``
    ``[N, A]``; ``reward`` ``[N]``; ``mask`` ``[|Z|]`` bool or ``None`` (keep all). Returns
    float32 numpy arrays ``s [N,S]``, ``a [N,A]``, ``s_next [N,S]``, ``r [N]``.
    """
    z = np.asarray(z_mean, np.float32)
    zn = np.asarray(next_z_mean, np.float32)
    a = np.asarray(action, np.float32)
    r = np.asarray(reward, np.float32).reshape(-1)
    if z.ndim != 2:
        raise ValueError(f"z_mean: expected [N, |Z|], got shape {z.shape}")
    if zn.shape != z.shape:
        raise ValueError(f"next_z_mean: shape {zn.shape} must equal z_mean's {z.shape}")
    if a.ndim != 2 or a.shape[0] != z.shape[0]:
        raise ValueError(f"action: expected [{z.shape[0]}, A], got shape {a.shape}")
    if r.shape[0] != z.shape[0]:
        raise ValueError(f"reward: expected [{z.shape[0]}], got shape {np.shape(reward)}")
    if mask is not None:
        m = np.asarray(mask, bool).reshape(-1)
        if m.shape[0] != z.shape[1]:
            raise ValueError(f"mask: length {m.shape[0]} must equal |Z| = {z.shape[1]}")
        if not m.any():
            raise ValueError("mask: keeps no latent dimension")
        z, zn = z[:, m], zn[:, m]
    for name, v in (("z_mean", z), ("next_z_mean", zn), ("action", a), ("reward", r)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: contains NaN or inf")
    return {"s": z, "a": a, "s_next": zn, "r": r}


def _check_data(data, name: str) -> tuple[int, int]:
    for k in ("s", "a", "s_next", "r"):
        if k not in data:
            raise ValueError(f"{name}: missing key '{k}' (use latent_transitions)")
    n, s_dim = np.shape(data["s"])
    if np.shape(data["s_next"]) != (n, s_dim):
        raise ValueError(f"{name}['s_next']: shape {np.shape(data['s_next'])} != s's {(n, s_dim)}")
    if np.shape(data["a"])[0] != n or np.shape(data["r"]) != (n,):
        raise ValueError(f"{name}: a / r must have {n} rows")
    return s_dim, np.shape(data["a"])[1]


# --------------------------------------------------------------------------- fitting


def train_world_model(train: Mapping, val: Mapping | None, cfg: WorldModelConfig, key=None,
                      progress: bool = True, mask=None, latent_dim: int | None = None):
    """Fit dynamics and reward by NLL with Adam (one optimiser each, same minibatches).

    ``train`` / ``val``: dicts from :func:`latent_transitions`. Returns ``(wm, history)`` where
    ``history`` holds per-epoch lists ``train_dyn``, ``train_rew`` (mean minibatch NLL),
    ``val_dyn``, ``val_rew`` (mean validation NLL), ``best_epoch_dyn`` / ``best_epoch_rew`` and
    ``diverged_epoch`` (``None``, or the 0-based epoch of the first non-finite loss, gradient or
    update: the model keeps its parameters from before it). One member of
    :func:`train_world_models`.
    """
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    wms, hists = train_world_models(train, val, cfg, [key], progress=progress, mask=mask, latent_dim=latent_dim)
    return wms[0], hists[0]


def train_world_models(train: Mapping, val: Mapping | None, cfg: WorldModelConfig, keys, *, progress: bool = True,
                       mask=None, latent_dim: int | None = None, bootstrap: bool = False):
    """Fit ``len(keys)`` world models at once: one compiled program, ``vmap``-ed over the members.

    Member ``i`` draws its initial parameters and its minibatch order from ``keys[i]`` exactly as
    :func:`train_world_model` does with that key, so it equals a model trained alone with it.
    ``bootstrap=True`` trains each member on its own resample (with replacement, drawn from
    ``keys[i]``) of the training split, as an ensemble needs. All epochs run inside
    ``lax.scan`` (in blocks, for progress); the parameters of each member's best validation
    epoch are kept. Returns ``([WorldModel] * E, [history] * E)``.
    """
    cfg.validate()
    s_dim, a_dim = _check_data(train, "train")
    if val is not None and _check_data(val, "val") != (s_dim, a_dim):
        raise ValueError("val: state/action dims differ from train's")
    keys = [jnp.asarray(k) for k in keys]
    if not keys:
        raise ValueError("keys: at least one member")
    shift = None
    if cfg.standardize_input:
        # the training split's statistics (every bootstrap member shares them), applied to val too
        shift, scale = input_standardization(train["s"])
        train = {**train, "s": (np.asarray(train["s"], np.float32) - shift) / scale}
        if val is not None:
            val = {**val, "s": (np.asarray(val["s"], np.float32) - shift) / scale}
    splits = [jax.random.split(k) for k in keys]
    members = [init_world_model(s_dim, a_dim, cfg, k_init, mask=mask, latent_dim=latent_dim) for k_init, _ in splits]
    k_shuffle = jnp.stack([k for _, k in splits])
    train_j = {k: jnp.asarray(train[k], jnp.float32) for k in ("s", "a", "s_next", "r")}
    val_j = None if val is None else {k: jnp.asarray(val[k], jnp.float32) for k in ("s", "a", "s_next", "r")}
    n = train_j["s"].shape[0]
    rows = jnp.stack([bootstrap_rows(k, n) if bootstrap else jnp.arange(n) for k in keys])
    fit = _fitter(members[0], cfg, n, val_j is not None)
    params = jax.tree.map(lambda *x: jnp.stack(x), *[(m.dyn_params, m.rew_params) for m in members])
    carry = jax.vmap(fit.init)(params)
    block = max(1, min(cfg.epochs, 100))
    out = []
    bar = None
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.epochs, desc="world model" + (f" x{len(keys)}" if len(keys) > 1 else ""), unit="epoch")
    for e0 in range(0, cfg.epochs, block):
        epochs = jnp.arange(e0, min(cfg.epochs, e0 + block))
        carry, per_epoch = fit.run(carry, epochs, k_shuffle, rows, train_j, val_j)
        out.append(jax.device_get(per_epoch))
        if bar is not None:
            bar.update(len(epochs))
            bar.set_postfix(dyn=f"{float(np.min(out[-1]['val_dyn'][:, -1])):.3f}",
                            rew=f"{float(np.min(out[-1]['val_rew'][:, -1])):.3f}")
    if bar is not None:
        bar.close()
    curves = {k: np.concatenate([o[k] for o in out], axis=1) for k in out[0]}
    best = jax.device_get(carry["best"])
    wms, hists = [], []
    for i, m in enumerate(members):
        dead = np.flatnonzero(~curves["ok"][i])
        hists.append({
            "train_dyn": curves["train_dyn"][i].tolist(), "train_rew": curves["train_rew"][i].tolist(),
            "val_dyn": curves["val_dyn"][i].tolist(), "val_rew": curves["val_rew"][i].tolist(),
            "best_epoch_dyn": int(best["dyn_epoch"][i]), "best_epoch_rew": int(best["rew_epoch"][i]),
            "diverged_epoch": int(dead[0]) if dead.size else None,
        })
        wm = m.replace(dyn_params=jax.tree.map(lambda x: jnp.asarray(x[i]), best["dyn"]),
                       rew_params=jax.tree.map(lambda x: jnp.asarray(x[i]), best["rew"]))
        wms.append(wm if shift is None else fold_input_standardization(wm, shift, scale))
    return wms, hists


def bootstrap_rows(key, n: int) -> jax.Array:
    """``[n]`` row indices drawn with replacement from ``key``: the bootstrap resample that
    :func:`train_world_models` (``bootstrap=True``) trains the member of ``key`` on."""
    return jax.random.randint(jax.random.fold_in(jnp.asarray(key), 1 << 20), (n,), 0, n)


class _Fitter(NamedTuple):
    init: Any  # (dyn, rew) params of one member -> carry
    run: Any  # jitted, vmapped: (carry, epochs, k_shuffle, rows, train, val) -> (carry, per-epoch curves)


@functools.lru_cache(maxsize=32)
def _fitter_cached(template: WorldModel, dyn_lr: float, rew_lr: float, batch_size: int, n: int, has_val: bool,
                   nll_beta: float = 0.0):
    tx_dyn, tx_rew = optax.adam(dyn_lr), optax.adam(rew_lr)
    bs = min(batch_size, n)
    n_batches = n // bs  # drop the ragged tail; the permutation changes every epoch

    def loss_fn(dyn_p, rew_p, batch):
        m = template.replace(dyn_params=dyn_p, rew_params=rew_p)
        if nll_beta:
            dyn, rew = beta_nll_terms(m, batch["s"], batch["a"], batch["s_next"], batch["r"], nll_beta)
        else:
            dyn, rew = nll_terms(m, batch["s"], batch["a"], batch["s_next"], batch["r"])
        return jnp.mean(dyn) + jnp.mean(rew), (jnp.mean(dyn), jnp.mean(rew))

    def init(params):
        dyn_p, rew_p = params
        best = {"dyn": dyn_p, "rew": rew_p, "dyn_val": jnp.asarray(jnp.inf), "rew_val": jnp.asarray(jnp.inf),
                "dyn_epoch": jnp.asarray(0, jnp.int32), "rew_epoch": jnp.asarray(0, jnp.int32)}
        return {"dyn": dyn_p, "rew": rew_p, "opt": (tx_dyn.init(dyn_p), tx_rew.init(rew_p)), "best": best,
                "alive": jnp.asarray(True)}

    def step(carry, idx, train_j):
        batch = jax.tree.map(lambda x: x[idx], train_j)
        (g_d, g_r), (ld, lr) = jax.grad(loss_fn, argnums=(0, 1), has_aux=True)(carry["dyn"], carry["rew"], batch)
        u_d, o_d = tx_dyn.update(g_d, carry["opt"][0], carry["dyn"])
        u_r, o_r = tx_rew.update(g_r, carry["opt"][1], carry["rew"])
        new = {"dyn": optax.apply_updates(carry["dyn"], u_d), "rew": optax.apply_updates(carry["rew"], u_r),
               "opt": (o_d, o_r)}
        # Divergence guard: a non-finite loss or update freezes the member at its last finite state.
        ok = carry["alive"] & jnp.isfinite(ld + lr) & _all_finite(new)
        kept = jax.tree.map(lambda x, y: jnp.where(ok, x, y), new, {k: carry[k] for k in new})
        return {**carry, **kept, "alive": ok}, (ld, lr)

    def epoch(carry, e, k_shuffle, rows, train_j, val_j):
        perm = rows[jax.random.permutation(jax.random.fold_in(k_shuffle, e), n)[: n_batches * bs]]
        carry, (ld, lr) = jax.lax.scan(lambda c, idx: step(c, idx, train_j), carry, perm.reshape(n_batches, bs))
        ld, lr = jnp.mean(ld), jnp.mean(lr)
        if val_j is not None:
            m = template.replace(dyn_params=carry["dyn"], rew_params=carry["rew"])
            vd_all, vr_all = nll_terms(m, val_j["s"], val_j["a"], val_j["s_next"], val_j["r"])
            vd, vr = jnp.mean(vd_all), jnp.mean(vr_all)
        else:  # no validation split: the last epoch is kept
            vd, vr = -jnp.asarray(e, jnp.float32), -jnp.asarray(e, jnp.float32)
        b = carry["best"]
        better_d, better_r = carry["alive"] & (vd < b["dyn_val"]), carry["alive"] & (vr < b["rew_val"])
        pick = lambda c, x, y: jax.tree.map(lambda u, v: jnp.where(c, u, v), x, y)  # noqa: E731
        best = {"dyn": pick(better_d, carry["dyn"], b["dyn"]), "rew": pick(better_r, carry["rew"], b["rew"]),
                "dyn_val": jnp.where(better_d, vd, b["dyn_val"]), "rew_val": jnp.where(better_r, vr, b["rew_val"]),
                "dyn_epoch": jnp.where(better_d, e, b["dyn_epoch"]), "rew_epoch": jnp.where(better_r, e, b["rew_epoch"])}
        curves = {"train_dyn": ld, "train_rew": lr, "val_dyn": vd if val_j is not None else ld,
                  "val_rew": vr if val_j is not None else lr, "ok": carry["alive"]}
        return {**carry, "best": best}, curves

    def run_member(carry, epochs, k_shuffle, rows, train_j, val_j):
        return jax.lax.scan(lambda c, e: epoch(c, e, k_shuffle, rows, train_j, val_j), carry, epochs)

    run = jax.jit(jax.vmap(run_member, in_axes=(0, None, 0, 0, None, None)))
    return _Fitter(init, run)


def _fitter(template: WorldModel, cfg: WorldModelConfig, n: int, has_val: bool) -> _Fitter:
    # the template's parameters are replaced inside; only its static structure matters for the cache
    return _fitter_cached(template.replace(dyn_params=None, rew_params=None), float(cfg.dyn_lr), float(cfg.rew_lr),
                          int(cfg.batch_size), int(n), bool(has_val), float(cfg.nll_beta))


def _all_finite(tree) -> jax.Array:
    return jnp.isfinite(sum(jnp.sum(x) for x in jax.tree.leaves(tree)))
