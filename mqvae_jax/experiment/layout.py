"""The run folder's layout: where each stage's artifacts live.

``ROOT/collect/dataset``, ``ROOT/train-vae/METHOD``, ``ROOT/analyze``,
``ROOT/train-world/METHOD_MASKING[/seedJ]``, ``ROOT/evaluate``, ``ROOT/report``; each stage folder
holds a ``stage.json`` once the stage completed (docs/pipeline.md). Shared by the pipeline and
the report, which must agree on it. Files are read through :mod:`mqvae_jax.experiment.artifacts`
(one checked loader per kind of file).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import numpy as np

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.experiment.artifacts import STAGE_FILE, load_train_summary, read_record, read_stage_record  # noqa: F401


def write_json(path: Path, obj) -> None:
    """Atomically write ``obj`` as sorted, indented JSON (numpy values and paths allowed)."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=json_default))


def json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_json(path) -> dict:
    """The JSON object in ``path``; a missing or malformed file is a :class:`StageError` naming it."""
    return read_record(path)


def read_stage(root, stage: str) -> dict | None:
    """The completed ``stage.json`` of ``stage`` under ``root`` (checked), or ``None``."""
    return read_stage_record(root, stage)


def dataset_dir(root) -> Path:
    return Path(root) / "collect" / "dataset"


def method_dirs(root, cfg) -> dict[str, Path]:
    """One folder per method of the run config's ``train.methods``."""
    return {m: Path(root) / "train-vae" / m for m in cfg.train.methods}


def world_name(method: str, masking: str) -> str:
    return f"{method}_{masking}"


def world_seed_dir(folder: Path, seed_index: int) -> Path:
    """Where world-model seed ``seed_index`` of a combination lives: seed 0 in the
    combination's folder itself (with the test-set figures' data), seed j >= 1 in ``seed{j}/``."""
    return folder if seed_index == 0 else folder / f"seed{seed_index}"


#: A VAE seed other than the median lives in ``<folder>/vae-seed-<seed>`` of every stage that keeps
#: per-VAE-seed artifacts (analyze, train-world); the median model's are in ``<folder>`` itself.
VAE_SEED_PREFIX = "vae-seed-"


def closed_loop_seeds(train_summary: Mapping, k: int) -> list[int]:
    """The VAE seeds the closed loop runs on with ``evaluate.vae_seeds = k``: the median model first
    (the paper's protocol, alone when ``k = 1``), then the other seeds that did not diverge, in
    training order. Seeds are independent draws, so the ones after the median are a random sample
    of the method's seeds; only the median is selected (by its validation loss)."""
    median = train_summary.get("median_seed")
    if median is None:
        return []
    dead = {int(d["seed"]) for d in train_summary.get("diverged", [])}
    others = [int(s) for s in train_summary.get("seeds", []) if int(s) != int(median) and int(s) not in dead]
    return [int(median), *others][:max(int(k), 1)]


def vae_seed_dir(folder: Path, vae_seed: int | None, median_seed: int | None) -> Path:
    """Where VAE seed ``vae_seed``'s artifacts of a method (or a method's world models) live under
    ``folder``: ``folder`` itself for the median model (or ``vae_seed`` None), else
    ``folder/vae-seed-<seed>``."""
    if vae_seed is None or median_seed is None or int(vae_seed) == int(median_seed):
        return Path(folder)
    return Path(folder) / f"{VAE_SEED_PREFIX}{int(vae_seed)}"


def median_seed(root, method: str) -> int | None:
    """The median VAE seed of ``method`` (train-vae's ``summary.json``), None when absent."""
    summary = load_train_summary(Path(root) / "train-vae" / method / "summary.json", optional=True)
    return None if summary is None else summary.get("median_seed")
