"""Hand-written forward primitives of the world model's MLPs, shared by every rollout.

The XLA rollouts (:mod:`mqvae_jax.world.rollout`) and the Pallas kernel
(:mod:`mqvae_jax.world.pallas_rollout`) evaluate :class:`mqvae_jax.core.networks.GaussianMLP`
without flax, so they need the same layer list, LayerNorm and tanh; this module owns them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

LN_EPS = 1e-6  # flax.linen.LayerNorm default; the hand-written forward must match it.


def dense_params(p):
    return p["kernel"], p["bias"]


def mlp_layers(variables, n_hidden):
    """``[(W, b, gamma, beta)] * n_hidden, (W_mean, b_mean)`` of a GaussianMLP variable dict."""
    p = variables["params"]
    hidden = []
    for i in range(n_hidden):
        blk = p[f"_DenseBlock_{i}"]
        w, b = dense_params(blk["Dense_0"])
        hidden.append((w, b, blk["LayerNorm_0"]["scale"], blk["LayerNorm_0"]["bias"]))
    return hidden, dense_params(p["mean"])


def layer_norm(x, g, b):
    mu = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.maximum(jnp.mean(x * x, axis=-1, keepdims=True) - mu * mu, 0.0)
    return (x - mu) * jax.lax.rsqrt(var + LN_EPS) * g + b


def ln_tanh(x, g, b):
    return jnp.tanh(layer_norm(x, g, b))


# Eigen's float32 rational approximation of tanh (13/6 odd/even polynomials, |error| < 1e-6).
# Written in jnp it fuses into the surrounding loop as plain FMAs and one division; XLA:CPU's
# own tanh measured ~2.4x slower per element here, and tanh is a large share of the rollout.
_TANH_CLAMP = 7.90531110763549805
_TANH_NUM = (4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05, 5.12229709037114e-08,
             -8.60467152213735e-11, 2.00018790482477e-13, -2.76076847742355e-16)
_TANH_DEN = (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06)


def rational_tanh(x):
    """float32 tanh as Eigen computes it (max abs error ~3e-7 against float64 tanh)."""
    x = jnp.clip(x, -_TANH_CLAMP, _TANH_CLAMP)
    x2 = x * x
    p = jnp.asarray(_TANH_NUM[-1], x.dtype)
    for c in _TANH_NUM[-2::-1]:
        p = p * x2 + c
    q = jnp.asarray(_TANH_DEN[-1], x.dtype)
    for c in _TANH_DEN[-2::-1]:
        q = q * x2 + c
    return x * p / q


def ln_tanh_fk(x, g, b, tanh):
    """LayerNorm over the feature axis 0 of ``x [F, K]`` (candidates minor), then tanh."""
    mu = jnp.mean(x, axis=0, keepdims=True)
    var = jnp.maximum(jnp.mean(x * x, axis=0, keepdims=True) - mu * mu, 0.0)
    return tanh((x - mu) * jax.lax.rsqrt(var + LN_EPS) * g[:, None] + b[:, None])



def centred(layers):
    """Hidden layers ``[(W, b, g, beta)]`` with every column of ``W`` and ``b`` shifted by its
    row mean, so each pre-activation ``h W + b`` already has mean zero over the units:
    LayerNorm subtracts that mean anyway, so its outputs are unchanged, and the mean
    reduction and the subtraction leave the rollout's loop (only ``mean(x^2)`` is left to
    reduce). Linear in ``W``, so it carries through the shared first layer and the mean head
    folded into it."""
    return [(w - jnp.mean(w, axis=1, keepdims=True), b - jnp.mean(b), g, be) for w, b, g, be in layers]


def ln_tanh_centred(x, g, b, tanh, axis):
    """LayerNorm + tanh over ``axis`` (the units) of pre-activations whose mean over the units
    is already zero (:func:`centred`). ``g`` / ``b`` span the axes up to and including ``axis``
    (``[units]``, or ``[members, units]`` for an ensemble's ``[E, h, K]``)."""
    axis = axis % x.ndim
    r = jax.lax.rsqrt(jnp.mean(x * x, axis=axis, keepdims=True) + LN_EPS)
    trail = (None,) * (x.ndim - 1 - axis)  # broadcast over the axes after the units
    return tanh(x * r * g[(..., *trail)] + b[(..., *trail)])


def check_pallas_options(block_k: int, num_warps: int, tanh: str) -> None:
    """The Pallas rollout's options (:func:`mqvae_jax.world.pallas_rollout.score_hak_pallas`): a
    ``ValueError`` naming the option and the rule."""
    if block_k < 16 or block_k & (block_k - 1):
        raise ValueError(f"block_k: must be a power of two >= 16, got {block_k}")
    if num_warps < 1 or num_warps & (num_warps - 1):
        raise ValueError(f"num_warps: must be a power of two >= 1, got {num_warps}")
    if tanh not in ("rational", "xla", "approx"):
        raise ValueError(f"tanh: must be one of ('rational', 'xla', 'approx') with impl='pallas', got {tanh!r}")


