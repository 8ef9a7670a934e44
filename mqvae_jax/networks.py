"""Flax modules of the paper's networks (Table net_vae, Fig. impl_vae, Table net_world).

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
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class _DenseBlock(nn.Module):
    features: int
    activation: str = "swish"

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.features)(x)
        x = nn.LayerNorm()(x)
        return nn.swish(x) if self.activation == "swish" else jnp.tanh(x)


class Encoder(nn.Module):
    """``(img [B,H,W,C] in [0,1], vec [B,Dv]) -> (mean [B,|Z|], log_std [B,|Z|])``."""

    latent_dim: int = 50
    conv_kernels: Sequence[int] = (4, 3, 3, 3, 3)
    conv_channels: Sequence[int] = (8, 16, 32, 64, 128)
    vec_units: Sequence[int] = (8, 32, 128)
    joint_units: Sequence[int] = (100, 80, 60)

    @nn.compact
    def __call__(self, img, vec):
        h = img
        for k, c in zip(self.conv_kernels, self.conv_channels):
            h = nn.Conv(c, (k, k), strides=(2, 2), padding="SAME")(h)
            h = nn.LayerNorm()(h)
            h = nn.swish(h)
        h = h.reshape(h.shape[:-3] + (-1,))
        v = vec
        for u in self.vec_units:
            v = _DenseBlock(u)(v)
        x = jnp.concatenate([h, v], axis=-1)
        for u in self.joint_units:
            x = _DenseBlock(u)(x)
        mean = nn.Dense(self.latent_dim, name="mean")(x)
        log_std = nn.Dense(self.latent_dim, name="log_std")(x)
        return mean, log_std


class Decoder(nn.Module):
    """``z [B,|Z|] -> {img_logits [B,H,W,C], vec_mean [B,Dv], vec_log_std [B,Dv]}``."""

    vec_dim: int = 2
    img_shape: Sequence[int] = (64, 64, 3)
    joint_units: Sequence[int] = (60, 80, 100)
    vec_units: Sequence[int] = (128, 32, 8)
    deconv_kernels: Sequence[int] = (3, 3, 3, 3, 4)
    deconv_channels: Sequence[int] = (128, 64, 32, 16, 8)

    @nn.compact
    def __call__(self, z):
        x = z
        for u in self.joint_units:
            x = _DenseBlock(u)(x)
        v = x
        for u in self.vec_units:
            v = _DenseBlock(u)(v)
        vec_mean = nn.Dense(self.vec_dim, name="vec_mean")(v)
        vec_log_std = nn.Dense(self.vec_dim, name="vec_log_std")(v)

        n_up = len(self.deconv_kernels)
        H, W, C = self.img_shape
        h0, w0 = H // 2**n_up, W // 2**n_up
        if h0 * 2**n_up != H or w0 * 2**n_up != W:
            raise ValueError(f"img_shape: {self.img_shape} is not divisible by 2^{n_up}")
        h = _DenseBlock(h0 * w0 * self.deconv_channels[0])(x)
        h = h.reshape(h.shape[:-1] + (h0, w0, self.deconv_channels[0]))
        out_channels = tuple(self.deconv_channels[1:]) + (C,)
        for i, (k, c) in enumerate(zip(self.deconv_kernels, out_channels)):
            h = nn.ConvTranspose(c, (k, k), strides=(2, 2), padding="SAME")(h)
            if i < n_up - 1:
                h = nn.LayerNorm()(h)
                h = nn.swish(h)
        return {"img_logits": h, "vec_mean": vec_mean, "vec_log_std": vec_log_std}


class VAE(nn.Module):
    """The paper's VAE (Fig. impl_vae). ``vec_dim`` 2 (highway velocity) or 4 (stretch arm)."""

    latent_dim: int = 50
    vec_dim: int = 2
    img_shape: Sequence[int] = (64, 64, 3)

    def setup(self):
        self.encoder = Encoder(latent_dim=self.latent_dim)
        self.decoder = Decoder(vec_dim=self.vec_dim, img_shape=tuple(self.img_shape))

    def encode(self, img, vec):
        return self.encoder(img, vec)

    def decode(self, z):
        return self.decoder(z)

    def __call__(self, img, vec, key):
        """Encode, draw ``z = mean + std * eps`` (reparameterisation), decode."""
        mean, log_std = self.encoder(img, vec)
        eps = jax.random.normal(key, mean.shape, mean.dtype)
        z = mean + jnp.exp(log_std) * eps
        return {"z": z, "z_mean": mean, "z_log_std": log_std, **self.decoder(z)}


class GaussianMLP(nn.Module):
    """World-model MLP (Table net_world): ``x -> (mean [out_dim], log_std [out_dim])``.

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


def image_to_unit(img_uint8: jax.Array) -> jax.Array:
    """uint8 image -> float32 in [0, 1] (the encoder input and the CB target)."""
    return jnp.asarray(img_uint8, jnp.float32) / 255.0


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
