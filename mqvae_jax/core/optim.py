"""t-Adam (Ilboudo, Kobayashi, Sugimoto, "Robust stochastic gradient descent with
Student-t distribution based first-order momentum", 2020) as an optax transformation.

The first moment is a Student-t weighted running mean: a gradient far from the current
mean (in units of the second moment) gets a small weight, so a single outlier gradient
moves the parameters less than under Adam. Per parameter leaf of size ``d``:

    nu     = k_dof * d                           degrees of freedom
    D      = sum((g - m)^2 / (v + eps))          with the previous m, v
    w      = (d + nu) / (nu + D)                 weight of this gradient
    beta_w = W / (W + w)
    m      <- beta_w m + (1 - beta_w) g
    W      <- b1 (W + w)                          W_0 = b1 / (1 - b1)
    v      <- b2 v + (1 - b2) g^2                  as in Adam

followed by Adam's bias corrections and step ``-lr m_hat / (sqrt(v_hat) + eps)``. With
``k_dof = inf`` every ``w`` is 1, ``beta_w = b1`` and the update is exactly ``optax.adam``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class ScaleByTAdamState(NamedTuple):
    """State of :func:`scale_by_tadam`."""

    count: jax.Array  # [] int32, number of updates so far
    mu: optax.Updates  # first moment (t-weighted)
    nu: optax.Updates  # second moment
    weight_sum: optax.Updates  # W per leaf, shape []


def scale_by_tadam(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8, k_dof: float = 1.0):
    """Rescale updates by the t-Adam rule (without the learning rate).

    Args:
      b1: decay of the first moment (also sets ``W_0 = b1/(1-b1)``).
      b2: decay of the second moment.
      eps: added to ``sqrt(v_hat)`` in the step and to ``v`` in the distance ``D``.
      k_dof: degrees of freedom per parameter, ``nu = k_dof * leaf_size``; ``inf`` is Adam.
    """
    if not (k_dof > 0):
        raise ValueError(f"k_dof: must be > 0 (inf for Adam), got {k_dof}")
    adam_limit = math.isinf(k_dof)

    def init_fn(params):
        mu = jax.tree.map(jnp.zeros_like, params)
        nu = jax.tree.map(jnp.zeros_like, params)
        w0 = jax.tree.map(lambda p: jnp.asarray(b1 / (1.0 - b1), dtype=jnp.result_type(p)), params)
        return ScaleByTAdamState(count=jnp.zeros([], jnp.int32), mu=mu, nu=nu, weight_sum=w0)

    def _leaf(g, m, v, W):
        if adam_limit:
            # Static limit w -> 1: keep the arithmetic identical to optax.adam.
            return (1 - b1) * g + b1 * m, W
        d = g.size
        dof = k_dof * d
        dist = jnp.sum((g - m) ** 2 / (v + eps))
        w = (d + dof) / (dof + dist)
        beta_w = W / (W + w)
        # 1 - beta_w as w / (W + w): for an outlier w << W and 1 - beta_w would cancel.
        new_m = (w / (W + w)) * g + beta_w * m
        return new_m, b1 * (W + w)

    def update_fn(updates, state, params=None):
        del params
        out = jax.tree.map(_leaf, updates, state.mu, state.nu, state.weight_sum)
        treedef = jax.tree.structure(updates)
        pairs = treedef.flatten_up_to(out)
        mu = treedef.unflatten([p[0] for p in pairs])
        weight_sum = treedef.unflatten([p[1] for p in pairs])
        nu = optax.tree.update_moment_per_elem_norm(updates, state.nu, b2, 2)
        count_inc = optax.safe_increment(state.count)
        mu_hat = optax.tree.bias_correction(mu, b1, count_inc)
        nu_hat = optax.tree.bias_correction(nu, b2, count_inc)
        new_updates = jax.tree.map(lambda m, v: m / (jnp.sqrt(v) + eps), mu_hat, nu_hat)
        return new_updates, ScaleByTAdamState(count=count_inc, mu=mu, nu=nu, weight_sum=weight_sum)

    return optax.GradientTransformation(init_fn, update_fn)


def tadam(
    learning_rate: optax.ScalarOrSchedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    k_dof: float = 1.0,
) -> optax.GradientTransformation:
    """t-Adam optimizer.

    Args:
      learning_rate: step size or schedule (paper: 1e-4 for the VAE, Table A3).
      b1, b2, eps: as in Adam.
      k_dof: Student-t degrees of freedom per parameter; ``k_dof = inf`` gives ``optax.adam``.
    """
    return optax.chain(
        scale_by_tadam(b1=b1, b2=b2, eps=eps, k_dof=k_dof),
        optax.scale_by_learning_rate(learning_rate),
    )
