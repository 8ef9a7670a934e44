"""Elite selection of CEM without a sort: one Pallas program finds the ``n``-th largest score.

On XLA:GPU ``lax.top_k(scores, 100)`` of 10,000 scores compiles to a sort (68 µs on an H200,
a full sort 73 µs), about a quarter of a CEM iteration. The refit needs only *which*
candidates are elites, not their order, so here one program holds all ``K`` scores on chip
and finds the elite threshold by bisection on the scores' bits:

* every float maps to an int32 key of the same order (negative floats have their 31 low
  bits flipped); NaN and -inf count as the worst score, as in :func:`mqvae_jax.plan.cem.update`;
* the threshold ``t`` (the ``n``-th largest key) is built bit by bit from the top: keep a bit
  when at least ``n`` keys are ``>= t`` with it set -- 32 counting passes over the block;
* ties at ``t`` are broken towards the lower index, as ``lax.top_k`` does, by the same
  bisection over the index bits of the tied candidates (``log2 K`` more passes).

The result is the elite mask ``[K]`` (1.0 / 0.0), the same set ``lax.top_k`` returns.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from mqvae_jax.world.pallas_rollout import padded

_INT_MIN = -(2**31)


def _select_kernel(num_elites: int, s_ref, o_ref):
    n_pad = s_ref.shape[0]
    x = s_ref[...]
    x = jnp.where(jnp.isfinite(x), x, -jnp.inf)
    bits = jax.lax.bitcast_convert_type(x, jnp.int32)
    key = jnp.where(bits < 0, bits ^ jnp.int32(0x7FFFFFFF), bits)  # same order as x

    def count(m):
        return jnp.sum(m.astype(jnp.int32))

    # the sign bit first (OR-ing low bits into INT_MIN or 0 then raises t monotonically)
    t = jnp.where(count(key >= 0) >= num_elites, jnp.int32(0), jnp.int32(_INT_MIN))
    for b in range(30, -1, -1):
        c = t | jnp.int32(1 << b)
        t = jnp.where(count(key >= c) >= num_elites, c, t)
    above = key > t
    need = num_elites - count(above)
    tie = key == t
    idx = jax.lax.broadcasted_iota(jnp.int32, (n_pad,), 0)
    m = jnp.int32(0)  # -> index of the need-th tie: the largest m with fewer than need ties below it
    for b in range((n_pad - 1).bit_length() - 1, -1, -1):
        c = m | jnp.int32(1 << b)
        m = jnp.where(count(tie & (idx < c)) < need, c, m)
    o_ref[...] = (above | (tie & (idx <= m))).astype(jnp.float32)


def elite_mask(scores: jax.Array, num_elites: int, *, num_warps: int = 16,
               interpret: bool | None = None) -> jax.Array:
    """``scores [K]`` -> ``[K]`` float32 mask of the ``num_elites`` highest scores (ties to
    the lower index, NaN / inf as ``-inf``): the set of ``lax.top_k(scores, num_elites)``.
    ``interpret`` runs the Pallas interpreter (``None``: on the CPU backend)."""
    (K,) = scores.shape
    if not 1 <= num_elites <= K:
        raise ValueError(f"num_elites: must be in [1, K={K}], got {num_elites}")
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    n_pad = padded(K)
    # padded lanes hold -inf at the highest indices: they lose every tie to a real candidate
    s = jnp.pad(scores.astype(jnp.float32), (0, n_pad - K), constant_values=-jnp.inf)
    out = pl.pallas_call(
        functools.partial(_select_kernel, int(num_elites)),
        out_shape=jax.ShapeDtypeStruct((n_pad,), jnp.float32),
        grid=(1,),
        in_specs=[pl.BlockSpec((n_pad,), lambda i: (0,))],
        out_specs=pl.BlockSpec((n_pad,), lambda i: (0,)),
        compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=1),
        interpret=interpret,
        name="cem_elite_select",
    )(s)
    return out[:K]
