"""The dataset splits a training program reads: loaded and checked (:func:`load_run_data`), the
vector standardisation taken from the training split (:func:`vec_norm_entry`), and put on the
devices (:func:`device_data`). Shared by :func:`mqvae_jax.vae.train.train_vae` and the temperature
rule's warm-up (:mod:`mqvae_jax.vae.temperature`), which must see the same data the same way."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from mqvae_jax.core import data as data_lib
from mqvae_jax.vae.config import TrainConfig
from mqvae_jax.vae.engine import Programs, put_global, vector_norm


class RunData(NamedTuple):
    meta: dict
    train: dict
    val: dict
    n_train: int
    n_val: int
    img_shape: tuple
    vec_dim: int


def load_run_data(dataset_dir: Path, tc: TrainConfig) -> RunData:
    """The train and val splits, checked against each other and the batch size."""
    dataset_dir = Path(dataset_dir)
    meta = data_lib.load_meta(dataset_dir)
    train = data_lib.load_split(dataset_dir / "train.npz")
    val = data_lib.load_split(dataset_dir / "val.npz")
    n_train, n_val = train["img"].shape[0], val["img"].shape[0]
    img_shape = tuple(train["img"].shape[1:])
    vec_dim = int(train["vec"].shape[1])
    if val["vec"].shape[1] != vec_dim or tuple(val["img"].shape[1:]) != img_shape:
        raise data_lib.DatasetError(
            f"val/vec: validation split shapes {val['img'].shape[1:]}, {val['vec'].shape[1:]} differ from train "
            f"{img_shape}, ({vec_dim},)"
        )
    if n_train < tc.batch_size:
        raise ValueError(f"batch_size: {tc.batch_size} exceeds the training split size {n_train}")
    if n_val < 2:
        raise data_lib.DatasetError(f"val/img: the validation split needs >= 2 tuples (per-dimension std), got {n_val}")
    return RunData(meta, train, val, n_train, n_val, img_shape, vec_dim)


def vec_norm_entry(tc: TrainConfig, data: RunData) -> dict:
    """``{"vec_norm": [loc, scale]}`` from the training split when ``tc.vec_standardize``, else
    nothing (so runs without it keep their config and fingerprint)."""
    if not tc.vec_standardize:
        return {}
    loc, scale = vector_norm(data.train["vec"])
    return {"vec_norm": [list(loc), list(scale)]}


def device_data(data: RunData, progs: Programs, tc: TrainConfig) -> dict:
    """The splits on device, replicated; the validation split padded to whole eval batches."""
    eval_bs = min(tc.eval_batch_size, data.n_val)
    pad = -(-data.n_val // eval_bs) * eval_bs - data.n_val
    return {
        "train_img": put_global(data.train["img"], progs.replicated),
        "train_vec": put_global(data.train["vec"], progs.replicated),
        "val_img": put_global(np.concatenate([data.val["img"], np.zeros((pad,) + data.img_shape, np.uint8)]),
                              progs.replicated),
        "val_vec": put_global(np.concatenate([data.val["vec"], np.zeros((pad, data.vec_dim), np.float32)]),
                              progs.replicated),
    }
