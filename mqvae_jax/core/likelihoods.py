"""The decoder likelihoods ``p(x_c|z)`` of the VAE's two observation classes, by name.

One registry owns them: :data:`LIKELIHOODS` maps the class (``"img"``, ``"vec"``) and a name to
a :class:`Likelihood`, which says how the decoder gives the distribution's scale and computes
the per-sample log-density and the decoded mean from the decoder's outputs. The VAE network
(:class:`mqvae_jax.core.networks.Decoder`) builds its scale output from the entry, and
:func:`mqvae_jax.core.losses.vae_log_densities` evaluates ``log_prob``; adding a likelihood is
one entry here.

Decoder outputs an entry reads (the learned parameters are part of them, so ``log_prob`` and
``mean`` need nothing else):

* ``img_logits`` ``[B,H,W,C]``: the image head's pre-sigmoid output, for every image likelihood;
  ``img_log_std`` (broadcastable to the image, ``[B,1,1,C]``) for the Gaussian ones.
* ``vec_mean`` and ``vec_log_std`` ``[B,Dv]`` for every vector likelihood (in the observation's
  units, see :class:`mqvae_jax.core.networks.VAE`).

Image likelihoods (data in [0, 1]):

* ``continuous_bernoulli`` (the paper, the default): ``lambda = sigmoid(img_logits)`` per pixel;
  decoded mean = the CB mean ``lambda/(2 lambda - 1) + 1/(2 artanh(1 - 2 lambda))`` (not
  ``lambda`` itself), which is what reconstructions, their MSE and the figures use.
* ``gaussian``: ``N(x; sigmoid(img_logits), sigma^2)`` per pixel with the fixed ``image_sigma``
  (pixel units, default 0.1); decoded mean = ``sigmoid(img_logits)``.
* ``gaussian_learned``: as ``gaussian`` with one learned ``log sigma`` per image channel, a
  decoder parameter initialised at ``log image_sigma`` (the calibrated decoder of Rybkin et al.
  2021, "Simple and Effective VAE Training with Calibrated Decoders"). It is soft-floored at the
  standard deviation of 8-bit quantisation, ``1/(255 sqrt 12)``: the data are 8-bit, and below
  that noise a Gaussian density on them grows without bound as sigma -> 0 (a fit of discrete
  values, not a better model of them); with ``q < 1`` an unbounded ``ln p(x_img|z)`` would make
  ``e^S`` of the objective unbounded too.

Vector likelihoods (Gaussian, decoded mean ``vec_mean``):

* ``gaussian_predicted`` (the default): the decoder predicts the log-std per sample (a linear
  head beside the mean's).
* ``gaussian``: the fixed ``vector_sigma`` for every component.
* ``gaussian_learned``: one learned ``log sigma`` per component, initialised at
  ``log vector_sigma``, not floored (a vector has no quantisation grid, and the predicted
  log-std of ``gaussian_predicted`` is not floored either).

The vector's sigmas are in the units the decoder's Gaussian lives in: the standardised vector
when the model standardises it (``TrainConfig.vec_standardize``), else the raw observation.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping

import jax
import jax.numpy as jnp

from mqvae_jax.core.distributions import continuous_bernoulli_log_prob, continuous_bernoulli_mean, gaussian_log_prob

#: How a likelihood's scale is given: no scale parameter, a fixed config value, one learned
#: value per channel / component, or a per-sample prediction of the decoder.
SCALE_KINDS = ("none", "fixed", "learned", "predicted")
#: Trailing axes of one observation of each class (summed by ``log_prob``).
EVENT_NDIM = {"img": 3, "vec": 1}
#: Soft floor of a learned image log-sigma: the std of 8-bit quantisation noise in [0, 1] units.
IMAGE_LOG_SIGMA_FLOOR = math.log(1.0 / (255.0 * math.sqrt(12.0)))
#: The VAE network's likelihood fields (:class:`mqvae_jax.core.networks.VAE` attributes, the same
#: names on :class:`mqvae_jax.core.losses.QVAEConfig` and in a saved model's description) and
#: their defaults: the paper's model.
MODEL_LIKELIHOOD_DEFAULTS = {"image_likelihood": "continuous_bernoulli", "vector_likelihood": "gaussian_predicted",
                             "image_sigma": 0.1, "vector_sigma": 0.1}
#: Which observation class each likelihood field chooses for.
LIKELIHOOD_FIELD_CLASS = {"image_likelihood": "img", "vector_likelihood": "vec"}


@dataclasses.dataclass(frozen=True)
class Likelihood:
    """One decoder likelihood of one observation class.

    Attributes:
      name: its registry name.
      observation: ``"img"`` or ``"vec"``.
      scale: how the decoder gives the scale (one of :data:`SCALE_KINDS`).
      log_prob: ``(x, decoder_out) -> [B]`` log-density of one batch (``x`` as the data the model
        is trained on: the image in [0, 1], the vector as fed to the decoder's Gaussian).
      mean: ``decoder_out -> [B, ...]`` the distribution's mean (what ``decode_mean`` and
        reconstructions return).
      log_sigma_floor: soft lower bound of a learned log-sigma, or ``None``.
    """

    name: str
    observation: str
    scale: str
    log_prob: Callable[[jax.Array, Mapping[str, jax.Array]], jax.Array]
    mean: Callable[[Mapping[str, jax.Array]], jax.Array]
    log_sigma_floor: float | None = None


def _cb_log_prob(x, out):
    return continuous_bernoulli_log_prob(x, out["img_logits"], event_ndim=EVENT_NDIM["img"])


def _cb_mean(out):
    return continuous_bernoulli_mean(out["img_logits"])


def _image_gaussian_log_prob(x, out):
    return gaussian_log_prob(x, jax.nn.sigmoid(out["img_logits"]), out["img_log_std"], event_ndim=EVENT_NDIM["img"])


def _image_gaussian_mean(out):
    return jax.nn.sigmoid(out["img_logits"])


def _vector_gaussian_log_prob(x, out):
    return gaussian_log_prob(x, out["vec_mean"], out["vec_log_std"], event_ndim=EVENT_NDIM["vec"])


def _vector_mean(out):
    return out["vec_mean"]


_ENTRIES = (
    Likelihood("continuous_bernoulli", "img", "none", _cb_log_prob, _cb_mean),
    Likelihood("gaussian", "img", "fixed", _image_gaussian_log_prob, _image_gaussian_mean),
    Likelihood("gaussian_learned", "img", "learned", _image_gaussian_log_prob, _image_gaussian_mean,
               log_sigma_floor=IMAGE_LOG_SIGMA_FLOOR),
    Likelihood("gaussian_predicted", "vec", "predicted", _vector_gaussian_log_prob, _vector_mean),
    Likelihood("gaussian", "vec", "fixed", _vector_gaussian_log_prob, _vector_mean),
    Likelihood("gaussian_learned", "vec", "learned", _vector_gaussian_log_prob, _vector_mean),
)
#: ``{observation class: {name: Likelihood}}``.
LIKELIHOODS: dict[str, dict[str, Likelihood]] = {
    obs: {e.name: e for e in _ENTRIES if e.observation == obs} for obs in EVENT_NDIM
}


def likelihood_names(observation: str) -> tuple[str, ...]:
    """The registered likelihood names of one observation class."""
    return tuple(LIKELIHOODS[observation])


def unknown_likelihood_message(observation: str, name) -> str | None:
    """``None`` when ``name`` is a likelihood of ``observation``, else the one-line reason."""
    if observation not in LIKELIHOODS:
        return f"unknown observation class {observation!r}; the VAE's classes are {', '.join(LIKELIHOODS)}"
    if name in LIKELIHOODS[observation]:
        return None
    return f"unknown likelihood {name!r} for the {observation!r} class; valid: {', '.join(LIKELIHOODS[observation])}"


def get_likelihood(observation: str, name: str) -> Likelihood:
    """The registry entry; ``ValueError`` naming the valid choices for an unknown name."""
    why = unknown_likelihood_message(observation, name)
    if why is not None:
        field = next((f for f, c in LIKELIHOOD_FIELD_CLASS.items() if c == observation), "observation")
        raise ValueError(f"{field}: {why}")
    return LIKELIHOODS[observation][name]


def soft_floor(x: jax.Array, floor: float | None) -> jax.Array:
    """``floor + softplus(x - floor)``: ``x`` above the floor (gradient never exactly 0), or ``x``."""
    if floor is None:
        return x
    return floor + jax.nn.softplus(x - floor)


def soft_floor_inverse(y: float, floor: float | None) -> float:
    """The ``x`` with ``soft_floor(x, floor) == y`` (``y > floor``), so a floored parameter can
    start exactly at a chosen value."""
    if floor is None:
        return float(y)
    if not y > floor:
        raise ValueError(f"log sigma {y:.4g} must lie above its floor {floor:.4g}")
    return float(floor + math.log(math.expm1(y - floor)))


def learned_log_sigma(offset: jax.Array, sigma_init: float, floor: float | None) -> jax.Array:
    """A learned log-sigma from its zero-initialised offset parameter: ``log sigma_init`` at 0.

    The parameter is stored as an offset (a ``bias`` leaf, initialised to 0 like every bias) so
    every initialiser of the package starts it at ``sigma_init``; the soft floor is applied after
    the offset."""
    start = soft_floor_inverse(math.log(sigma_init), floor)
    return soft_floor(jnp.asarray(start, jnp.float32) + offset, floor)
