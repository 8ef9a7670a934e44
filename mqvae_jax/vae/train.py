"""Training engine for the (modified q-)VAE: many seeds in one compiled program.

The paper trains 25 seeds per method with t-Adam (lr 1e-4, batch 256, Table ``learn``)
and keeps the median model (appendix). Here one call of :func:`train_vae` trains all
seeds of one :class:`~mqvae_jax.core.losses.QVAEConfig` at once:

* The whole epoch is one ``jax.jit`` program: a ``lax.scan`` over optimisation steps,
  ``jax.vmap``-ed over seeds. Every seed has its own initialisation and its own data
  order; both come from keys derived from ``(seed, epoch)`` only, so a resumed run
  reproduces an uninterrupted one bit for bit (on the same device/platform).
* The training split lives on device once (uint8 images, converted per batch); batches
  are gathered inside the compiled scan, so the host never feeds data.
* With several devices the seed axis is sharded over a 1-D mesh ``("seed",)`` with
  :mod:`jax.sharding`; the dataset is replicated. The seed count is padded up to a
  multiple of the device count with inert seeds (never updated, never reported).
* **Divergence guard**, inside the program: each seed carries an ``alive`` flag. A step
  whose encoder output, loss term, gradient or updated parameters is non-finite is not
  applied; the seed is frozen at its last finite parameters and the epoch, step and
  first broken term (in the order of :data:`GUARD_TERMS`) are recorded. The other seeds
  go on. Diverged seeds are listed in ``summary.json`` and left out of the median.
* Checkpoints: :mod:`orbax.checkpoint` ``CheckpointManager`` (last N kept, atomic
  writes). A checkpoint holds the host copy of the per-seed state (params, t-Adam state,
  guard flags) and the run fingerprint; resuming checks the fingerprint, truncates
  ``metrics.jsonl`` back to the checkpointed epoch and continues.

Outputs in ``out_dir``: ``config.json`` (resolved config), ``metrics.jsonl`` (one line
per epoch per live seed), ``checkpoints/``, ``summary.json`` and ``median/`` (the median
model's params + ``model.json``, reloadable alone with :func:`load_vae`).

Validation metrics (per epoch, per seed, over the whole validation split). The loss
terms use a reparameterised ``z`` drawn with a per-seed key that is fixed across epochs
(so curves are not jittered by fresh noise); the reconstruction errors use the
deterministic reconstruction at ``z = E[z|x]`` with the continuous-Bernoulli mean, as
:func:`reconstruct` does:

``loss`` (per-sample modified q-VAE loss, the selection criterion), ``recon``,
``prior_factor``, ``reg`` (``ln_q p(z)``), ``entropy`` (``-ln_q p(z|x)``), ``log_pz``,
``log_pz_x``, ``kl`` (analytic ``KL(p(z|x) || N(0, I))``), ``img_mse`` (per pixel),
``img_nll`` (continuous-Bernoulli NLL per image), ``vec_mse`` (per component),
``vec_nll`` (Gaussian NLL per vector), ``hoyer`` (Hoyer sparsity of the encoder means),
``active_dims`` (dimensions whose encoder-mean std exceeds 0.15).

Multi-host: call ``jax.distributed.initialize()`` in every process before
:func:`train_vae` (same arguments everywhere, the dataset readable by every process).
``jax.devices()`` then lists the devices of all hosts and the seed mesh spans them;
per-seed results are gathered with ``multihost_utils.process_allgather`` and only
process 0 writes files. This path is written for, but has only been tested with a single
process (including 4 forced CPU devices).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mqvae_jax.core import data as data_lib
from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.core.distributions import (
    continuous_bernoulli_log_prob,
    continuous_bernoulli_mean,
    gaussian_log_prob,
    standard_normal_log_prob,
)
from mqvae_jax.core.latent import ACTIVE_THRESHOLD
from mqvae_jax.core.losses import QVAEConfig, mqvae_terms, preset, vae_objective
from mqvae_jax.core.networks import VAE, check_compute_dtype, check_conv_impl, image_to_unit
from mqvae_jax.core.optim import tadam

#: Checked in this order at every step; the first non-finite one is reported as the
#: term that blew up ("z_mean" = encoder output, "grad" = any gradient leaf,
#: "update" = the parameters after the t-Adam step).
GUARD_TERMS = (
    "z_mean", "nll_vec", "nll_img", "log_pz", "log_pz_x", "recon", "prior_factor",
    "reg", "entropy", "loss", "grad", "update",
)
VAL_METRICS = (
    "loss", "recon", "prior_factor", "reg", "entropy", "log_pz", "log_pz_x", "kl",
    "img_mse", "img_nll", "vec_mse", "vec_nll", "hoyer", "active_dims",
)
TRAIN_METRICS = ("loss", "recon", "reg", "entropy", "nll_img", "nll_vec")
#: Latent size per task (Table net_vae: |Z| in {50, 30}).
TASK_LATENT_DIM = {"highway": 50, "stretch-reach": 30}
_FORMAT_VERSION = 1


class TrainingError(RuntimeError):
    """A training run cannot start, resume or be loaded; the message says why."""


class CheckpointError(TrainingError):
    """A checkpoint or saved model is missing, corrupt, or belongs to another run."""


# ----------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of a training run (defaults: paper, Table ``learn``).

    Attributes:
      epochs: number of passes over the training split.
      batch_size: samples per step (256); the last partial batch of an epoch is dropped.
      learning_rate: t-Adam step size (1e-4).
      num_seeds: seeds trained at once (the paper: 25).
      seed: base seed; seed ``i`` of the run uses the integer ``seed + i`` for its
        initialisation, data order and reparameterisation noise.
      latent_dim: ``|Z|`` (50 for highway, 30 for stretch-reach).
      k_dof: t-Adam degrees of freedom per parameter (``inf`` is Adam).
      b1, b2, eps: t-Adam moments and epsilon.
      checkpoint_every: save a checkpoint every this many epochs (and after the last).
      keep_checkpoints: checkpoints kept (older ones deleted).
      eval_batch_size: validation batch size (memory only; results do not depend on it
        beyond float summation order).
      max_devices: use at most this many devices for seed sharding (``None``: all).
      conv_impl: how the VAE computes its convolutions (:data:`mqvae_jax.core.networks.CONV_IMPLS`):
        ``"xla"`` (``nn.Conv``) or ``"matmul"`` (window slicing + one matmul, which stays
        a batched matmul when the seeds are vmapped instead of becoming a grouped
        convolution; on CPU it is also several times faster for one seed). Same
        parameters and, up to float rounding, the same numbers.
      plant_nan: ``(seed_index, epoch, step)`` -- fault injection for testing the
        divergence guard: that seed's vector input is set to NaN at that (1-based) epoch
        and (0-based) step. ``None`` in real runs.
    """

    epochs: int = 100
    batch_size: int = 256
    learning_rate: float = 1e-4
    num_seeds: int = 25
    seed: int = 0
    latent_dim: int = 50
    k_dof: float = 1.0
    checkpoint_every: int = 5
    keep_checkpoints: int = 3
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    eval_batch_size: int = 512
    max_devices: int | None = None
    conv_impl: str = "matmul"
    compute_dtype: str = "float32"
    plant_nan: tuple[int, int, int] | None = None

    def __post_init__(self):
        if self.plant_nan is not None:
            object.__setattr__(self, "plant_nan", tuple(int(v) for v in self.plant_nan))

    def validate(self) -> "TrainConfig":
        """Raise ``ValueError`` naming the first field that breaks its rule."""
        for name in ("epochs", "batch_size", "num_seeds", "latent_dim", "checkpoint_every",
                     "keep_checkpoints", "eval_batch_size"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate: must be finite and > 0, got {self.learning_rate}")
        if not self.k_dof > 0:
            raise ValueError(f"k_dof: must be > 0 (inf for Adam), got {self.k_dof}")
        for name in ("b1", "b2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name}: must lie in [0, 1), got {getattr(self, name)}")
        if not self.eps > 0:
            raise ValueError(f"eps: must be > 0, got {self.eps}")
        if self.max_devices is not None and self.max_devices < 1:
            raise ValueError(f"max_devices: must be >= 1 or None, got {self.max_devices}")
        check_conv_impl(self.conv_impl)
        check_compute_dtype(self.compute_dtype)
        if self.plant_nan is not None:
            if len(self.plant_nan) != 3:
                raise ValueError(f"plant_nan: must be (seed_index, epoch, step), got {self.plant_nan}")
            si, ep, st = self.plant_nan
            if not (0 <= si < self.num_seeds and ep >= 1 and st >= 0):
                raise ValueError(
                    f"plant_nan: needs 0 <= seed_index < num_seeds, epoch >= 1, step >= 0; got {self.plant_nan}"
                )
        return self

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["plant_nan"] = None if self.plant_nan is None else list(self.plant_nan)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {unknown}; known: {sorted(names)}")
        d = dict(d)
        if d.get("plant_nan") is not None:
            d["plant_nan"] = tuple(d["plant_nan"])
        return cls(**d)


# Fields that may change between a run and its resumption (they do not change numbers, or
# only their float rounding: eval_batch_size, conv_impl). Being here also keeps them out of
# the run fingerprint, so runs saved before conv_impl existed still resume.
_RESUMABLE_FIELDS = ("epochs", "checkpoint_every", "keep_checkpoints", "eval_batch_size", "max_devices",
                     "conv_impl")


# ------------------------------------------------------------------------------ state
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
               compute_dtype: str = "float32") -> VAE:
    check_compute_dtype(compute_dtype)
    return VAE(latent_dim=int(latent_dim), vec_dim=int(vec_dim), img_shape=tuple(int(v) for v in img_shape),
               conv_impl=conv_impl, dtype=jnp.dtype(compute_dtype))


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
    out = model.apply(params, img, vec, key)
    log_like = {
        "img": continuous_bernoulli_log_prob(img, out["img_logits"], event_ndim=3),
        "vec": gaussian_log_prob(vec, out["vec_mean"], out["vec_log_std"], event_ndim=1),
    }
    log_pz = standard_normal_log_prob(out["z"])
    log_pz_x = gaussian_log_prob(out["z"], out["z_mean"], out["z_log_std"])
    terms = mqvae_terms([log_like[c] for c in qvae_config.class_names], log_pz, log_pz_x, qvae_config)
    mu, log_s = out["z_mean"], out["z_log_std"]
    kl = 0.5 * jnp.sum(mu * mu + jnp.exp(2.0 * log_s) - 1.0 - 2.0 * log_s, axis=-1)
    rec = model.apply(params, mu, method=VAE.decode)  # deterministic reconstruction at E[z|x]
    img_mean = continuous_bernoulli_mean(rec["img_logits"])
    return {
        "loss": terms["loss"], "recon": terms["recon"], "prior_factor": terms["prior_factor"],
        "reg": terms["reg"], "entropy": terms["entropy"], "log_pz": log_pz, "log_pz_x": log_pz_x,
        "kl": kl,
        "img_mse": jnp.mean((img_mean - img) ** 2, axis=(1, 2, 3)),
        "img_nll": -continuous_bernoulli_log_prob(img, rec["img_logits"], event_ndim=3),
        "vec_mse": jnp.mean((rec["vec_mean"] - vec) ** 2, axis=-1),
        "vec_nll": -gaussian_log_prob(vec, rec["vec_mean"], rec["vec_log_std"], event_ndim=1),
        "z_mean": mu,
    }


def _seed_eval(params, seed_index, img_pad, vec_pad, *, model, qvae_config, n_val, eval_bs, base_seed):
    """Validation metrics of one seed over the (padded) validation split."""
    nb = img_pad.shape[0] // eval_bs
    key = _val_key(base_seed + seed_index)
    keys = jax.random.split(key, nb)
    xs = (img_pad.reshape((nb, eval_bs) + img_pad.shape[1:]), vec_pad.reshape(nb, eval_bs, -1), keys)
    per = jax.lax.map(lambda x: _per_sample_eval(params, x[0], x[1], x[2], model=model, qvae_config=qvae_config), xs)
    per = jax.tree.map(lambda a: a.reshape((nb * eval_bs,) + a.shape[2:])[:n_val], per)
    z = per.pop("z_mean")
    out = {k: jnp.mean(v) for k, v in per.items()}
    # Hoyer sparsity (latent.hoyer_sparsity) and active dims (latent.active_mask), inline
    # so that they vmap over seeds without host round trips.
    n_dim = z.shape[-1]
    l1 = jnp.sum(jnp.abs(z), -1)
    l2 = jnp.sqrt(jnp.sum(z * z, -1))
    ratio = jnp.where(l2 > 1e-12, l1 / jnp.where(l2 > 1e-12, l2, 1.0), 1.0)
    sq = math.sqrt(n_dim)
    out["hoyer"] = jnp.mean((sq - ratio) / (sq - 1.0))
    out["active_dims"] = jnp.sum(jnp.std(z, axis=0, ddof=1) > ACTIVE_THRESHOLD).astype(jnp.int32)
    return out


# ---------------------------------------------------------------------------- programs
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
    return (tc.batch_size, tc.learning_rate, tc.seed, tc.k_dof, tc.b1, tc.b2, tc.eps, tc.plant_nan)


@functools.lru_cache(maxsize=16)
def _programs(qvae_config: QVAEConfig, numeric: tuple, latent_dim: int, vec_dim: int, img_shape: tuple,
              n_train: int, n_val: int, num_seeds: int, eval_bs: int, device_ids: tuple,
              conv_impl: str, compute_dtype: str = "float32") -> Programs:
    batch_size, lr, base_seed, k_dof, b1, b2, eps, plant_nan = numeric
    tc = TrainConfig(batch_size=batch_size, learning_rate=lr, seed=base_seed, k_dof=k_dof, b1=b1, b2=b2, eps=eps)
    model = make_model(latent_dim, vec_dim, img_shape, conv_impl, compute_dtype)
    eval_model = make_model(latent_dim, vec_dim, img_shape, conv_impl)  # validation in float32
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
                                base_seed=base_seed)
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
                   n_train: int, n_val: int = 2, devices=None) -> Programs:
    """The jitted init / epoch / evaluate programs for a run layout (used by benchmarks)."""
    devices = devices if devices is not None else select_devices(tc.max_devices)
    eval_bs = min(tc.eval_batch_size, n_val)
    return _programs(qvae_config, _numeric_key(tc), tc.latent_dim, vec_dim, tuple(img_shape), n_train, n_val,
                     tc.num_seeds, eval_bs, tuple(d.id for d in devices), tc.conv_impl, tc.compute_dtype)


def _put(x, sharding):
    """numpy -> global jax.Array with ``sharding`` (works single- and multi-process)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def seed_inputs(progs: Programs, num_seeds: int):
    """``(seed_index [S_pad], active [S_pad])`` on device; padded seeds are inactive."""
    idx = np.arange(progs.num_seeds_padded, dtype=np.int32)
    return _put(idx, progs.seed_sharding), _put(idx < num_seeds, progs.seed_sharding)


# ---------------------------------------------------------------------------- helpers


def _dumps(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True)


def _dataset_fingerprint(split: Mapping[str, np.ndarray]) -> str:
    """Cheap content hash: shapes, every vector, a strided subset of the images."""
    h = hashlib.blake2b(digest_size=16)
    img, vec = split["img"], split["vec"]
    h.update(repr((img.shape, vec.shape)).encode())
    h.update(np.ascontiguousarray(vec).tobytes())
    h.update(np.ascontiguousarray(img[:: max(1, img.shape[0] // 64)]).tobytes())
    return h.hexdigest()


def _run_fingerprint(resolved: Mapping) -> str:
    train_fields = {k: v for k, v in resolved["train"].items() if k not in _RESUMABLE_FIELDS}
    if train_fields.get("compute_dtype") == "float32":  # the default: runs saved before the field still resume
        del train_fields["compute_dtype"]
    keep = {
        "qvae": resolved["qvae"],
        "train": train_fields,
        "model": resolved["model"],
        "dataset": {k: resolved["dataset"][k] for k in ("n_train", "n_val", "train_fingerprint", "val_fingerprint")},
    }
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:32]


def _diff_configs(old: Mapping, new: Mapping, prefix="") -> list[str]:
    diffs = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            diffs += _diff_configs(a, b, f"{prefix}{k}.")
        elif a != b:
            diffs.append(f"{prefix}{k}: {a!r} (saved) vs {b!r} (now)")
    return diffs


def default_label(qc: QVAEConfig) -> str:
    """Legend name of a config: q-VAE, VAE or beta-VAE (beta=..)."""
    if qc.q < 1.0 or any(v < 1.0 for v in qc.q_c):
        return "q-VAE"
    if qc.beta == 1.0 and qc.gamma == 1.0:
        return "VAE"
    return f"beta-VAE (beta={qc.beta:g})"


def _state_template(progs: Programs, num_seeds: int, model: VAE, tx, img_shape, vec_dim, base_seed):
    """numpy zeros shaped like the unpadded per-seed state (restore target)."""
    shapes = jax.eval_shape(
        jax.vmap(lambda si: init_state(model, tx, base_seed + si, img_shape, vec_dim)),
        jnp.zeros((num_seeds,), jnp.int32),
    )
    return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)


def _checkpoint_manager(ckpt_dir: Path, keep: int):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        ckpt_dir.absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False),
        item_names=("state", "meta"),
    )


def _read_metrics(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # a line cut by a kill mid-write
                break
            raise TrainingError(f"{path}: line {i + 1} is not valid JSON")
    return rows


def read_metrics(run_dir) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` (one per epoch per live seed)."""
    return _read_metrics(Path(run_dir) / "metrics.jsonl")


def _divergence_record(seed_value, epoch, step, term_idx, steps_per_epoch) -> dict:
    term = GUARD_TERMS[int(term_idx)]
    gstep = (int(epoch) - 1) * steps_per_epoch + int(step)
    return {
        "seed": int(seed_value), "epoch": int(epoch), "step": int(step), "global_step": gstep, "term": term,
        "message": (f"seed {int(seed_value)} diverged at epoch {int(epoch)}, step {int(step)} (global step {gstep}): "
                    f"non-finite {term}; it keeps its last finite parameters and is left out of the median"),
    }


def _median_index(values: Mapping[int, float]) -> int | None:
    """Seed whose final validation loss is the median (lower middle for an even count)."""
    finite = sorted((v, s) for s, v in values.items() if math.isfinite(v))
    if not finite:
        return None
    return finite[(len(finite) - 1) // 2][1]


def _save_median(out_dir: Path, params_host, model_meta: Mapping):
    import orbax.checkpoint as ocp

    mdir = out_dir / "median"
    mdir.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save((mdir / "params").absolute(), params_host, force=True)
        ckptr.wait_until_finished()
    atomic_write_text(mdir / "model.json", _dumps(dict(model_meta)))


# -------------------------------------------------------------------------- train_vae
def train_vae(dataset_dir, out_dir, qvae_config: QVAEConfig, train_config: TrainConfig, *, resume: bool = True,
              progress: bool = True, label: str | None = None,
              on_event: Callable[[str, int], None] | None = None) -> dict:
    """Train ``train_config.num_seeds`` seeds of one config at once; keep the median model.

    Args:
      dataset_dir: dataset folder (:mod:`mqvae_jax.core.data`); its train and val splits are used.
      out_dir: run folder (created). An existing run there is resumed when ``resume`` and
        its config matches (only ``epochs``, ``checkpoint_every``, ``keep_checkpoints``,
        ``eval_batch_size`` and ``max_devices`` may change); with ``resume=False`` its
        outputs are replaced.
      qvae_config: the objective (VAE, beta-VAE and q-VAE are configs).
      train_config: :class:`TrainConfig`.
      progress: show a tqdm bar (epoch, loss, sparsity, images/s).
      label: legend name of the run (default from the config, see :func:`default_label`).
      on_event: called as ``on_event(name, epoch)`` with name ``"metrics_written"`` and
        ``"checkpoint_saved"`` (1-based epoch); for monitoring and interruption tests.
    Returns:
      the summary dict also written to ``summary.json``.
    Raises:
      DatasetError (bad dataset file), ValueError/SparsityConditionError (bad config),
      CheckpointError (corrupt or mismatched checkpoint), TrainingError.
    """
    from tqdm.auto import tqdm

    qc = qvae_config.validate()
    tc = train_config.validate()
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    meta = data_lib.load_meta(dataset_dir)
    train = data_lib.load_split(dataset_dir / "train.npz")
    val = data_lib.load_split(dataset_dir / "val.npz")
    n_train, n_val = train["img"].shape[0], val["img"].shape[0]
    img_shape = tuple(train["img"].shape[1:])
    vec_dim = int(train["vec"].shape[1])
    if val["vec"].shape[1] != vec_dim or tuple(val["img"].shape[1:]) != img_shape:
        raise data_lib.DatasetError(
            f"val/vec: validation split shapes {val['img'].shape[1:]}, {val['vec'].shape[1:]} differ from train "
            f"{img_shape}, ({vec_dim},)"
        )
    if n_train < tc.batch_size:
        raise ValueError(f"batch_size: {tc.batch_size} exceeds the training split size {n_train}")
    if n_val < 2:
        raise data_lib.DatasetError(f"val/img: the validation split needs >= 2 tuples (per-dimension std), got {n_val}")

    is_main = jax.process_index() == 0
    devices = select_devices(tc.max_devices)
    resolved = {
        "format_version": _FORMAT_VERSION,
        "label": label or default_label(qc),
        "qvae": qc.to_dict(),
        "train": tc.to_dict(),
        "model": {"latent_dim": tc.latent_dim, "vec_dim": vec_dim, "img_shape": list(img_shape)},
        "dataset": {
            "dir": str(dataset_dir.absolute()), "meta": meta, "n_train": n_train, "n_val": n_val,
            "train_fingerprint": _dataset_fingerprint(train), "val_fingerprint": _dataset_fingerprint(val),
        },
        "runtime": {"platform": devices[0].platform, "devices": len(devices), "processes": jax.process_count(),
                    "jax": jax.__version__},
    }
    fingerprint = _run_fingerprint(resolved)
    resolved["fingerprint"] = fingerprint
    config_path, metrics_path = out_dir / "config.json", out_dir / "metrics.jsonl"
    ckpt_dir = out_dir / "checkpoints"

    if config_path.exists() and resume:
        try:
            old = json.loads(config_path.read_text())
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{config_path}: not valid JSON ({e}); pass resume=False to start over")
        if old.get("fingerprint") != fingerprint:
            def comparable(cfg):
                cmp = {k: json.loads(json.dumps(cfg.get(k))) for k in ("qvae", "train", "model")}
                if isinstance(cmp["train"], dict):
                    for f in _RESUMABLE_FIELDS:
                        cmp["train"].pop(f, None)
                ds = cfg.get("dataset") or {}
                cmp["dataset"] = {k: ds.get(k) for k in ("n_train", "n_val", "train_fingerprint", "val_fingerprint")}
                return cmp

            old_cmp, new_cmp = comparable(old), comparable(resolved)
            diffs = _diff_configs(old_cmp, new_cmp) or ["fingerprint differs"]
            raise CheckpointError(
                f"{out_dir}: holds a run with a different configuration, cannot resume: " + "; ".join(diffs)
                + ". Use another out_dir or resume=False to overwrite."
            )
    elif not resume and is_main:
        for p in (metrics_path, out_dir / "summary.json", config_path):
            if p.exists():
                p.unlink()
        for d in (ckpt_dir, out_dir / "median"):
            if d.exists():
                shutil.rmtree(d)
    if is_main:
        atomic_write_text(config_path, _dumps(resolved))

    progs = build_programs(qc, tc, vec_dim=vec_dim, img_shape=img_shape, n_train=n_train, n_val=n_val,
                           devices=devices)
    model = make_model(tc.latent_dim, vec_dim, img_shape, tc.conv_impl)
    tx = make_optimizer(tc)
    S, S_pad, steps = tc.num_seeds, progs.num_seeds_padded, progs.steps
    seed_idx, active = seed_inputs(progs, S)

    # ---- init or restore
    mngr = _checkpoint_manager(ckpt_dir, tc.keep_checkpoints)
    start_epoch = 0
    latest = mngr.latest_step() if resume else None
    if latest is not None:
        host_state = _restore_checkpoint(mngr, latest, progs, S, model, tx, img_shape, vec_dim, tc, fingerprint)
        start_epoch = int(latest)
        state = jax.tree.map(
            lambda x: _put(np.concatenate([x, np.zeros((S_pad - S,) + x.shape[1:], x.dtype)]) if S_pad > S else x,
                           progs.seed_sharding),
            host_state,
        )
        if S_pad > S:  # padded seeds stay inert
            state = state.replace(alive=_put(np.arange(S_pad) < S, progs.seed_sharding) & state.alive)
        rows = [r for r in _read_metrics(metrics_path) if r.get("epoch", 0) <= start_epoch]
        if is_main:
            atomic_write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
    else:
        state = progs.init(seed_idx, active)
        if is_main and metrics_path.exists():
            metrics_path.unlink()

    train_img = _put(train["img"], progs.replicated)
    train_vec = _put(train["vec"], progs.replicated)
    pad = -(-n_val // min(tc.eval_batch_size, n_val)) * min(tc.eval_batch_size, n_val) - n_val
    val_img = _put(np.concatenate([val["img"], np.zeros((pad,) + img_shape, np.uint8)]), progs.replicated)
    val_vec = _put(np.concatenate([val["vec"], np.zeros((pad, vec_dim), np.float32)]), progs.replicated)
    del train, val

    seeds = [tc.seed + i for i in range(S)]
    reported_dead = set()
    if start_epoch:
        h = _to_host({"alive": state.alive})
        reported_dead = {i for i in range(S) if not h["alive"][i]}
    images_per_epoch = S * steps * tc.batch_size
    train_time, epochs_run, first_epoch_s = 0.0, 0, 0.0
    last_val = None
    bar = tqdm(total=tc.epochs, initial=start_epoch, disable=not (progress and is_main), desc="train-vae",
               unit="epoch", dynamic_ncols=True)
    try:
        for epoch0 in range(start_epoch, tc.epochs):
            epoch = epoch0 + 1
            t0 = time.perf_counter()
            state, tm = progs.epoch(state, seed_idx, jnp.asarray(epoch0, jnp.int32), train_img, train_vec)
            jax.block_until_ready(state.alive)
            dt = time.perf_counter() - t0
            if epochs_run == 0:
                first_epoch_s = dt  # includes compilation; left out of images/s when possible
            train_time += dt
            epochs_run += 1
            vm = progs.evaluate(state.params, seed_idx, val_img, val_vec)
            host = _to_host({"train": tm, "val": vm, "alive": state.alive, "div_epoch": state.div_epoch,
                             "div_step": state.div_step, "div_term": state.div_term})
            last_val = host["val"]
            rows = []
            for i in range(S):
                if not host["alive"][i]:
                    if i not in reported_dead:
                        reported_dead.add(i)
                        rec = _divergence_record(seeds[i], host["div_epoch"][i], host["div_step"][i],
                                                 host["div_term"][i], steps)
                        (bar.write if progress else print)(f"[divergence guard] {rec['message']}", file=sys.stderr)
                    continue
                row = {"epoch": epoch, "seed": seeds[i]}
                for k in VAL_METRICS:
                    v = host["val"][k][i]
                    row[k] = int(v) if k == "active_dims" else float(v)
                for k, v in host["train"].items():
                    row[k] = int(v[i]) if k == "train_steps_ok" else float(v[i])
                rows.append(row)
            if is_main:
                with open(metrics_path, "a") as f:
                    f.write("".join(json.dumps(r) + "\n" for r in rows))
                    f.flush()
                    os.fsync(f.fileno())
            if on_event:
                on_event("metrics_written", epoch)
            if epoch % tc.checkpoint_every == 0 or epoch == tc.epochs:
                _save_checkpoint(mngr, epoch, state, S, fingerprint)
                if on_event:
                    on_event("checkpoint_saved", epoch)
            live = [r for r in rows]
            ips = images_per_epoch / dt
            bar.set_postfix(
                loss=f"{np.median([r['train_loss'] for r in live]):.4g}" if live else "nan",
                sparsity=f"{np.median([r['hoyer'] for r in live]):.3f}" if live else "nan",
                img_s=f"{ips:.0f}", alive=f"{len(live)}/{S}",
            )
            bar.update(1)
    finally:
        bar.close()

    # ---- summary and median model
    host = _to_host({"alive": state.alive, "div_epoch": state.div_epoch, "div_step": state.div_step,
                     "div_term": state.div_term})
    if last_val is None:  # nothing left to train: evaluate the restored state for the summary
        last_val = _to_host(progs.evaluate(state.params, seed_idx, val_img, val_vec))
    final_loss = {seeds[i]: float(last_val["loss"][i]) for i in range(S)}
    diverged = [
        _divergence_record(seeds[i], host["div_epoch"][i], host["div_step"][i], host["div_term"][i], steps)
        for i in range(S) if not host["alive"][i]
    ]
    eligible = {seeds[i]: final_loss[seeds[i]] for i in range(S) if host["alive"][i]}
    median_seed = _median_index(eligible)
    summary = {
        "label": resolved["label"],
        "epochs": tc.epochs,
        "seeds": seeds,
        "median_seed": median_seed,
        "median_index": None if median_seed is None else seeds.index(median_seed),
        "selection": "median of the final validation loss over the seeds that did not diverge "
                     "(lower middle for an even count)",
        "final_val_loss": {str(s): v for s, v in final_loss.items()},
        "final_val": {str(seeds[i]): {k: (int(last_val[k][i]) if k == "active_dims" else float(last_val[k][i]))
                                      for k in VAL_METRICS} for i in range(S)},
        "diverged": diverged,
        "images_per_s": (images_per_epoch * (epochs_run - 1) / (train_time - first_epoch_s)) if epochs_run > 1
        else (images_per_epoch / train_time if train_time > 0 else None),
        "images_per_s_note": "training images/s over all seeds, first epoch of this call (compilation) excluded "
                             "when more than one epoch ran",
        "first_epoch_s_incl_compile": first_epoch_s,
        "train_wall_s": train_time,
        "epochs_run_this_call": epochs_run,
        "resumed_from_epoch": start_epoch,
        "steps_per_epoch": steps,
        "devices": len(devices),
        "platform": devices[0].platform,
    }
    if median_seed is not None:
        i = seeds.index(median_seed)
        params_i = _to_host(jax.tree.map(lambda x: x[i], state.params))
        if is_main:
            _save_median(out_dir, params_i, {
                "format_version": _FORMAT_VERSION, "latent_dim": tc.latent_dim, "vec_dim": vec_dim,
                "img_shape": list(img_shape), "seed": median_seed, "epoch": tc.epochs, "fingerprint": fingerprint,
                "qvae": qc.to_dict(), "label": resolved["label"], "val_loss": final_loss[median_seed],
            })
    else:
        print(f"[train-vae] every seed diverged; no median model saved in {out_dir}", file=sys.stderr)
    if is_main:
        atomic_write_text(out_dir / "summary.json", _dumps(summary))
    mngr.close()
    return summary


def _save_checkpoint(mngr, epoch: int, state: TrainState, S: int, fingerprint: str):
    import orbax.checkpoint as ocp

    host_state = _to_host(jax.tree.map(lambda x: x[:S], state))
    meta = {"epoch": int(epoch), "fingerprint": fingerprint, "format_version": _FORMAT_VERSION, "num_seeds": S}
    mngr.save(int(epoch), args=ocp.args.Composite(state=ocp.args.StandardSave(host_state),
                                                   meta=ocp.args.JsonSave(meta)))
    mngr.wait_until_finished()


def _restore_checkpoint(mngr, step, progs, S, model, tx, img_shape, vec_dim, tc, fingerprint):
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
    template = _state_template(progs, S, model, tx, img_shape, vec_dim, tc.seed)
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


# ------------------------------------------------------------------ the median model
def load_vae(out_dir) -> tuple[VAE, Any]:
    """``(model, params)`` of a run's median model (``out_dir/median``).

    Raises :class:`CheckpointError` when it is missing, unreadable, or does not match the
    architecture recorded beside it.
    """
    import orbax.checkpoint as ocp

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
        model = make_model(mm["latent_dim"], mm["vec_dim"], mm["img_shape"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{mpath}: corrupt model description ({type(e).__name__}: {e})") from e
    shapes = jax.eval_shape(
        lambda k: model.init(k, jnp.zeros((1,) + tuple(model.img_shape)), jnp.zeros((1, model.vec_dim)), k),
        jax.random.key(0),
    )
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    try:
        with ocp.StandardCheckpointer() as ckptr:
            params = ckptr.restore((mdir / "params").absolute(), template)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{mdir / 'params'}: median parameters unreadable or not matching the "
                              f"architecture in model.json ({type(e).__name__}: {e})") from e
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
    out = model.apply(params, mean, method=VAE.decode)
    return continuous_bernoulli_mean(out["img_logits"]), out["vec_mean"]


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

    The image is the continuous-Bernoulli mean of the decoder logits, the vector the
    Gaussian mean.
    """
    return _batched(_reconstruct_batch, model, params, img_uint8, vec, batch_size)


# ---------------------------------------------------------------------- learning curves
def plot_learning_curves(run_dirs: Sequence, out_png, metrics: Sequence[str] = ("img_mse", "vec_mse"),
                         labels: Sequence[str] | None = None):
    """Fig. ``sim_learn``: validation reconstruction error vs epoch, median over seeds and
    the 25-75 % band, one line per run (method). Returns the output path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {"img_mse": "Image $x_{img}$: MSE", "vec_mse": "Vector $x_{vec}$: MSE",
              "img_nll": "Image $x_{img}$: CB NLL", "vec_nll": "Vector $x_{vec}$: NLL"}
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 3.8), squeeze=False)
    for j, rd in enumerate(run_dirs):
        rd = Path(rd)
        rows = read_metrics(rd)
        if not rows:
            raise TrainingError(f"{rd}/metrics.jsonl: no metrics to plot")
        if labels is not None:
            name = labels[j]
        else:
            try:
                name = json.loads((rd / "config.json").read_text()).get("label", rd.name)
            except (OSError, json.JSONDecodeError):
                name = rd.name
        epochs = sorted({r["epoch"] for r in rows})
        for ax, m in zip(axes[0], metrics):
            if m not in rows[0]:
                raise TrainingError(f"{rd}/metrics.jsonl: no metric {m!r}; have {sorted(rows[0])}")
            q = np.array([np.percentile([r[m] for r in rows if r["epoch"] == e], [25, 50, 75]) for e in epochs])
            line, = ax.plot(epochs, q[:, 1], label=name, marker="o" if len(epochs) < 12 else None, markersize=3)
            ax.fill_between(epochs, q[:, 0], q[:, 2], color=line.get_color(), alpha=0.25, linewidth=0)
    for ax, m in zip(axes[0], metrics):
        ax.set_xlabel("epoch")
        ax.set_ylabel(m)
        ax.set_title(titles.get(m, m))
        if m.endswith("mse"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png


def plot_main(argv=None) -> int:
    """``mqvae plot RUN_DIR [RUN_DIR...] --out PNG [--metrics img_mse,vec_mse]``."""
    p = argparse.ArgumentParser(prog="mqvae plot", description="learning curves (Fig. sim_learn) of training runs")
    p.add_argument("runs", nargs="+", help="run folders written by train-vae")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--metrics", default="img_mse,vec_mse", help="comma-separated metric names (metrics.jsonl keys)")
    p.add_argument("--labels", default=None, help="comma-separated legend names, one per run")
    a = p.parse_args(argv)
    labels = a.labels.split(",") if a.labels else None
    if labels is not None and len(labels) != len(a.runs):
        p.error(f"--labels: {len(labels)} names for {len(a.runs)} runs")
    out = plot_learning_curves(a.runs, a.out, tuple(a.metrics.split(",")), labels)
    print(out)
    return 0


# -------------------------------------------------------------------------------- CLI
def _parse_value(text: str, current):
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"expected true/false, got {text!r}")
    if isinstance(current, tuple) or text.startswith("(") or "," in text:
        items = [t for t in text.strip("()[] ").split(",") if t.strip()]
        return tuple(float(t) if "." in t or "e" in t.lower() or "inf" in t.lower() else int(t) for t in items)
    if text.lower() in ("none", "null"):
        return None
    if current is None or (isinstance(current, int) and not isinstance(current, bool)):
        try:
            return int(text)
        except ValueError:
            if current is not None:
                raise
            return float(text)
    if isinstance(current, str):
        return text
    return float(text)


def apply_overrides(qc: QVAEConfig, tc: TrainConfig, sets: Sequence[str]) -> tuple[QVAEConfig, TrainConfig]:
    """Apply ``key=value`` overrides to the QVAEConfig or TrainConfig field of that name."""
    qf = {f.name for f in dataclasses.fields(QVAEConfig)}
    tf = {f.name for f in dataclasses.fields(TrainConfig)}
    for s in sets:
        if "=" not in s:
            raise ValueError(f"--set {s!r}: expected key=value")
        k, v = s.split("=", 1)
        k = k.strip()
        target = qc if k in qf else tc if k in tf else None
        if target is None:
            raise ValueError(f"--set {k}: unknown key; QVAEConfig: {sorted(qf)}; TrainConfig: {sorted(tf)}")
        try:
            val = _parse_value(v.strip(), getattr(target, k))
        except ValueError as e:
            raise ValueError(f"--set {k}: {e}") from e
        if k in ("q_c", "zeta", "class_names"):
            val = tuple(val) if isinstance(val, tuple) else (val,)
        if target is qc:
            qc = qc.replace(**{k: val})
        else:
            tc = tc.replace(**{k: val})
    return qc, tc


def cli_main(argv=None) -> int:
    """``mqvae train-vae --data DIR --out DIR --task T --method M --seeds N --epochs E [--set k=v ...]``."""
    p = argparse.ArgumentParser(
        prog="mqvae train-vae",
        description="Train VAE / beta-VAE / q-VAE over many seeds in one compiled program; keep the median model.",
    )
    p.add_argument("--data", required=True, help="dataset folder (train/val/test .npz + meta.json)")
    p.add_argument("--out", required=True, help="run folder (resumed if it holds the same run)")
    p.add_argument("--task", required=True, choices=["highway", "stretch-reach"])
    p.add_argument("--method", required=True, choices=["vae", "beta_vae", "qvae"])
    p.add_argument("--seeds", type=int, default=25, help="number of seeds (default 25, as the paper)")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="base seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a QVAEConfig or TrainConfig field, e.g. --set beta=5 --set latent_dim=30")
    p.add_argument("--no-resume", action="store_true", help="start over, replacing an existing run in --out")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    qc = preset(a.task, a.method)
    tc = TrainConfig(epochs=a.epochs, num_seeds=a.seeds, seed=a.seed, latent_dim=TASK_LATENT_DIM[a.task])
    try:
        qc, tc = apply_overrides(qc, tc, a.set)
    except ValueError as e:
        p.error(str(e))
    label = {"vae": "VAE", "beta_vae": "beta-VAE", "qvae": "q-VAE"}[a.method]
    summary = train_vae(a.data, a.out, qc, tc, resume=not a.no_resume, progress=not a.no_progress, label=label)
    brief = {k: summary[k] for k in ("median_seed", "diverged", "images_per_s", "train_wall_s")}
    print(json.dumps(brief, indent=2))
    return 0 if summary["median_seed"] is not None else 3


if __name__ == "__main__":
    sys.exit(cli_main())
