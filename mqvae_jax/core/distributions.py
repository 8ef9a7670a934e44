"""Log-densities used by the modified q-VAE, stable at every parameter value.

Both functions sum over the event dimensions: everything after the batch axes given by
``event_ndim`` trailing axes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)
# torch.distributions.ContinuousBernoulli's default: outside (0.499, 0.501) the exact
# normaliser is used, inside it a Taylor expansion around lambda = 0.5.
_CB_LIMS = (0.499, 0.501)


def _sum_event(x: jax.Array, event_ndim: int) -> jax.Array:
    if event_ndim == 0:
        return x
    return jnp.sum(x, axis=tuple(range(-event_ndim, 0)))


def continuous_bernoulli_log_norm(logits: jax.Array) -> jax.Array:
    """Log normaliser ``log C(lambda)`` of the continuous Bernoulli, ``lambda = sigmoid(logits)``.

    ``C(lambda) = 2 artanh(1 - 2 lambda) / (1 - 2 lambda)`` for ``lambda != 0.5`` and ``2``
    at ``0.5``. Written in logits: ``1 - 2 lambda = -tanh(l/2)`` and
    ``2 artanh(1 - 2 lambda) = -l``, so ``C = l / tanh(l/2)``, which is even in ``l``.
    Near ``lambda = 0.5`` the Taylor expansion
    ``log 2 + (4/3 + 104/45 x^2) x^2`` with ``x = lambda - 0.5`` is used (as torch does);
    the double-``where`` keeps the gradient of the unused branch finite.
    """
    logits = jnp.asarray(logits)
    lam = jax.nn.sigmoid(logits)
    outside = (lam < _CB_LIMS[0]) | (lam > _CB_LIMS[1])
    # Exact branch evaluated only at safe (|l| large enough) logits.
    safe_l = jnp.where(outside, jnp.abs(logits), 1.0)
    # log(l / tanh(l/2)) = log l - log tanh(l/2); for large l tanh -> 1 and this is log l.
    exact = jnp.log(safe_l) - jnp.log(jnp.tanh(0.5 * safe_l))
    x = jnp.where(outside, 0.0, lam - 0.5)
    x2 = x * x
    taylor = math.log(2.0) + (4.0 / 3.0 + 104.0 / 45.0 * x2) * x2
    return jnp.where(outside, exact, taylor)


def continuous_bernoulli_log_prob(x: jax.Array, logits: jax.Array, event_ndim: int = 3) -> jax.Array:
    """Log-density of the continuous Bernoulli (Loaiza-Ganem & Cunningham 2019).

    ``log p(x | lambda) = x log lambda + (1-x) log(1-lambda) + log C(lambda)``, with
    ``log lambda = -softplus(-l)`` and ``log(1-lambda) = -softplus(l)`` so that logits of any
    magnitude and data at exactly 0 and 1 give finite values and gradients.

    Args:
      x: data in ``[0, 1]``, e.g. ``[B, H, W, C]`` image intensities.
      logits: same shape as ``x``.
      event_ndim: number of trailing axes summed (3 for an ``H, W, C`` image).
    Returns:
      ``[B]`` log-densities (shape of the leading axes).
    """
    logits = jnp.asarray(logits)
    x = jnp.asarray(x, logits.dtype)
    log_lam = -jax.nn.softplus(-logits)
    log_1m_lam = -jax.nn.softplus(logits)
    lp = x * log_lam + (1.0 - x) * log_1m_lam + continuous_bernoulli_log_norm(logits)
    return _sum_event(lp, event_ndim)


def continuous_bernoulli_mean(logits: jax.Array) -> jax.Array:
    """Mean of the continuous Bernoulli: ``lambda/(2 lambda - 1) + 1/(2 artanh(1 - 2 lambda))``.

    In logits this is ``1/(1 - e^{-l}) - 1/l``, which tends to 0.5 at ``l = 0``; the same
    Taylor window as the normaliser is used there (mean ~ 0.5 + l/12).
    """
    logits = jnp.asarray(logits)
    lam = jax.nn.sigmoid(logits)
    outside = (lam < _CB_LIMS[0]) | (lam > _CB_LIMS[1])
    safe_l = jnp.where(outside, logits, 1.0)
    exact = -1.0 / jnp.expm1(-safe_l) - 1.0 / safe_l
    taylor = 0.5 + logits / 12.0
    return jnp.where(outside, exact, taylor)


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array, event_ndim: int = 1) -> jax.Array:
    """Diagonal-Gaussian log-density, summed over ``event_ndim`` trailing axes.

    ``log N(x; m, s) = -0.5 ((x - m)/s)^2 - log s - 0.5 log(2 pi)``, computed with
    ``exp(-log_std)`` so ``log_std`` may be any finite value.
    """
    mean = jnp.asarray(mean)
    x = jnp.asarray(x, mean.dtype)
    z = (x - mean) * jnp.exp(-log_std)
    lp = -0.5 * z * z - log_std - 0.5 * _LOG_2PI
    return _sum_event(lp, event_ndim)


def standard_normal_log_prob(z: jax.Array, event_ndim: int = 1) -> jax.Array:
    """``log N(z; 0, I)`` summed over ``event_ndim`` trailing axes (the prior ``p(z)``)."""
    z = jnp.asarray(z)
    return _sum_event(-0.5 * z * z - 0.5 * _LOG_2PI, event_ndim)
