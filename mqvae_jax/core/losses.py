"""The modified q-VAE objective (paper eq. ``mqvae``) and its configuration.

Per sample, with ``z ~ p(z|x)`` reparameterised and classes ordered ``c = 1..C``:

    -L = p(z)^(1-q) * sum_c zeta_c * p(x_<c|z)^(1-q_<c) * ln_{q_c} p(x_c|z)
         + beta * ln_q p(z) - gamma * ln_q p(z|x)

with ``p(x_<c|z)^(1-q_<c) = prod_{j<c} p(x_j|z)^(1-q_j)``. Every factor is computed from
log-densities: ``p(z)^(1-q) = exp((1-q) log p(z))`` and
``prod_j p(x_j|z)^(1-q_j) = exp(sum_j (1-q_j) log p(x_j|z))``; the q-logs use
:func:`mqvae_jax.core.tsallis.log_q_from_log`. With ``q = q_c = 1`` the expression is the
beta-VAE objective ``sum_c zeta_c ln p(x_c|z) + beta ln p(z) - gamma ln p(z|x)`` exactly.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp

from mqvae_jax.core.tsallis import log_q_from_log


class SparsityConditionError(ValueError):
    """A :class:`QVAEConfig` breaks the ordering or the sparsity condition (eq. ``condition``).

    ``field`` names the config field to change (``q``, ``q_c``, ``zeta``, ``beta``, ...); the
    message starts with it.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


class UnsafeConfigWarning(UserWarning):
    """Emitted when a config that breaks the sparsity condition is allowed explicitly."""


@dataclasses.dataclass(frozen=True)
class QVAEConfig:
    """Hyperparameters of the modified q-VAE.

    Attributes:
      q: Tsallis index of the prior/encoder terms, ``0 < q <= 1``.
      q_c: per-class indices ``(q_1, ..., q_C)`` with ``q <= q_1 <= ... <= q_C <= 1``.
      zeta: per-class reconstruction weights ``(zeta_1, ..., zeta_C) > 0``.
      beta: weight of ``ln_q p(z)`` (the regulariser toward the prior), ``> 0``.
      gamma: weight of the entropy term ``-ln_q p(z|x)``, ``> 0``.
      class_names: names of the observation classes in order, e.g. ``("vec", "img")``.
      allow_unsafe: accept a config that breaks the sparsity condition (ablations); warns.

    The class order is the paper's: the small vector observation first (``c = 1``), the
    image second (``c = 2``), since larger continuous classes need ``q_c`` closer to 1.
    """

    q: float
    q_c: tuple[float, ...]
    zeta: tuple[float, ...]
    beta: float
    gamma: float
    class_names: tuple[str, ...] = ("vec", "img")
    allow_unsafe: bool = False

    def __post_init__(self):
        object.__setattr__(self, "q_c", tuple(float(v) for v in self.q_c))
        object.__setattr__(self, "zeta", tuple(float(v) for v in self.zeta))
        object.__setattr__(self, "class_names", tuple(self.class_names))
        object.__setattr__(self, "q", float(self.q))
        object.__setattr__(self, "beta", float(self.beta))
        object.__setattr__(self, "gamma", float(self.gamma))

    @property
    def num_classes(self) -> int:
        return len(self.q_c)

    def min_beta(self) -> float:
        """Smallest ``beta`` satisfying the sparsity condition, given q, q_c and zeta."""
        if self.q >= 1.0:
            return 0.0
        return max(
            (1.0 - self.q) / (1.0 - qc) * z if qc < 1.0 else math.inf
            for qc, z in zip(self.q_c, self.zeta)
        )

    def validate(self) -> "QVAEConfig":
        """Check the config; raise :class:`SparsityConditionError` naming the broken rule.

        Rules: ``0 < q <= q_1 <= ... <= q_C <= 1``; ``zeta_c, beta, gamma > 0``; when
        ``q < 1``, ``beta >= (1-q)/(1-q_1) zeta_1 >= ... >= (1-q)/(1-q_C) zeta_C``
        (eq. ``condition``). Returns ``self`` so it can be chained.
        """
        C = len(self.class_names)  # the observation classes; q_c and zeta need one entry each
        if C == 0:
            raise SparsityConditionError("class_names", "at least one observation class is required")
        if len(self.q_c) != C:
            raise SparsityConditionError(
                "q_c", f"needs one entry per observation class ({C}: {', '.join(self.class_names)}), got {len(self.q_c)}"
            )
        if len(self.zeta) != C:
            raise SparsityConditionError(
                "zeta", f"needs one entry per observation class ({C}: {', '.join(self.class_names)}), got {len(self.zeta)}"
            )
        for name, v in (("q", self.q), ("beta", self.beta), ("gamma", self.gamma)):
            if not math.isfinite(v):
                raise SparsityConditionError(name, f"must be finite, got {v}")
        if not 0.0 < self.q <= 1.0:
            raise SparsityConditionError("q", f"must satisfy 0 < q <= 1, got q={self.q}")
        chain = (self.q,) + self.q_c
        labels = ("q",) + tuple(f"q_{c + 1}" for c in range(C))
        for i in range(C):
            if not chain[i] <= chain[i + 1]:
                raise SparsityConditionError(
                    "q_c" if i > 0 else "q", f"must satisfy q <= q_1 <= ... <= q_C; broken: {labels[i]}={chain[i]} "
                    f"> {labels[i + 1]}={chain[i + 1]}"
                )
        if self.q_c[-1] > 1.0:
            raise SparsityConditionError("q_c", f"q_{C}={self.q_c[-1]} exceeds 1")
        for c, z in enumerate(self.zeta):
            if not (z > 0.0 and math.isfinite(z)):
                raise SparsityConditionError("zeta", f"zeta_{c + 1} must be finite and > 0, got {z}")
        for name, v in (("beta", self.beta), ("gamma", self.gamma)):
            if not v > 0.0:
                raise SparsityConditionError(name, f"must be > 0, got {v}")
        if self.q < 1.0:
            self._check_sparsity_condition()
        return self

    def _check_sparsity_condition(self):
        # eq. condition: zeta_0/(1-q_0) >= zeta_1/(1-q_1) >= ... with zeta_0 = beta, q_0 = q.
        # Multiplying through by (1-q) gives the chain in the paper's notation.
        omq = 1.0 - self.q
        terms = [self.beta] + [
            omq / (1.0 - qc) * z if qc < 1.0 else math.inf for qc, z in zip(self.q_c, self.zeta)
        ]
        labels = ["beta"] + [f"(1-q)/(1-q_{c + 1}) zeta_{c + 1}" for c in range(self.num_classes)]
        for i in range(len(terms) - 1):
            # Relative tolerance: the paper's presets sit exactly on the boundary.
            if terms[i] < terms[i + 1] * (1.0 - 1e-9):
                msg = (
                    f"sparsity condition (eq. condition) broken: {labels[i]} = {terms[i]:.6g} < "
                    f"{labels[i + 1]} = {terms[i + 1]:.6g}; it requires beta >= (1-q)/(1-q_1) zeta_1 "
                    f">= ... >= (1-q)/(1-q_C) zeta_C. The smallest beta for this q, q_c, zeta is "
                    f"{self.min_beta():.6g}"
                )
                if i > 0:
                    msg += " (and the per-class chain itself must be non-increasing: adjust zeta or q_c)"
                if self.allow_unsafe:
                    warnings.warn(msg + " -- allowed by allow_unsafe=True", UnsafeConfigWarning, stacklevel=3)
                    return
                # the first link is beta's own bound; a later one is the per-class chain (zeta, q_c)
                raise SparsityConditionError("beta" if i == 0 else "zeta", msg)

    def replace(self, **changes) -> "QVAEConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "QVAEConfig":
        return cls(**dict(d))


def mqvae_terms(
    log_px: Sequence[jax.Array],
    log_pz: jax.Array,
    log_pz_x: jax.Array,
    config: QVAEConfig,
) -> dict[str, jax.Array]:
    """Per-sample terms of eq. ``mqvae``.

    Args:
      log_px: per-class ``log p(x_c|z)``, a sequence of C arrays of shape ``[B]`` in class order.
      log_pz: ``[B]`` prior log-density ``log p(z)`` at the reparameterised sample.
      log_pz_x: ``[B]`` encoder log-density ``log p(z|x)`` at the same sample.
      config: validated :class:`QVAEConfig`.
    Returns:
      dict with ``loss`` (``[B]``, to minimise), ``recon`` (the weighted reconstruction
      sum, before the prior factor), ``prior_factor`` (``p(z)^(1-q)``), ``reg``
      (``ln_q p(z)``) and ``entropy`` (``-ln_q p(z|x)``).
    """
    if len(log_px) != config.num_classes:
        raise ValueError(f"log_px: expected {config.num_classes} classes, got {len(log_px)}")
    q = config.q
    recon = 0.0
    log_prefix = 0.0  # sum_{j<c} (1 - q_j) log p(x_j|z)
    for lp, qc, zc in zip(log_px, config.q_c, config.zeta):
        recon = recon + zc * jnp.exp(log_prefix) * log_q_from_log(lp, qc)
        log_prefix = log_prefix + (1.0 - qc) * lp
    prior_factor = jnp.exp((1.0 - q) * log_pz)
    reg = log_q_from_log(log_pz, q)
    ent = -log_q_from_log(log_pz_x, q)
    objective = prior_factor * recon + config.beta * reg + config.gamma * ent
    return {"loss": -objective, "recon": recon, "prior_factor": prior_factor, "reg": reg, "entropy": ent}


def mqvae_loss(log_px, log_pz, log_pz_x, config: QVAEConfig) -> jax.Array:
    """``[B]`` per-sample modified q-VAE loss ``-(eq. mqvae)``; see :func:`mqvae_terms`."""
    return mqvae_terms(log_px, log_pz, log_pz_x, config)["loss"]


def beta_vae_loss(log_px, log_pz, log_pz_x, zeta, beta, gamma) -> jax.Array:
    """Reference beta-VAE objective ``-[sum_c zeta_c ln p(x_c|z) + beta ln p(z) - gamma ln p(z|x)]``."""
    recon = sum(z * lp for z, lp in zip(zeta, log_px))
    return -(recon + beta * log_pz - gamma * log_pz_x)


def vae_log_densities(params, img, vec, key, *, model, config: QVAEConfig):
    """The inputs of eq. ``mqvae`` for one batch, and the VAE's outputs.

    ``img`` in [0, 1] ``[B,H,W,C]``, ``vec`` ``[B,Dv]``; ``model`` a
    :class:`mqvae_jax.core.networks.VAE`. Returns ``(out, log_like, log_pz, log_pz_x)``:
    ``out`` the model's outputs (``z`` the reparameterised sample), ``log_like`` the per-class
    ``log p(x_c|z)`` by class name, ``log_pz`` / ``log_pz_x`` the prior and encoder log-densities
    at ``z``. Every caller of eq. ``mqvae`` (training, validation) assembles its inputs here.
    """
    from mqvae_jax.core.distributions import (
        continuous_bernoulli_log_prob,
        gaussian_log_prob,
        standard_normal_log_prob,
    )

    out = model.apply(params, img, vec, key)
    log_like = {
        "img": continuous_bernoulli_log_prob(img, out["img_logits"], event_ndim=3),
        # the density of the (possibly standardised) vector the model is trained on
        "vec": gaussian_log_prob(vec, out["vec_mean"], out["vec_log_std"], event_ndim=1) + model.vec_log_jacobian(),
    }
    unknown = [c for c in config.class_names if c not in log_like]
    if unknown:
        raise ValueError(f"class_names: {unknown} are not observation classes of the VAE ({sorted(log_like)})")
    log_pz = standard_normal_log_prob(out["z"])
    log_pz_x = gaussian_log_prob(out["z"], out["z_mean"], out["z_log_std"])
    return out, log_like, log_pz, log_pz_x


def vae_objective(params, batch: Mapping[str, jax.Array], key: jax.Array, *, model, config: QVAEConfig):
    """Mean modified q-VAE loss over a batch, and per-term metrics.

    Pure function of ``(params, batch, key)``; bind ``model`` (a :class:`mqvae_jax.core.networks.VAE`)
    and ``config`` with ``functools.partial``.

    Args:
      params: VAE parameters.
      batch: ``img`` uint8 ``[B,H,W,C]`` and ``vec`` float32 ``[B,Dv]``.
      key: PRNG key for the reparameterised sample.
    Returns:
      ``(loss, metrics)``; ``metrics`` holds batch means of the loss terms, the per-class
      negative log-likelihoods (``nll_vec``, ``nll_img``), and ``z_mean`` ``[B,|Z|]``.
    """
    from mqvae_jax.core.networks import image_to_unit

    img = image_to_unit(batch["img"])
    vec = jnp.asarray(batch["vec"], jnp.float32)
    out, log_like, log_pz, log_pz_x = vae_log_densities(params, img, vec, key, model=model, config=config)
    terms = mqvae_terms([log_like[name] for name in config.class_names], log_pz, log_pz_x, config)
    loss = jnp.mean(terms["loss"])
    metrics = {k: jnp.mean(v) for k, v in terms.items()}
    metrics["nll_img"] = -jnp.mean(log_like["img"])
    metrics["nll_vec"] = -jnp.mean(log_like["vec"])
    metrics["log_pz"] = jnp.mean(log_pz)
    metrics["log_pz_x"] = jnp.mean(log_pz_x)
    metrics["z_mean"] = out["z_mean"]
    return loss, metrics
