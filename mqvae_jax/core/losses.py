"""The modified q-VAE objective (paper Eq. (23)) and its configuration.

Per sample, with ``z ~ p(z|x)`` reparameterised and classes ordered ``c = 1..C``:

    -L = p(z)^(1-q) * sum_c zeta_c * p(x_<c|z)^(1-q_<c) * ln_{q_c} p(x_c|z)
         + beta * ln_q p(z) - gamma * ln_q p(z|x)

with ``p(x_<c|z)^(1-q_<c) = prod_{j<c} p(x_j|z)^(1-q_j)``. Every factor is computed from
log-densities: ``p(z)^(1-q) = exp((1-q) log p(z))`` and
``prod_j p(x_j|z)^(1-q_j) = exp(sum_j (1-q_j) log p(x_j|z))``; the q-logs use
:func:`mqvae_jax.core.tsallis.log_q_from_log`. With ``q = q_c = 1`` the expression is the
beta-VAE objective ``sum_c zeta_c ln p(x_c|z) + beta ln p(z) - gamma ln p(z|x)`` exactly.

The per-class log-likelihoods are passed by class name, ``{"vec": ..., "img": ...}``; the
config's ``class_names`` give the class order. At the equality of Eq. (27)
(``beta/(1-q) = zeta_c/(1-q_c)`` for every c, as in both of the paper's q-VAE configs) the
objective is exactly ``beta/(1-q) (e^S - 1) - gamma ln_q p(z|x)`` with
``S = (1-q) ln p(z) + sum_c (1-q_c) ln p(x_c|z)`` (:func:`tempered_log_density`): the prefix
products telescope, ``sum_c K (e^{S_c} - e^{S_{c-1}})`` with ``K = beta/(1-q)`` and the
prior's ``K (e^{S_0} - 1)``. ``S`` is reported beside the terms.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.distributions import gaussian_log_prob, standard_normal_log_prob
from mqvae_jax.core.likelihoods import LIKELIHOOD_FIELD_CLASS, MODEL_LIKELIHOOD_DEFAULTS, unknown_likelihood_message
from mqvae_jax.core.networks import image_to_unit
from mqvae_jax.core.tsallis import log_q_from_log


class QVAEConfigError(ValueError):
    """A :class:`QVAEConfig` field breaks its rule (wrong length, out of range, unknown name).

    ``field`` names the config field to change (``q``, ``q_c``, ``zeta``, ``beta``,
    ``image_likelihood``, ...); the message starts with it. Catch this class to handle every
    config error; :class:`SparsityConditionError` is the subclass for the index order and the
    sparsity condition.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


class SparsityConditionError(QVAEConfigError):
    """The indices break ``0 < q <= q_1 <= ... <= q_C <= 1`` or the sparsity condition (Eq. (27))."""


class UnsafeConfigWarning(UserWarning):
    """Emitted when a config that breaks the sparsity condition is allowed explicitly."""


#: What ``QVAEConfig.temperature`` may be: ``""`` (q and q_c as given) or ``"auto"`` (the rule of
#: :mod:`mqvae_jax.core.temperature`, resolved by :func:`mqvae_jax.vae.temperature.resolve_temperature`).
TEMPERATURE_MODES = ("", "auto")
#: Fields added to :class:`QVAEConfig` after the first saved runs, with their defaults: a saved
#: config without them reads as these, and a run fingerprint leaves them out at these values.
ADDED_FIELD_DEFAULTS = {**MODEL_LIKELIHOOD_DEFAULTS, "temperature": "", "s_target": 1.0, "temperature_epochs": 5}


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
      image_likelihood, vector_likelihood: the decoder likelihood of each class of the VAE
        (:mod:`mqvae_jax.core.likelihoods`): ``continuous_bernoulli`` (default), ``gaussian``,
        ``gaussian_learned``; ``gaussian_predicted`` (default), ``gaussian``, ``gaussian_learned``.
      image_sigma, vector_sigma: ``> 0``; the fixed sigma of ``gaussian`` and the initial one of
        ``gaussian_learned`` (image: [0, 1] pixel units; vector: the decoder's units). Default 0.1.
      temperature: ``""`` uses ``q`` and ``q_c`` as given; ``"auto"`` replaces them by the rule of
        :func:`mqvae_jax.core.temperature.tempered_config` on measured log-likelihoods (not in
        the paper; resolved by :func:`mqvae_jax.vae.temperature.resolve_temperature`, which
        :func:`mqvae_jax.vae.train.train_vae` calls). Needs ``beta >= zeta_1 >= ... >= zeta_C``.
      s_target: ``> 0``, the value of ``S`` the rule aims at (default 1, see there).
      temperature_epochs: ``>= 1``, epochs of the rule's warm-up measurement.

    The class order is the paper's: the small vector observation first (``c = 1``), the
    image second (``c = 2``), since larger continuous classes need ``q_c`` closer to 1.
    """

    # the defaults are the plain VAE (q = 1, unit weights): Eq. (23)'s q = 1 case
    q: float = 1.0
    q_c: tuple[float, ...] = (1.0, 1.0)
    zeta: tuple[float, ...] = (1.0, 1.0)
    beta: float = 1.0
    gamma: float = 1.0
    class_names: tuple[str, ...] = ("vec", "img")
    allow_unsafe: bool = False
    image_likelihood: str = MODEL_LIKELIHOOD_DEFAULTS["image_likelihood"]
    vector_likelihood: str = MODEL_LIKELIHOOD_DEFAULTS["vector_likelihood"]
    image_sigma: float = MODEL_LIKELIHOOD_DEFAULTS["image_sigma"]
    vector_sigma: float = MODEL_LIKELIHOOD_DEFAULTS["vector_sigma"]
    temperature: str = ADDED_FIELD_DEFAULTS["temperature"]
    s_target: float = ADDED_FIELD_DEFAULTS["s_target"]
    temperature_epochs: int = ADDED_FIELD_DEFAULTS["temperature_epochs"]

    def __post_init__(self):
        object.__setattr__(self, "q_c", tuple(float(v) for v in self.q_c))
        object.__setattr__(self, "zeta", tuple(float(v) for v in self.zeta))
        object.__setattr__(self, "class_names", tuple(self.class_names))
        for name in ("q", "beta", "gamma", "image_sigma", "vector_sigma", "s_target"):
            object.__setattr__(self, name, float(getattr(self, name)))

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

    def model_likelihoods(self) -> dict:
        """The VAE network's likelihood fields (:class:`mqvae_jax.core.networks.VAE` attributes)."""
        return {k: getattr(self, k) for k in MODEL_LIKELIHOOD_DEFAULTS}

    def validate(self) -> "QVAEConfig":
        """Check the config; raise :class:`QVAEConfigError` naming the field and its rule.

        Rules: one ``q_c`` and ``zeta`` entry per class; ``zeta_c, beta, gamma`` finite and
        ``> 0``; known likelihood names, sigmas ``> 0``; ``temperature`` in
        :data:`TEMPERATURE_MODES`, ``s_target > 0``, ``temperature_epochs >= 1``. Then, as
        :class:`SparsityConditionError`: ``0 < q <= q_1 <= ... <= q_C <= 1`` and, when ``q < 1``,
        ``beta >= (1-q)/(1-q_1) zeta_1 >= ... >= (1-q)/(1-q_C) zeta_C`` (Eq. (27)); with
        ``temperature="auto"`` instead ``beta >= zeta_1 >= ... >= zeta_C``, which makes the rule's
        indices ordered. Returns ``self`` so it can be chained.
        """
        self._check_shapes_and_weights()
        self._check_likelihoods_and_temperature()
        self._check_index_order()
        if self.temperature == "auto":
            self._check_auto_weights()
        elif self.q < 1.0:
            self._check_sparsity_condition()
        return self

    def _check_shapes_and_weights(self):
        C = len(self.class_names)  # the observation classes; q_c and zeta need one entry each
        if C == 0:
            raise QVAEConfigError("class_names", "at least one observation class is required")
        for name in ("q_c", "zeta"):
            n = len(getattr(self, name))
            if n != C:
                raise QVAEConfigError(
                    name, f"needs one entry per observation class ({C}: {', '.join(self.class_names)}), got {n}")
        for c, z in enumerate(self.zeta):
            if not (z > 0.0 and math.isfinite(z)):
                raise QVAEConfigError("zeta", f"zeta_{c + 1} must be finite and > 0, got {z}")
        for name in ("beta", "gamma"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise QVAEConfigError(name, f"must be finite, got {v}")
            if not v > 0.0:
                raise QVAEConfigError(name, f"must be > 0, got {v}")

    def _check_likelihoods_and_temperature(self):
        for name, obs in LIKELIHOOD_FIELD_CLASS.items():
            why = unknown_likelihood_message(obs, getattr(self, name))
            if why is not None:
                raise QVAEConfigError(name, why)
        for name in ("image_sigma", "vector_sigma", "s_target"):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise QVAEConfigError(name, f"must be finite and > 0, got {v}")
        if self.temperature not in TEMPERATURE_MODES:
            raise QVAEConfigError("temperature", f"must be '' (q and q_c as given) or 'auto' (the temperature "
                                                 f"rule), got {self.temperature!r}")
        te = self.temperature_epochs
        if not isinstance(te, (int, np.integer)) or isinstance(te, bool) or te < 1:
            raise QVAEConfigError("temperature_epochs", f"must be an integer >= 1, got {te!r}")

    def _check_index_order(self):
        if not math.isfinite(self.q):
            raise SparsityConditionError("q", f"must be finite, got {self.q}")
        if not 0.0 < self.q <= 1.0:
            raise SparsityConditionError("q", f"must satisfy 0 < q <= 1, got q={self.q}")
        C = len(self.q_c)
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

    def _check_auto_weights(self):
        # At equality 1 - q_c = (1 - q) zeta_c / beta, so q <= q_1 <= ... needs beta >= zeta_1 >= ...
        chain = (self.beta,) + self.zeta
        labels = ("beta",) + tuple(f"zeta_{c + 1}" for c in range(len(self.zeta)))
        for i in range(len(self.zeta)):
            if chain[i] < chain[i + 1]:
                raise SparsityConditionError(
                    "beta" if i == 0 else "zeta",
                    f"temperature='auto' sets q, q_c on the equality of Eq. (27), whose indices are ordered "
                    f"only if beta >= zeta_1 >= ... >= zeta_C; broken: {labels[i]}={chain[i]:g} < "
                    f"{labels[i + 1]}={chain[i + 1]:g}")

    def _check_sparsity_condition(self):
        # Eq. (27): zeta_0/(1-q_0) >= zeta_1/(1-q_1) >= ... with zeta_0 = beta, q_0 = q.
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
                    f"sparsity condition (Eq. (27)) broken: {labels[i]} = {terms[i]:.6g} < "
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
        """A config from :meth:`to_dict`'s dict; fields it lacks (a config saved before they
        existed) take their defaults."""
        return cls(**dict(d))


def _by_class(log_px: Mapping[str, jax.Array], config: QVAEConfig) -> list[jax.Array]:
    """The per-class log-likelihoods in ``config.class_names`` order, refusing a sequence (whose
    order could silently differ from the config's) and missing or unknown names."""
    names = config.class_names
    if not isinstance(log_px, Mapping):
        raise TypeError(f"log_px: must map each class name of class_names {names} to its [B] log p(x_c|z), "
                        f"got a {type(log_px).__name__}")
    missing = [c for c in names if c not in log_px]
    unknown = [c for c in log_px if c not in names]
    if missing or unknown:
        raise ValueError(f"log_px: missing classes {missing}, unknown classes {unknown}; expected class_names {names}")
    return [log_px[c] for c in names]


def tempered_log_density(log_px: Mapping[str, jax.Array], log_pz: jax.Array, config: QVAEConfig) -> jax.Array:
    """``S = (1-q) ln p(z) + sum_c (1-q_c) ln p(x_c|z)``, per sample (or of any levels given).

    ``e^S = p(z)^(1-q) prod_c p(x_c|z)^(1-q_c)`` is the product that Eq. (23) is built
    of: at the equality of Eq. (27) (``beta/(1-q) = zeta_c/(1-q_c)`` for every c) the
    objective is exactly ``beta/(1-q) (e^S - 1) - gamma ln_q p(z|x)``, so ``S`` sets the regime
    (0 at ``q = q_c = 1``). Linear in the log-densities, so the mean ``S`` is ``S`` of the means.
    """
    s = (1.0 - config.q) * log_pz
    for lp, qc in zip(_by_class(log_px, config), config.q_c):
        s = s + (1.0 - qc) * lp
    return s


def mqvae_terms(
    log_px: Mapping[str, jax.Array],
    log_pz: jax.Array,
    log_pz_x: jax.Array,
    config: QVAEConfig,
) -> dict[str, jax.Array]:
    """Per-sample terms of Eq. (23).

    Args:
      log_px: ``{class name: [B] log p(x_c|z)}`` with exactly the names of
        ``config.class_names`` (their order in the config is the class order ``c = 1..C``).
      log_pz: ``[B]`` prior log-density ``log p(z)`` at the reparameterised sample.
      log_pz_x: ``[B]`` encoder log-density ``log p(z|x)`` at the same sample.
      config: validated :class:`QVAEConfig`.
    Returns:
      dict with ``loss`` (``[B]``, to minimise), ``recon`` (the weighted reconstruction
      sum, before the prior factor), ``prior_factor`` (``p(z)^(1-q)``), ``reg``
      (``ln_q p(z)``), ``entropy`` (``-ln_q p(z|x)``) and ``S``
      (:func:`tempered_log_density`).
    Raises:
      TypeError / ValueError: ``log_px`` is not a mapping, or misses or adds a class name.
    """
    ordered = _by_class(log_px, config)
    q = config.q
    recon = 0.0
    log_prefix = 0.0  # sum_{j<c} (1 - q_j) log p(x_j|z)
    for lp, qc, zc in zip(ordered, config.q_c, config.zeta):
        recon = recon + zc * jnp.exp(log_prefix) * log_q_from_log(lp, qc)
        log_prefix = log_prefix + (1.0 - qc) * lp
    prior_factor = jnp.exp((1.0 - q) * log_pz)
    reg = log_q_from_log(log_pz, q)
    ent = -log_q_from_log(log_pz_x, q)
    objective = prior_factor * recon + config.beta * reg + config.gamma * ent
    return {"loss": -objective, "recon": recon, "prior_factor": prior_factor, "reg": reg, "entropy": ent,
            "S": (1.0 - q) * log_pz + log_prefix}


def mqvae_loss(log_px: Mapping[str, jax.Array], log_pz, log_pz_x, config: QVAEConfig) -> jax.Array:
    """``[B]`` per-sample modified q-VAE loss ``-(Eq. (23))``; ``log_px`` by class name, see :func:`mqvae_terms`."""
    return mqvae_terms(log_px, log_pz, log_pz_x, config)["loss"]


def beta_vae_loss(log_px: Mapping[str, jax.Array], log_pz, log_pz_x, config: QVAEConfig) -> jax.Array:
    """Reference beta-VAE objective of ``config``'s weights (its ``q``'s unused):
    ``-[sum_c zeta_c ln p(x_c|z) + beta ln p(z) - gamma ln p(z|x)]``; ``log_px`` by class name."""
    recon = sum(z * lp for z, lp in zip(config.zeta, _by_class(log_px, config)))
    return -(recon + config.beta * log_pz - config.gamma * log_pz_x)


def vae_log_densities(params, img, vec, key, *, model, config: QVAEConfig):
    """The inputs of Eq. (23) for one batch, and the VAE's outputs.

    ``img`` in [0, 1] ``[B,H,W,C]``, ``vec`` ``[B,Dv]``; ``model`` a
    :class:`mqvae_jax.core.networks.VAE` whose likelihoods are ``config``'s. Returns
    ``(out, log_like, log_pz, log_pz_x)``: ``out`` the model's outputs (``z`` the
    reparameterised sample), ``log_like`` the per-class ``log p(x_c|z)`` by class name (each the
    model's likelihood of that class, :mod:`mqvae_jax.core.likelihoods`), ``log_pz`` /
    ``log_pz_x`` the prior and encoder log-densities at ``z``. Every caller of Eq. (23)
    (training, validation) assembles its inputs here.
    """
    differs = [f"{k}: config {v!r}, model {getattr(model, k)!r}" for k, v in config.model_likelihoods().items()
               if getattr(model, k) != v]
    if differs:
        raise ValueError(f"model: its likelihoods differ from the config's ({'; '.join(differs)}); build it with "
                         f"mqvae_jax.vae.engine.make_model(..., likelihoods=config.model_likelihoods())")
    out = model.apply(params, img, vec, key)
    lik = model.likelihoods()
    log_like = {
        "img": lik["img"].log_prob(img, out),
        # the density of the (possibly standardised) vector the model is trained on
        "vec": lik["vec"].log_prob(vec, out) + model.vec_log_jacobian(),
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
      batch: ``img`` ``[B,H,W,C]``, either uint8 (0..255, scaled by 1/255) or float already in
        [0, 1] (used as is; the range is assumed, not checked); ``vec`` float ``[B,Dv]``.
      key: PRNG key for the reparameterised sample.
    Returns:
      ``(loss, metrics)``; ``metrics`` holds batch means of the loss terms (``S`` included), the
      per-class negative log-likelihoods (``nll_vec``, ``nll_img``), and ``z_mean`` ``[B,|Z|]``.
    Raises:
      TypeError: ``img`` has another dtype (:func:`mqvae_jax.core.networks.image_to_unit`).
    """
    img = image_to_unit(batch["img"])
    vec = jnp.asarray(batch["vec"], jnp.float32)
    out, log_like, log_pz, log_pz_x = vae_log_densities(params, img, vec, key, model=model, config=config)
    terms = mqvae_terms({c: log_like[c] for c in config.class_names}, log_pz, log_pz_x, config)
    loss = jnp.mean(terms["loss"])
    metrics = {k: jnp.mean(v) for k, v in terms.items()}
    metrics["nll_img"] = -jnp.mean(log_like["img"])
    metrics["nll_vec"] = -jnp.mean(log_like["vec"])
    metrics["log_pz"] = jnp.mean(log_pz)
    metrics["log_pz_x"] = jnp.mean(log_pz_x)
    metrics["z_mean"] = out["z_mean"]
    return loss, metrics
