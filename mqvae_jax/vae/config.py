"""Configuration of a VAE training run and the engine's fixed vocabulary (metrics, guard terms).

:class:`TrainConfig` holds the hyperparameters of Table A3 (t-Adam, lr 1e-4, batch 256,
25 seeds); the errors are the ones every part of :mod:`mqvae_jax.vae` raises.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import numpy as np

from mqvae_jax.core.latent import ACTIVE_THRESHOLD
from mqvae_jax.core.losses import QVAEConfig
from mqvae_jax.core.networks import check_compute_dtype, check_conv_impl

#: Checked in this order at every step; the first non-finite one is reported as the
#: term that blew up ("z_mean" = encoder output, "grad" = any gradient leaf,
#: "update" = the parameters after the t-Adam step).
GUARD_TERMS = (
    "z_mean", "nll_vec", "nll_img", "log_pz", "log_pz_x", "recon", "prior_factor",
    "reg", "entropy", "loss", "grad", "update",
)
#: Validation metrics (means over the validation split, :mod:`mqvae_jax.vae.train` lists them);
#: ``S`` is the exponent of Eq. (23)'s product (:func:`mqvae_jax.core.losses.tempered_log_density`)
#: and ``log_px_<class>`` the per-class ``ln p(x_c|z)`` at the same sample: its inputs.
VAL_METRICS = (
    "loss", "recon", "prior_factor", "reg", "entropy", "log_pz", "log_pz_x", "kl",
    "img_mse", "img_nll", "vec_mse", "vec_nll", "hoyer", "active_dims", "S", "log_px_vec", "log_px_img",
)
TRAIN_METRICS = ("loss", "recon", "reg", "entropy", "nll_img", "nll_vec")
FORMAT_VERSION = 1


class TrainingError(RuntimeError):
    """A training run cannot start, resume or be loaded; the message says why."""


class CheckpointError(TrainingError):
    """A checkpoint or saved model is missing, corrupt, or belongs to another run."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint's content is damaged (unreadable, or its checksum does not match): an older
    intact checkpoint of the same run may be used instead."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of a training run (defaults: paper, Table A3).

    Attributes:
      epochs: number of passes over the training split.
      batch_size: samples per step (256); the last partial batch of an epoch is dropped.
      learning_rate: t-Adam step size (1e-4).
      num_seeds: seeds trained at once (the paper: 25).
      seed: base seed; seed ``i`` of the run uses the integer ``seed + i`` for its
        initialisation, data order and reparameterisation noise.
      latent_dim: ``|Z|`` (50 for highway, 30 for stretch-reach).
      k_dof: t-Adam degrees of freedom per parameter (``inf`` is Adam).
      b1, b2, eps: t-Adam moments and epsilon.
      checkpoint_every: save a checkpoint every this many epochs (and after the last).
      keep_checkpoints: checkpoints kept (older ones deleted).
      eval_batch_size: validation batch size (memory only; results do not depend on it
        beyond float summation order).
      max_devices: use at most this many devices for seed sharding (``None``: all).
      conv_impl: how the VAE computes its convolutions (:data:`mqvae_jax.core.networks.CONV_IMPLS`):
        ``"xla"`` (``nn.Conv``) or ``"matmul"`` (window slicing + one matmul, which stays
        a batched matmul when the seeds are vmapped instead of becoming a grouped
        convolution; on CPU it is also several times faster for one seed). Same
        parameters and, up to float rounding, the same numbers.
      vec_standardize: standardise the vector observation with the training split's per-component
        mean and std (the encoder's input and the decoder's Gaussian; the stretch-reach arm
        velocities are ~2 % of the positions' scale). ``False`` feeds it raw, as before.
      active_threshold: the per-dimension std above which the validation metric ``active_dims``
        counts a latent dimension (the mask threshold of :mod:`mqvae_jax.core.latent`; a run passes
        its own). A monitoring value only: it does not change the model, so a resume may change it.
      plant_nan: ``(seed_index, epoch, step)`` -- fault injection for testing the
        divergence guard: that seed's vector input is set to NaN at that (1-based) epoch
        and (0-based) step. ``None`` in real runs.
    """

    epochs: int = 100
    batch_size: int = 256
    learning_rate: float = 1e-4
    num_seeds: int = 25
    seed: int = 0
    latent_dim: int = 50
    k_dof: float = 1.0
    checkpoint_every: int = 5
    keep_checkpoints: int = 3
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    eval_batch_size: int = 512
    max_devices: int | None = None
    conv_impl: str = "matmul"
    compute_dtype: str = "float32"
    vec_standardize: bool = False
    active_threshold: float = ACTIVE_THRESHOLD
    plant_nan: tuple[int, int, int] | None = None

    def __post_init__(self):
        if self.plant_nan is not None:
            object.__setattr__(self, "plant_nan", tuple(int(v) for v in self.plant_nan))

    def validate(self) -> "TrainConfig":
        """Raise ``ValueError`` naming the first field that breaks its rule."""
        for name, most in (("epochs", 1_000_000), ("batch_size", 1_000_000), ("num_seeds", 10_000),
                           ("latent_dim", 100_000), ("checkpoint_every", 1_000_000), ("keep_checkpoints", 1_000),
                           ("eval_batch_size", 1_000_000)):
            v = getattr(self, name)
            # the upper bounds are far above any run and catch a mistyped count (epochs=1e23)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= v <= most:
                raise ValueError(f"{name}: must be an integer in [1, {most:,}], got {v!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate: must be finite and > 0, got {self.learning_rate}")
        if not self.k_dof > 0:
            raise ValueError(f"k_dof: must be > 0 (inf for Adam), got {self.k_dof}")
        for name in ("b1", "b2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name}: must lie in [0, 1), got {getattr(self, name)}")
        if not self.eps > 0:
            raise ValueError(f"eps: must be > 0, got {self.eps}")
        if not (self.active_threshold > 0 and math.isfinite(self.active_threshold)):
            raise ValueError(f"active_threshold: must be finite and > 0, got {self.active_threshold}")
        if self.max_devices is not None and self.max_devices < 1:
            raise ValueError(f"max_devices: must be >= 1 or None, got {self.max_devices}")
        check_conv_impl(self.conv_impl)
        check_compute_dtype(self.compute_dtype)
        if self.plant_nan is not None:
            if len(self.plant_nan) != 3:
                raise ValueError(f"plant_nan: must be (seed_index, epoch, step), got {self.plant_nan}")
            si, ep, st = self.plant_nan
            if not (0 <= si < self.num_seeds and ep >= 1 and st >= 0):
                raise ValueError(
                    f"plant_nan: needs 0 <= seed_index < num_seeds, epoch >= 1, step >= 0; got {self.plant_nan}"
                )
        return self

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["plant_nan"] = None if self.plant_nan is None else list(self.plant_nan)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {unknown}; known: {sorted(names)}")
        d = dict(d)
        if d.get("plant_nan") is not None:
            d["plant_nan"] = tuple(d["plant_nan"])
        return cls(**d)


# Fields that may change between a run and its resumption (they do not change numbers, or
# only their float rounding: eval_batch_size, conv_impl). Being here also keeps them out of
# the run fingerprint, so runs saved before conv_impl existed still resume.


RESUMABLE_FIELDS = ("epochs", "checkpoint_every", "keep_checkpoints", "eval_batch_size", "max_devices",
                     "conv_impl", "active_threshold")


def default_label(qc: QVAEConfig) -> str:
    """Legend name of a config: q-VAE, VAE or beta-VAE (beta=..)."""
    if qc.q < 1.0 or any(v < 1.0 for v in qc.q_c):
        return "q-VAE"
    if qc.beta == 1.0 and qc.gamma == 1.0:
        return "VAE"
    return f"beta-VAE (beta={qc.beta:g})"

