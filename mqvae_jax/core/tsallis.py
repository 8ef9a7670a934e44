"""Tsallis statistics: q-logarithm, q-exponential, pseudo-additivity, Tsallis divergence.

Everything downstream works from log-densities. A 12,288-pixel image likelihood has
``|log p|`` in the thousands, so ``p`` itself under- or overflows float32; the functions
here therefore take ``log x`` wherever a density is involved and never exponentiate a
joint density.

Definitions (paper, Eq. (5)):

    ln_q(x) = ln(x)                     if q == 1
            = (x^(1-q) - 1) / (1 - q)   otherwise

and its log-space form ``ln_q(x) = expm1((1-q) ln x) / (1-q)``, which is continuous at
``q = 1`` (the limit is ``ln x``) and is what :func:`log_q_from_log` computes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Below this |1-q| the first-order expansion ln x * (1 + (1-q) ln x / 2) is used. It is
# exact to O((1-q)^2 ln^3 x) and avoids dividing expm1 of a tiny number by a tiny number.
_Q_EPS = 1e-6


def log_q_from_log(log_x: jax.Array, q) -> jax.Array:
    """``ln_q(x)`` from ``log x``: ``expm1((1-q) log x) / (1-q)``.

    Args:
      log_x: natural log of a positive quantity, any shape.
      q: Tsallis index (scalar or broadcastable array). ``q = 1`` returns ``log_x``.

    Finite for any finite ``log_x`` as long as ``(1-q) log_x`` does not exceed ~88 (the
    float32 exp range); for ``q < 1`` and ``log_x -> -inf`` the result tends to the
    finite lower bound ``-1/(1-q)`` (Eq. (6)).
    """
    log_x = jnp.asarray(log_x)
    one_minus_q = 1.0 - jnp.asarray(q, dtype=log_x.dtype)
    small = jnp.abs(one_minus_q) < _Q_EPS
    # Double-where: the unused branch must not produce inf/nan gradients.
    safe_omq = jnp.where(small, 1.0, one_minus_q)
    # The unused branch's input must be safe too: at q = 1 with log_x > ~88, expm1(log_x)
    # overflows and its inf derivative times the zero cotangent of the where gives NaN.
    safe_log_x = jnp.where(small, 0.0, log_x)
    exact = jnp.expm1(safe_omq * safe_log_x) / safe_omq
    series = log_x * (1.0 + 0.5 * one_minus_q * log_x)
    return jnp.where(small, series, exact)


def log_q(x: jax.Array, q) -> jax.Array:
    """q-logarithm of a positive ``x`` (Eq. (5))."""
    return log_q_from_log(jnp.log(x), q)


def exp_q(x: jax.Array, q) -> jax.Array:
    """q-exponential, the inverse of :func:`log_q`: ``[1 + (1-q) x]_+^(1/(1-q))``.

    ``exp_q(log_q(y, q), q) == y`` for ``y > 0``; at ``q = 1`` it is ``exp``.
    """
    x = jnp.asarray(x)
    one_minus_q = 1.0 - jnp.asarray(q, dtype=x.dtype)
    small = jnp.abs(one_minus_q) < _Q_EPS
    safe_omq = jnp.where(small, 1.0, one_minus_q)
    base = 1.0 + safe_omq * x
    pos = base > 0
    safe_base = jnp.where(pos, base, 1.0)
    exact = jnp.where(pos, jnp.exp(jnp.log(safe_base) / safe_omq), 0.0)
    return jnp.where(small, jnp.exp(x), exact)


def pseudo_add(ln_q_x1: jax.Array, ln_q_x2: jax.Array, q) -> jax.Array:
    """Pseudo-additivity (Eq. (9)): ``ln_q(x1 x2)`` from ``ln_q(x1)``, ``ln_q(x2)``.

    ``ln_q(x1 x2) = ln_q(x1) + ln_q(x2) + (1-q) ln_q(x1) ln_q(x2)``.
    """
    return ln_q_x1 + ln_q_x2 + (1.0 - q) * ln_q_x1 * ln_q_x2


def power_from_log(log_x: jax.Array, exponent) -> jax.Array:
    """``x^exponent`` from ``log x`` (used for the coefficients ``p(.)^(1-q)``)."""
    return jnp.exp(exponent * log_x)


def tsallis_divergence_mc(log_p1: jax.Array, log_p2: jax.Array, q) -> jax.Array:
    """Single-sample estimate of ``KL_q(p1 || p2) = -E_p1[ln_q(p2/p1)]`` (Eq. (11)).

    ``log_p1``, ``log_p2``: log-densities of samples drawn from ``p1``. Average the result
    over samples for a Monte-Carlo estimate. Equals the KL estimate at ``q = 1``.
    """
    return -log_q_from_log(log_p2 - log_p1, q)


def tsallis_divergence_decomposed_mc(log_p1: jax.Array, log_p2: jax.Array, q) -> jax.Array:
    """The paper's decomposition of ``KL_q``, per sample of ``p1``:

    ``KL_q(p1||p2) = -E_p1[p1^(q-1) {ln_q p2 - ln_q p1}]``.

    It is algebraically identical to :func:`tsallis_divergence_mc` sample by sample; the
    modified q-VAE drops the common factor ``p1^(q-1)`` (Eq. (17)).
    """
    coeff = power_from_log(log_p1, q - 1.0)
    return -coeff * (log_q_from_log(log_p2, q) - log_q_from_log(log_p1, q))


def tsallis_divergence_gaussian(mean1, std1, mean2, std2, q) -> jax.Array:
    """Closed-form ``KL_q`` between diagonal Gaussians (sum over the last axis).

    For ``q != 1`` the Tsallis divergence is ``(1 - int p1^q p2^(1-q)) / (1 - q)``; for
    Gaussians the integral factorises per dimension and is Gaussian (Gil et al. 2013):
    with ``a = q / s1^2 + (1-q) / s2^2 > 0``,

    ``log I_d = -q log s1 - (1-q) log s2 - 0.5 log a
                 - 0.5 [q m1^2/s1^2 + (1-q) m2^2/s2^2 - (q m1/s1^2 + (1-q) m2/s2^2)^2 / a]``.

    At ``q = 1`` it reduces to the usual KL divergence. Requires ``a > 0``.
    """
    mean1, std1, mean2, std2 = map(jnp.asarray, (mean1, std1, mean2, std2))
    v1, v2 = std1**2, std2**2
    a = q / v1 + (1.0 - q) / v2
    b = q * mean1 / v1 + (1.0 - q) * mean2 / v2
    c = q * mean1**2 / v1 + (1.0 - q) * mean2**2 / v2
    log_int = jnp.sum(
        -q * jnp.log(std1) - (1.0 - q) * jnp.log(std2) - 0.5 * jnp.log(a) - 0.5 * (c - b**2 / a),
        axis=-1,
    )
    kl = jnp.sum(
        jnp.log(std2 / std1) + (v1 + (mean1 - mean2) ** 2) / (2.0 * v2) - 0.5, axis=-1
    )
    one_minus_q = 1.0 - q
    small = abs(float(one_minus_q)) < _Q_EPS if not isinstance(q, jax.Array) else False
    if small:
        return kl
    # (1 - exp(log_int)) / (1 - q), stable through expm1.
    return -jnp.expm1(log_int) / one_minus_q
