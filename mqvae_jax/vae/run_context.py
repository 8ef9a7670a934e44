"""What one :func:`~mqvae_jax.vae.train.train_vae` call shares between its training loop
(:mod:`mqvae_jax.vae.train`) and the records it writes (:mod:`mqvae_jax.vae.records`): the
run's configs, compiled programs, folder and seeds. Both import it from here, below them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mqvae_jax.vae.config import TrainConfig
from mqvae_jax.vae.engine import Programs


@dataclasses.dataclass
class TrainRun:
    """What every step of one :func:`~mqvae_jax.vae.train.train_vae` call shares."""

    tc: TrainConfig
    progs: Programs
    out_dir: Path
    fingerprint: str
    is_main: bool
    seeds: list
    label: str = ""

    @property
    def metrics_path(self) -> Path:
        return self.out_dir / "metrics.jsonl"
