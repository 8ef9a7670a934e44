"""Training the VAE family: many seeds in one jitted, vmapped program (``engine``), its
configuration (``config``), checkpoints (``checkpoints``), the run driver (``train``), what a
run records (``records``: metrics rows, summary, median model), using a trained model
(``io``), the splits a run reads (``splits``) and the temperature rule's measurement
(``temperature``). The public names are re-exported here:
``from mqvae_jax import vae; vae.train_vae(...); vae.load_vae(run_dir)``."""

from mqvae_jax.vae.checkpoints import checkpoint_manager, run_fingerprint  # noqa: F401
from mqvae_jax.vae.config import (  # noqa: F401
    GUARD_TERMS, TRAIN_METRICS, VAL_METRICS, CheckpointError, CorruptCheckpointError, TrainConfig, TrainingError,
    default_label,
)
from mqvae_jax.vae.engine import (  # noqa: F401
    Programs, TrainState, build_programs, init_params, init_state, make_model, make_optimizer, seed_inputs,
    select_devices, train_step,
)
from mqvae_jax.vae.io import encode_dataset, load_vae, reconstruct  # noqa: F401
from mqvae_jax.vae.records import read_metrics  # noqa: F401
from mqvae_jax.vae.temperature import measure_class_nats, resolve_temperature  # noqa: F401
from mqvae_jax.vae.train import train_vae  # noqa: F401
