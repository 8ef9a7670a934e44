"""The temperature rule of :mod:`mqvae_jax.core.temperature` on a dataset: measure, then set q, q_c.

:func:`measure_class_nats` trains a short warm-up with ``q = q_c = 1`` (the beta-VAE of the same
``zeta``, ``beta``, ``gamma`` and likelihoods) on the training split, with the run's own seeds,
layout and engine, and returns the mean per-class ``ln p(x_c|z)`` and ``ln p(z)`` on the
validation split: the validation metrics ``log_px_<class>`` and ``log_pz``, at the encoder's
reparameterised samples, the same quantities that enter Eq. (23), averaged over the seeds
that did not diverge. Its cost is ``temperature_epochs / epochs`` of the run's.

:func:`resolve_temperature` turns a config with ``temperature="auto"`` into the explicit config
the run trains (:func:`mqvae_jax.core.temperature.tempered_config`) and a record of the
measurement and the rule's output; a config with explicit ``q`` values comes back unchanged, with
no record. :func:`mqvae_jax.vae.train.train_vae` calls it before training and writes the record to
``config.json`` and ``summary.json`` (key ``temperature``); a resumed run reuses the recorded
measurement when its inputs are unchanged, so the resumed run trains the same ``q`` values.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.losses import QVAEConfig
from mqvae_jax.core.temperature import rule_record, tempered_config
from mqvae_jax.vae.checkpoints import dataset_fingerprint
from mqvae_jax.vae.config import RESUMABLE_FIELDS, TrainConfig, TrainingError
from mqvae_jax.vae.engine import build_programs, seed_inputs, select_devices, to_host
from mqvae_jax.vae.io import model_vec_norm
from mqvae_jax.vae.splits import RunData, device_data, load_run_data, vec_norm_entry

#: QVAEConfig fields the measurement does not depend on (the rule sets or reads them afterwards).
_NOT_MEASURED = ("q", "q_c", "s_target", "allow_unsafe", "temperature")


def warmup_config(qvae_config: QVAEConfig) -> QVAEConfig:
    """The warm-up's objective: ``q = q_c = 1`` with the same weights and likelihoods."""
    return qvae_config.replace(q=1.0, q_c=(1.0,) * qvae_config.num_classes, temperature="").validate()


def measure_class_nats(dataset_dir, qvae_config: QVAEConfig, train_config: TrainConfig, *,
                       epochs: int | None = None) -> dict:
    """Mean ``ln p(x_c|z)`` per class and ``ln p(z)`` (nats per sample) of a short warm-up.

    Args:
      dataset_dir: dataset folder; the warm-up trains on its train split and measures on val.
      qvae_config: its weights, likelihoods and class names are used (its ``q`` values are not).
      train_config: the run's; the warm-up uses its seeds, batch size and optimiser with
        ``epochs`` epochs (default ``qvae_config.temperature_epochs``) and no fault injection.
    Returns:
      ``{"log_px": {class: nats}, "log_pz": nats, "per_seed": {seed: {...}}, "epochs": n,
      "seeds": [live seed values]}``.
    """
    tc = train_config.validate()
    return _measure(load_run_data(Path(dataset_dir), tc), qvae_config.validate(), tc, epochs)


def _measure(data: RunData, qc: QVAEConfig, tc: TrainConfig, epochs: int | None) -> dict:
    epochs = qc.temperature_epochs if epochs is None else int(epochs)
    wtc = tc.replace(epochs=epochs, plant_nan=None).validate()
    progs = build_programs(warmup_config(qc), wtc, vec_dim=data.vec_dim, img_shape=data.img_shape,
                           n_train=data.n_train, n_val=data.n_val, devices=select_devices(wtc.max_devices),
                           vec_norm=model_vec_norm(vec_norm_entry(wtc, data)))
    seed_idx, active = seed_inputs(progs, wtc.num_seeds)
    state = progs.init(seed_idx, active)
    dev = device_data(data, progs, wtc)
    for epoch0 in range(epochs):
        state, _ = progs.epoch(state, seed_idx, jnp.asarray(epoch0, jnp.int32), dev["train_img"], dev["train_vec"])
    val = to_host(progs.evaluate(state.params, seed_idx, dev["val_img"], dev["val_vec"]))
    alive = np.asarray(to_host(state.alive))
    live = [i for i in range(wtc.num_seeds) if alive[i]]
    if not live:
        raise TrainingError(f"temperature: every seed of the {epochs}-epoch warm-up (q = q_c = 1) diverged; no "
                            f"log-likelihood to set q from (give q, q_c explicitly)")
    keys = ("log_pz",) + tuple(f"log_px_{c}" for c in qc.class_names)
    per_seed = {str(wtc.seed + i): {k: float(val[k][i]) for k in keys} for i in live}
    return {
        "log_px": {c: float(np.mean([val[f"log_px_{c}"][i] for i in live])) for c in qc.class_names},
        "log_pz": float(np.mean([val["log_pz"][i] for i in live])),
        "per_seed": per_seed, "epochs": epochs, "seeds": [wtc.seed + i for i in live],
    }


def rule_inputs(qc: QVAEConfig, tc: TrainConfig, data: RunData) -> dict:
    """What the measurement depends on (JSON form): a recorded measurement with equal inputs is reused."""
    train = {k: v for k, v in tc.to_dict().items() if k not in RESUMABLE_FIELDS + ("plant_nan",)}
    return json.loads(json.dumps({
        "qvae": {k: v for k, v in qc.to_dict().items() if k not in _NOT_MEASURED},
        "train": train,
        "dataset": {"train": dataset_fingerprint(data.train), "val": dataset_fingerprint(data.val)},
    }))


def resolve_with_data(data: RunData, qvae_config: QVAEConfig, train_config: TrainConfig, *,
                      previous: Mapping | None = None) -> tuple[QVAEConfig, dict | None]:
    """:func:`resolve_temperature` on splits already loaded; ``previous``: a record to reuse the
    measurement of when its inputs equal this call's."""
    qc = qvae_config.validate()
    if qc.temperature != "auto":
        return qc, None
    inputs = rule_inputs(qc, train_config, data)
    reuse = isinstance(previous, Mapping) and previous.get("inputs") == inputs and "measured" in previous
    measured = previous["measured"] if reuse else _measure(data, qc, train_config, None)
    tempered = tempered_config(qc, measured["log_px"], measured["log_pz"])
    record = {**rule_record(qc, tempered, measured["log_px"], measured["log_pz"]),
              "measured": measured, "measured_in_this_call": not reuse, "inputs": inputs}
    return tempered, record


def resolve_temperature(dataset_dir, qvae_config: QVAEConfig, train_config: TrainConfig, *,
                        previous: Mapping | None = None) -> tuple[QVAEConfig, dict | None]:
    """``(config, record)``: the config to train and what the temperature rule did.

    With ``qvae_config.temperature == "auto"`` the warm-up of :func:`measure_class_nats` runs (or a
    ``previous`` record's measurement with the same inputs is reused) and the returned config has
    ``q``, ``q_c`` set by :func:`mqvae_jax.core.temperature.tempered_config`; the record holds the
    measured nats (``log_px``, ``log_pz``, per seed under ``measured``), ``W``, ``tau = 1 - q_C``,
    ``q``, ``q_c``, ``s_target`` and ``S`` at the measured levels. Otherwise the validated config
    is returned as it is, with ``None``.
    """
    qc, tc = qvae_config.validate(), train_config.validate()
    if qc.temperature != "auto":
        return qc, None
    return resolve_with_data(load_run_data(Path(dataset_dir), tc), qc, tc, previous=previous)
