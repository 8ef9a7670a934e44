"""A temperature rule for the modified q-VAE: ``q`` and ``q_c`` from the data's nats (ours, not
in the paper).

At the equality of Eq. (27), ``beta/(1-q) = zeta_c/(1-q_c) = K`` for every class, the
objective of Eq. (23) is exactly (:mod:`mqvae_jax.core.losses`)

    -L = K (e^S - 1) - gamma ln_q p(z|x),   S = (1-q) ln p(z) + sum_c (1-q_c) ln p(x_c|z),

so the regime is set by ``S`` alone: ``S -> 0`` is the beta-VAE (``K (e^S - 1) -> K S =
beta ln p(z) + sum_c zeta_c ln p(x_c|z)``), and for ``S >> 1`` the factor ``e^S`` multiplies every
gradient of the product, the prior's included, against the entropy term. ``S`` scales with the
data: ``1 - q_C`` times an image's thousands of nats. With the paper's ``q_2 = 0.999`` and an
image log-likelihood of order ``10^4`` nats, ``S`` is of order 10 and ``e^S`` of order ``10^4``.

The rule keeps the equality, so the ratios ``(1-q)/(1-q_c) = beta/zeta_c`` are fixed and one scalar
is left, ``tau = 1 - q_C``; it is chosen so that ``S`` at the measured reconstruction level
equals ``s_target``. With ``W = beta ln p(z) + sum_c zeta_c ln p(x_c|z)`` (the beta-VAE
objective's likelihood part at the measured means), ``S = (1-q) W / beta``, hence

    1 - q = s_target beta / W,   1 - q_c = (1 - q) zeta_c / beta   (tau = s_target zeta_C / W).

The prior term is included at its measured level: ``S`` is the exponent of the whole product
``p(z)^(1-q) prod_c p(x_c|z)^(1-q_c)``, and ``ln p(z)`` (some tens of nats for a |Z| of 30-50) is
negligible beside an image's nats but not beside a vector's. ``S`` is linear in the
log-densities, so ``S`` at the mean levels is the mean ``S``.

``s_target`` defaults to 1 (:class:`mqvae_jax.core.losses.QVAEConfig`): there the non-linear
part of the product, ``e^S - 1 - S`` (what makes the objective a product rather than the
beta-VAE's sum), is 0.72 times the linear part ``S`` -- of the same order -- so the product form
is neither vanishing (``S -> 0``, the beta-VAE) nor dominated by the exponential (``S >> 1``). It
is a statement about the objective's shape, not tuned to any outcome.

Precision: the q-logarithms take ``q`` in float32 (:mod:`mqvae_jax.core.tsallis`), which
resolves ``1 - q`` to about ``3e-8``; the rule therefore refuses ``tau < 1e-6``, where that is
more than 3 % of it.
"""

from __future__ import annotations

import math
from typing import Mapping

from mqvae_jax.core.losses import QVAEConfig, tempered_log_density

#: Smallest ``1 - q_C`` the rule returns (module docstring: float32 resolution of ``q``).
MIN_TAU = 1e-6


class TemperatureRuleError(ValueError):
    """The measured log-likelihoods admit no ``q``, ``q_c`` with ``S = s_target``; the message says why."""


def reconstruction_level(config: QVAEConfig, log_px: Mapping[str, float], log_pz: float) -> float:
    """``W = beta ln p(z) + sum_c zeta_c ln p(x_c|z)`` at the given levels (nats per sample)."""
    missing = [c for c in config.class_names if c not in log_px]
    if missing:
        raise ValueError(f"log_px: missing classes {missing}; expected class_names {config.class_names}")
    return float(config.beta * log_pz + sum(z * float(log_px[c]) for z, c in zip(config.zeta, config.class_names)))


def tempered_config(config: QVAEConfig, log_px: Mapping[str, float], log_pz: float,
                    s_target: float | None = None) -> QVAEConfig:
    """``config`` with ``q``, ``q_c`` on the equality of Eq. (27) and ``S = s_target``.

    Args:
      config: its ``zeta``, ``beta``, ``class_names`` (and ``s_target`` unless given) are used;
        ``beta >= zeta_1 >= ... >= zeta_C`` is needed for ordered indices.
      log_px: measured mean ``ln p(x_c|z)`` per class name (nats per sample), e.g. of a briefly
        trained beta-VAE with the same weights and likelihoods.
      log_pz: measured mean ``ln p(z)`` at the encoder's samples (0 leaves the prior out).
      s_target: the target ``S`` (default ``config.s_target``).
    Returns:
      the validated config with the new ``q``, ``q_c`` and ``temperature=""`` (explicit).
    Raises:
      TemperatureRuleError: ``W <= 0`` (no ``q < 1`` reaches ``S > 0``), ``1 - q >= 1`` (``q <= 0``),
        or ``tau < MIN_TAU``.
    """
    s_target = config.s_target if s_target is None else float(s_target)
    if not (s_target > 0 and math.isfinite(s_target)):
        raise ValueError(f"s_target: must be finite and > 0, got {s_target}")
    W = reconstruction_level(config, log_px, log_pz)
    if not (math.isfinite(W) and W > 0):
        raise TemperatureRuleError(
            f"temperature: the measured W = beta ln p(z) + sum_c zeta_c ln p(x_c|z) = {W:.6g} nats is not > 0, so "
            f"S = (1-q) W / beta cannot reach s_target = {s_target:g} for any q < 1")
    omq = s_target * config.beta / W
    if not omq < 1.0:
        raise TemperatureRuleError(
            f"temperature: S = {s_target:g} at W = {W:.6g} nats needs 1-q = s_target beta / W = {omq:.6g} >= 1 "
            f"(q <= 0); lower s_target")
    omq_c = tuple(omq * z / config.beta for z in config.zeta)
    if omq_c[-1] < MIN_TAU:
        raise TemperatureRuleError(
            f"temperature: W = {W:.6g} nats gives 1-q_C = {omq_c[-1]:.3g} < {MIN_TAU:g}, which the float32 q of "
            f"the q-logarithms cannot resolve; raise s_target or zeta_C")
    return config.replace(q=1.0 - omq, q_c=tuple(1.0 - t for t in omq_c), temperature="").validate()


def rule_record(config: QVAEConfig, tempered: QVAEConfig, log_px: Mapping[str, float], log_pz: float) -> dict:
    """What the rule did, for a run's records: the measured levels, ``W``, ``tau``, ``q``, ``q_c``
    and ``S`` of ``tempered`` at those levels (``s_target`` up to float rounding)."""
    levels = {c: float(log_px[c]) for c in config.class_names}
    return {
        "rule": "q, q_c on the equality of Eq. (27) with S = s_target at the measured levels",
        "s_target": float(config.s_target),
        "log_px": levels,
        "log_pz": float(log_pz),
        "W": reconstruction_level(config, levels, log_pz),
        "tau": 1.0 - tempered.q_c[-1],
        "q": tempered.q,
        "q_c": list(tempered.q_c),
        "S": float(tempered_log_density(levels, log_pz, tempered)),
    }
