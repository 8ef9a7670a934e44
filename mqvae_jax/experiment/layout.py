"""The run folder's layout: where each stage's artifacts live and how a stage's record is read.

``ROOT/collect/dataset``, ``ROOT/train-vae/METHOD``, ``ROOT/analyze``,
``ROOT/train-world/METHOD_MASKING[/seedJ]``, ``ROOT/evaluate``, ``ROOT/report``; each stage folder
holds a ``stage.json`` once the stage completed (docs/pipeline.md). Shared by the pipeline and
the report, which must agree on it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mqvae_jax.core.data import atomic_write_text

STAGE_FILE = "stage.json"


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
    return json.loads(Path(path).read_text())


def read_stage(root, stage: str) -> dict | None:
    """The completed ``stage.json`` of ``stage`` under ``root``, or ``None``."""
    p = Path(root) / stage / STAGE_FILE
    if not p.exists():
        return None
    try:
        return read_json(p)
    except json.JSONDecodeError:
        return None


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
