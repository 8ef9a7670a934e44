"""Minimal realization from a sparse latent space (paper, sections Sparse extraction / Control).

``z_mean`` is always the ``[N, |Z|]`` matrix of encoder means ``E_{p(z|x_i)}[z]`` over a
dataset.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: The paper's threshold on the per-dimension std of encoder means (Figs. sim_latent / exp_latent).
ACTIVE_THRESHOLD = 0.15


def hoyer_sparsity(z_mean: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Hoyer (2004) sparsity averaged over rows, exactly as the paper defines it:

    ``sparse = mean_i (sqrt(|Z|) - ratio(z_i)) / (sqrt(|Z|) - 1)``,
    ``ratio(z_i) = ||z_i||_1 / ||z_i||_2``.

    1 for one-hot rows, 0 for rows whose entries all have the same magnitude. An all-zero
    row (ratio undefined) counts as perfectly sparse (ratio taken as 1).
    """
    z_mean = jnp.asarray(z_mean)
    if z_mean.ndim != 2:
        raise ValueError(f"z_mean: expected [N, |Z|], got shape {z_mean.shape}")
    n_dim = z_mean.shape[-1]
    if n_dim < 2:
        raise ValueError("z_mean: Hoyer sparsity needs |Z| >= 2")
    l1 = jnp.sum(jnp.abs(z_mean), axis=-1)
    l2 = jnp.sqrt(jnp.sum(z_mean * z_mean, axis=-1))
    ratio = jnp.where(l2 > eps, l1 / jnp.where(l2 > eps, l2, 1.0), 1.0)
    sqrt_n = jnp.sqrt(jnp.asarray(n_dim, z_mean.dtype))
    return jnp.mean((sqrt_n - ratio) / (sqrt_n - 1.0))


def dimension_std(z_mean: jax.Array) -> jax.Array:
    """``[|Z|]`` sample standard deviation (ddof=1) of each latent dimension's encoder mean."""
    z_mean = jnp.asarray(z_mean)
    if z_mean.ndim != 2 or z_mean.shape[0] < 2:
        raise ValueError(f"z_mean: expected [N >= 2, |Z|], got shape {z_mean.shape}")
    return jnp.std(z_mean, axis=0, ddof=1)


def active_mask(z_mean: jax.Array, threshold: float = ACTIVE_THRESHOLD) -> jax.Array:
    """``[|Z|]`` bool mask of the dimensions whose std exceeds ``threshold`` (0.15)."""
    return dimension_std(z_mean) > threshold


def mask_indices(mask) -> jax.Array:
    """Indices of the kept dimensions, ordered by dimension index (static-size gather)."""
    import numpy as np

    return jnp.asarray(np.flatnonzero(np.asarray(mask)), dtype=jnp.int32)


def apply_mask(z: jax.Array, mask) -> jax.Array:
    """Keep only the masked-in dimensions of ``z`` (``[..., |Z|] -> [..., |Z_masked|]``)."""
    return jnp.take(z, mask_indices(mask), axis=-1)


def importance_order(z_mean: jax.Array) -> jax.Array:
    """Dimensions sorted by decreasing std (the x-axis order of Fig. sim_latent)."""
    return jnp.argsort(-dimension_std(z_mean))
