"""Flax modules of the paper's networks (Table A1, Fig. 5, Table A2).

How the tables are read where they are ambiguous:

* Every hidden layer is ``Dense/Conv -> LayerNorm -> Swish`` (VAE) or ``Dense -> LayerNorm
  -> Tanh`` (world model); "Swish + Layer normalization" is read as normalise-then-activate.
  For convolutional feature maps LayerNorm normalises over the channel axis.
* Encoder image branch: 5 convolutions, stride 2, 'SAME' padding, kernels (4,3,3,3,3),
  output channels (8,16,32,64,128): 64x64x3 -> 2x2x128, flattened to 512.
  Vector branch: FC (8,32,128). The two are concatenated and pass FC (100,80,60), then
  linear heads give the encoder's mean and log-std of ``|Z|``.
* Decoder: FC (60,80,100) from ``z``. Vector branch FC (128,32,8) then a linear head giving
  the Gaussian mean and log-std of the vector. Image branch: FC to 2x2x128, then 5
  transposed convolutions, stride 2, kernels (3,3,3,3,4); the table's deconvolution
  channels (128,64,32,16,8) are read as each layer's *input* channels, mirroring the
  encoder, so the layers map 128->64->32->16->8->3 and the last one (no norm, no
  activation) outputs the continuous-Bernoulli logits of the 64x64x3 image.

The likelihood of each observation class is a choice (:mod:`mqvae_jax.core.likelihoods`; the
defaults are the paper's continuous Bernoulli image and predicted-std Gaussian vector). The
decoder builds the scale output the chosen entry asks for: the vector's log-std head only for
``gaussian_predicted``, a learned ``img_log_sigma`` / ``vec_log_sigma`` (a zero-initialised
``bias`` offset from ``log sigma``) for ``gaussian_learned``, a constant for ``gaussian``. With the
defaults the parameters are the ones above, exactly.

``conv_impl`` selects how the (transposed) convolutions are computed, with the same
parameters either way: ``"xla"`` uses ``nn.Conv`` / ``nn.ConvTranspose``; ``"matmul"`` uses
:class:`MatmulConv` (``transpose=True`` for the decoder), which gather the kernel windows by
slicing and multiply them with the kernel in one ``dot_general``. Under ``jax.vmap`` over
per-seed parameters the first become grouped convolutions (slow in cuDNN), the second a
batched matmul with the seed as its batch dimension.

``dtype`` is the compute dtype of the hidden layers (mixed precision): ``float32`` (the
default, the paper's setting) or ``bfloat16``, which halves the activation traffic that
bounds a training step on a GPU. Parameters stay float32 either way (flax's ``param_dtype``),
LayerNorm statistics are computed in float32, and every output the loss reads (encoder
mean / log-std, vector mean / log-std, image logits) is float32.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.likelihoods import MODEL_LIKELIHOOD_DEFAULTS, Likelihood, get_likelihood, learned_log_sigma

CONV_IMPLS = ("xla", "matmul")
COMPUTE_DTYPES = ("float32", "bfloat16")


class _DenseBlock(nn.Module):
    features: int
    activation: str = "swish"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.features, dtype=self.dtype)(x)
        x = nn.LayerNorm(dtype=self.dtype)(x)
        return nn.swish(x) if self.activation == "swish" else jnp.tanh(x)


def check_conv_impl(conv_impl: str) -> None:
    if conv_impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl: must be one of {CONV_IMPLS}, got {conv_impl!r}")


def check_compute_dtype(compute_dtype: str) -> None:
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype: must be one of {COMPUTE_DTYPES}, got {compute_dtype!r}")


def _matmul(x, w, out_dtype=None):
    """``x [..., K] @ w [K, N] -> [..., N]`` in ``x``'s dtype (``w`` is cast to it), the
    result in ``out_dtype`` (default ``x``'s; accumulation is float32 on the backends)."""
    return jax.lax.dot_general(x, w.astype(x.dtype), (((x.ndim - 1,), (0,)), ((), ())),
                               preferred_element_type=out_dtype)


def _shifted_windows(x, k: int, stride: int, out_hw: tuple[int, int]):
    """Kernel windows of ``x [..., Hp, Wp, C]`` (already padded) by strided slicing.

    Returns ``[..., Ho, Wo, k*k*C]``, tap-major (``(i, j, c)``) like ``kernel.reshape(k*k*C, -1)``
    for a ``[k, k, C, O]`` kernel: ``out[..., p, q, (i, j, c)] = x[..., stride*p + i, stride*q + j, c]``.
    Pure data movement, so it never becomes a convolution, and its transpose (for the
    gradient) is a sum of interior-padded copies.
    """
    ho, wo = out_hw
    lead = x.ndim - 3
    taps = []
    for i in range(k):
        for j in range(k):
            start = (0,) * lead + (i, j, 0)
            limit = x.shape[:lead] + (i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, x.shape[-1])
            taps.append(jax.lax.slice(x, start, limit, (1,) * lead + (stride, stride, 1)))
    return jnp.concatenate(taps, axis=-1)


def _same_pads(n: int, k: int, stride: int) -> tuple[int, int]:
    """``(low, high)`` zero padding of a 'SAME' convolution (as ``lax.padtype_to_pads``)."""
    total = max((-(-n // stride) - 1) * stride + k - n, 0)
    return total // 2, total - total // 2


def conv_same(x, kernel, stride: int, out_dtype=None):
    """``nn.Conv(O, (k, k), strides=stride, padding="SAME")`` without bias, as a matmul.

    ``x [..., H, W, C]``, ``kernel [k, k, C, O]`` -> ``[..., ceil(H/s), ceil(W/s), O]``,
    computed in ``x``'s dtype, the result in ``out_dtype`` (default: ``x``'s).
    """
    k, _, c, o = kernel.shape
    h, w = x.shape[-3], x.shape[-2]
    ph, pw = _same_pads(h, k, stride), _same_pads(w, k, stride)
    xp = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [ph, pw, (0, 0)])
    win = _shifted_windows(xp, k, stride, (-(-h // stride), -(-w // stride)))
    return _matmul(win, kernel.reshape(k * k * c, o), out_dtype)


def _transpose_phase_taps(k: int, stride: int) -> tuple[np.ndarray, int]:
    """Which kernel tap feeds which output phase of a 'SAME' ``lax.conv_transpose``, per axis.

    ``lax.conv_transpose`` (``transpose_kernel=False``: no flip) correlates the kernel with
    the input dilated by ``stride`` and padded by ``pad_lo`` (``k + s - 2`` in total,
    ``pad_lo = k - 1`` if ``s > k - 1`` else ``ceil((k + s - 2) / 2)``): k=3, s=2 pads
    (2, 1), k=4, s=2 pads (2, 2). Output ``o = s*p + r`` then only sees the taps ``t`` with
    ``r + t - pad_lo`` divisible by ``s``, each reading the undilated input at
    ``p + d``, ``d = (r + t - pad_lo) / s``. Returns ``(sel [D, s, k], d_min)`` with
    ``sel[d - d_min, r, t] = 1`` for those pairs (``D`` offsets cover all of them;
    ``d_min <= 0 <= d_min + D - 1`` since ``0 <= pad_lo <= s + k - 2``).
    """
    pad_lo = k - 1 if stride > k - 1 else -(-(k + stride - 2) // 2)
    pairs = [(r, t, (r + t - pad_lo) // stride) for r in range(stride) for t in range(k)
             if (r + t - pad_lo) % stride == 0]
    d_min = min(d for _, _, d in pairs)
    sel = np.zeros((max(d for _, _, d in pairs) - d_min + 1, stride, k), np.float32)
    for r, t, d in pairs:
        sel[d - d_min, r, t] = 1.0
    return sel, d_min


def conv_transpose_same(x, kernel, stride: int, out_dtype=None):
    """``nn.ConvTranspose(O, (k, k), strides=stride, padding="SAME")`` without bias, as a matmul.

    ``x [..., H, W, C]``, ``kernel [k, k, C, O]`` -> ``[..., s*H, s*W, O]`` (dtypes as
    :func:`conv_same`).

    Sub-pixel form: instead of multiplying the zeros of the dilated input, every output
    phase ``(r_h, r_w)`` is a stride-1 correlation of the undilated input with the taps that
    reach it (:func:`_transpose_phase_taps`). All phases read the same ``D x D`` input
    windows (D = 2 for k = 3, 3 for k = 4), so they share one window tensor and one matmul
    with a ``[D*D*C, s*s*O]`` kernel that holds each phase's taps (zeros where a phase has
    none); the phases are then interleaved into the ``s``-times larger image.
    """
    k, _, c, o = kernel.shape
    sel, d_min = _transpose_phase_taps(k, stride)
    n_off = sel.shape[0]
    sel = jnp.asarray(sel, kernel.dtype)
    # [D, D, C, s, s, O]: phase (rh, rw) weight of the input at offset (dh, dw). HIGHEST so
    # that selecting taps is exact (and so is its transpose, the kernel gradient) where the
    # default precision multiplies float32 in TF32/bf16 passes.
    phase_kernel = jnp.einsum("art,bsu,tuco->abcrso", sel, sel, kernel, precision=jax.lax.Precision.HIGHEST)
    phase_kernel = phase_kernel.reshape(n_off * n_off * c, stride**2 * o)
    pad = [(0, 0)] * (x.ndim - 3) + [(-d_min, d_min + n_off - 1)] * 2 + [(0, 0)]
    h, w = x.shape[-3], x.shape[-2]
    y = _matmul(_shifted_windows(jnp.pad(x, pad), n_off, 1, (h, w)), phase_kernel, out_dtype)
    y = y.reshape(y.shape[:-1] + (stride, stride, o))  # [..., H, W, rh, rw, O]
    y = jnp.swapaxes(y, -4, -3)  # [..., H, rh, W, rw, O]
    return y.reshape(y.shape[:-5] + (h * stride, w * stride, o))


class MatmulConv(nn.Module):
    """:func:`conv_same` (or, with ``transpose``, :func:`conv_transpose_same`) plus bias;
    parameters (names, shapes, initialisers) as ``nn.Conv`` / ``nn.ConvTranspose``.
    Computed in ``dtype``, the result in ``out_dtype`` (default ``dtype``)."""

    features: int
    kernel_size: int
    stride: int = 2
    transpose: bool = False
    dtype: Any = jnp.float32
    out_dtype: Any = None

    @nn.compact
    def __call__(self, x):
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        op = conv_transpose_same if self.transpose else conv_same
        out_dtype = self.dtype if self.out_dtype is None else self.out_dtype
        return op(x.astype(self.dtype), kernel, self.stride, out_dtype) + bias.astype(out_dtype)


class Encoder(nn.Module):
    """``(img [B,H,W,C] in [0,1], vec [B,Dv]) -> (mean [B,|Z|], log_std [B,|Z|])``."""

    latent_dim: int = 50
    conv_kernels: Sequence[int] = (4, 3, 3, 3, 3)
    conv_channels: Sequence[int] = (8, 16, 32, 64, 128)
    vec_units: Sequence[int] = (8, 32, 128)
    joint_units: Sequence[int] = (100, 80, 60)
    conv_impl: str = "xla"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, img, vec):
        check_conv_impl(self.conv_impl)
        dt = self.dtype
        h = img
        for i, (k, c) in enumerate(zip(self.conv_kernels, self.conv_channels)):
            if self.conv_impl == "matmul":
                h = MatmulConv(c, k, dtype=dt, name=f"Conv_{i}")(h)  # nn.Conv's automatic name
            else:
                h = nn.Conv(c, (k, k), strides=(2, 2), padding="SAME", dtype=dt)(h)
            h = nn.LayerNorm(dtype=dt)(h)
            h = nn.swish(h)
        h = h.reshape(h.shape[:-3] + (-1,))
        v = vec
        for u in self.vec_units:
            v = _DenseBlock(u, dtype=dt)(v)
        x = jnp.concatenate([h, v.astype(h.dtype)], axis=-1)
        for u in self.joint_units:
            x = _DenseBlock(u, dtype=dt)(x)
        mean = nn.Dense(self.latent_dim, dtype=jnp.float32, name="mean")(x)
        log_std = nn.Dense(self.latent_dim, dtype=jnp.float32, name="log_std")(x)
        return mean, log_std


class _LearnedLogSigma(nn.Module):
    """One learned log-sigma per channel / component: ``log sigma_init`` plus a zero-initialised
    ``bias`` offset, soft-floored (:func:`mqvae_jax.core.likelihoods.learned_log_sigma`)."""

    features: int
    sigma_init: float
    floor: float | None = None

    @nn.compact
    def __call__(self):
        offset = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return learned_log_sigma(offset, self.sigma_init, self.floor)


def _log_std_output(lik: Likelihood, sigma: float, shape, learned: Callable, predicted: Callable | None = None):
    """The decoder's log-std output for ``lik``'s scale kind, broadcast to ``shape`` (``None``
    for a likelihood without a scale). ``learned`` / ``predicted`` create the parameters."""
    if lik.scale == "predicted":
        return predicted()
    if lik.scale == "learned":
        return jnp.broadcast_to(learned(), shape)
    if lik.scale == "fixed":
        return jnp.full(shape, math.log(sigma), jnp.float32)
    return None


class Decoder(nn.Module):
    """``z [B,|Z|] -> {img_logits [B,H,W,C], vec_mean [B,Dv], vec_log_std [B,Dv]}`` plus
    ``img_log_std [B,1,1,C]`` for a Gaussian image likelihood (module docstring)."""

    vec_dim: int = 2
    img_shape: Sequence[int] = (64, 64, 3)
    joint_units: Sequence[int] = (60, 80, 100)
    vec_units: Sequence[int] = (128, 32, 8)
    deconv_kernels: Sequence[int] = (3, 3, 3, 3, 4)
    deconv_channels: Sequence[int] = (128, 64, 32, 16, 8)
    conv_impl: str = "xla"
    dtype: Any = jnp.float32
    image_likelihood: str = MODEL_LIKELIHOOD_DEFAULTS["image_likelihood"]
    vector_likelihood: str = MODEL_LIKELIHOOD_DEFAULTS["vector_likelihood"]
    image_sigma: float = MODEL_LIKELIHOOD_DEFAULTS["image_sigma"]
    vector_sigma: float = MODEL_LIKELIHOOD_DEFAULTS["vector_sigma"]

    @nn.compact
    def __call__(self, z):
        check_conv_impl(self.conv_impl)
        img_lik, vec_lik = get_likelihood("img", self.image_likelihood), get_likelihood("vec", self.vector_likelihood)
        dt = self.dtype
        x = z
        for u in self.joint_units:
            x = _DenseBlock(u, dtype=dt)(x)
        v = x
        for u in self.vec_units:
            v = _DenseBlock(u, dtype=dt)(v)
        vec_mean = nn.Dense(self.vec_dim, dtype=jnp.float32, name="vec_mean")(v)
        vec_log_std = _log_std_output(
            vec_lik, self.vector_sigma, vec_mean.shape,
            learned=lambda: _LearnedLogSigma(self.vec_dim, self.vector_sigma, vec_lik.log_sigma_floor,
                                             name="vec_log_sigma")(),
            predicted=lambda: nn.Dense(self.vec_dim, dtype=jnp.float32, name="vec_log_std")(v))

        n_up = len(self.deconv_kernels)
        H, W, C = self.img_shape
        h0, w0 = H // 2**n_up, W // 2**n_up
        if h0 * 2**n_up != H or w0 * 2**n_up != W:
            raise ValueError(f"img_shape: {self.img_shape} is not divisible by 2^{n_up}")
        h = _DenseBlock(h0 * w0 * self.deconv_channels[0], dtype=dt)(x)
        h = h.reshape(h.shape[:-1] + (h0, w0, self.deconv_channels[0]))
        out_channels = tuple(self.deconv_channels[1:]) + (C,)
        for i, (k, c) in enumerate(zip(self.deconv_kernels, out_channels)):
            last = i == n_up - 1
            if self.conv_impl == "matmul":  # nn.ConvTranspose's automatic name
                h = MatmulConv(c, k, transpose=True, dtype=dt, out_dtype=jnp.float32 if last else None,
                               name=f"ConvTranspose_{i}")(h)
            else:
                h = nn.ConvTranspose(c, (k, k), strides=(2, 2), padding="SAME", dtype=dt)(h)
            if not last:
                h = nn.LayerNorm(dtype=dt)(h)
                h = nn.swish(h)
        h = h.astype(jnp.float32)  # pre-sigmoid: the CB logits, or the logits of a Gaussian's mean
        out = {"img_logits": h, "vec_mean": vec_mean, "vec_log_std": vec_log_std}
        img_log_std = _log_std_output(
            img_lik, self.image_sigma, h.shape[:-3] + (1, 1, C),
            learned=lambda: _LearnedLogSigma(C, self.image_sigma, img_lik.log_sigma_floor, name="img_log_sigma")())
        if img_log_std is not None:
            out["img_log_std"] = img_log_std
        return out


class VAE(nn.Module):
    """The paper's VAE (Fig. 5). ``vec_dim`` 2 (highway velocity) or 4 (stretch arm).

    ``conv_impl`` (``"xla"`` or ``"matmul"``, see the module docstring) and ``dtype`` do not
    change the parameters, so a model trained with one can be applied with the other.

    ``vec_loc`` / ``vec_scale`` (per component, or ``None``): the vector observation is
    standardised, ``(vec - loc) / scale``, before the encoder, and the decoder's Gaussian lives
    in those units; ``decode`` returns it in the observation's own units (mean ``* scale +
    loc``, log-std ``+ log scale``). The model's likelihood of ``x_vec`` is the standardised
    one, ``log p(vec) + vec_log_jacobian()`` (:func:`mqvae_jax.core.losses.vae_log_densities`).

    ``image_likelihood``, ``vector_likelihood``, ``image_sigma``, ``vector_sigma``: the likelihood
    of each class (:mod:`mqvae_jax.core.likelihoods`; defaults: the paper's). ``decode`` returns
    the distributions' parameters, :meth:`decode_mean` their means (what reconstructions show).
    """

    latent_dim: int = 50
    vec_dim: int = 2
    img_shape: Sequence[int] = (64, 64, 3)
    conv_impl: str = "xla"
    dtype: Any = jnp.float32
    vec_loc: tuple | None = None
    vec_scale: tuple | None = None
    image_likelihood: str = MODEL_LIKELIHOOD_DEFAULTS["image_likelihood"]
    vector_likelihood: str = MODEL_LIKELIHOOD_DEFAULTS["vector_likelihood"]
    image_sigma: float = MODEL_LIKELIHOOD_DEFAULTS["image_sigma"]
    vector_sigma: float = MODEL_LIKELIHOOD_DEFAULTS["vector_sigma"]

    def setup(self):
        self.encoder = Encoder(latent_dim=self.latent_dim, conv_impl=self.conv_impl, dtype=self.dtype)
        self.decoder = Decoder(vec_dim=self.vec_dim, img_shape=tuple(self.img_shape), conv_impl=self.conv_impl,
                               dtype=self.dtype, **self.likelihood_fields())

    def likelihood_fields(self) -> dict:
        """The four likelihood attributes, as ``make_model`` / a saved model description hold them."""
        return {k: getattr(self, k) for k in MODEL_LIKELIHOOD_DEFAULTS}

    def likelihoods(self) -> dict[str, Likelihood]:
        """``{"img": ..., "vec": ...}``: the registry entries of this model's likelihoods."""
        return {"img": get_likelihood("img", self.image_likelihood), "vec": get_likelihood("vec", self.vector_likelihood)}

    def _standardise(self, vec):
        if self.vec_loc is None:
            return vec
        return (vec - jnp.asarray(self.vec_loc, vec.dtype)) / jnp.asarray(self.vec_scale, vec.dtype)

    def _to_observation_units(self, out):
        if self.vec_loc is None:
            return out
        scale = jnp.asarray(self.vec_scale, jnp.float32)
        return {**out, "vec_mean": out["vec_mean"] * scale + jnp.asarray(self.vec_loc, jnp.float32),
                "vec_log_std": out["vec_log_std"] + jnp.log(scale)}

    def vec_log_jacobian(self) -> float:
        """``sum log scale``: added to a Gaussian log-density of the raw vector it gives the
        density of the standardised vector the model is trained on (0 without standardisation)."""
        return 0.0 if self.vec_scale is None else float(np.sum(np.log(np.asarray(self.vec_scale, np.float64))))

    def encode(self, img, vec):
        return self.encoder(img, self._standardise(vec))

    def decode(self, z):
        return self._to_observation_units(self.decoder(z))

    def decode_mean(self, z):
        """``{"img": [B,H,W,C] in [0, 1], "vec": [B,Dv]}``: the means of the decoder's distributions
        at ``z`` (for the continuous Bernoulli its mean, not ``sigmoid(logits)``)."""
        out = self.decode(z)
        return {name: lik.mean(out) for name, lik in self.likelihoods().items()}

    def __call__(self, img, vec, key):
        """Encode, draw ``z = mean + std * eps`` (reparameterisation), decode."""
        mean, log_std = self.encoder(img, self._standardise(vec))
        eps = jax.random.normal(key, mean.shape, mean.dtype)
        z = mean + jnp.exp(log_std) * eps
        return {"z": z, "z_mean": mean, "z_log_std": log_std, **self.decode(z)}


class GaussianMLP(nn.Module):
    """World-model MLP (Table A2): ``x -> (mean [out_dim], log_std [out_dim])``.

    Hidden layers ``Dense -> LayerNorm -> Tanh``; linear heads for mean and log-std.
    """

    hidden: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x):
        for u in self.hidden:
            x = _DenseBlock(u, activation="tanh")(x)
        mean = nn.Dense(self.out_dim, name="mean")(x)
        log_std = nn.Dense(self.out_dim, name="log_std")(x)
        return mean, log_std


def image_to_unit(img: jax.Array) -> jax.Array:
    """An image as float32 in [0, 1] (the encoder input and the likelihood's target).

    ``uint8`` images (0..255) are scaled by 1/255; floating-point images are taken to be in
    [0, 1] already and used as they are (their values are not checked: that would need a
    device-to-host sync inside a jitted step). Any other dtype is refused, since whether it
    holds 0..255 or 0..1 cannot be told from the dtype.
    """
    dtype = img.dtype if hasattr(img, "dtype") else jnp.asarray(img).dtype
    if dtype == jnp.uint8:
        return jnp.asarray(img, jnp.float32) / 255.0
    if jnp.issubdtype(dtype, jnp.floating):
        return jnp.asarray(img, jnp.float32)
    raise TypeError(f"img: dtype {dtype} is not an image dtype; pass uint8 (0..255, scaled by 1/255) or "
                    f"float in [0, 1] (used as is)")


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
