"""A run folder's artifacts as the report reads them (:class:`Run`, :func:`load_run`) and the
report's number formatting and Markdown tables."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mqvae_jax.experiment.artifacts import (
    load_arrays, load_episodes, load_evaluate_summary, load_train_summary, load_world_summary, read_record,
    read_stage_record,
)
from mqvae_jax.experiment.layout import world_name
from mqvae_jax.experiment.schema import task_of


def _read(path) -> dict | None:
    """The JSON object in ``path``, None when the file does not exist (checked: a malformed one is
    a :class:`StageError` naming it)."""
    return read_record(path, optional=True)


def _fmt(v, nd=3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return f"{int(v):,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{nd}g}" if abs(v) < 1e4 else f"{v:,.0f}"
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(c) if not isinstance(c, str) else c for c in row) + " |" for row in rows]
    return "\n".join(lines)


@dataclasses.dataclass
class Run:
    """Everything the report reads from one run folder (missing parts are empty)."""

    root: Path
    cfg: object
    stages: dict
    analyses: dict  # method -> analysis.json
    trained: dict  # method -> train-vae summary.json
    worlds: dict  # combo -> train-world summary.json
    test_eval: dict  # combo -> test_eval.npz arrays
    ev: dict | None  # evaluate/summary.json
    episodes: dict  # combo -> episode records

    def budgeted_episodes(self, combo: str) -> list[dict]:
        """``combo``'s episodes that ran under the real-time budget: all of them, or with
        ``iterations_mode=calibrate`` only the calibration episodes (the others ran a given count)."""
        recs = self.episodes.get(combo) or []
        if (self.ev or {}).get("iterations_mode") == "calibrate":
            return [r for r in recs if r.get("calibration")]
        return list(recs)

    @property
    def task(self):
        """The run's :class:`envs.task.Task`."""
        return task_of(self.cfg.task)

    def groups(self) -> tuple[str | None, list]:
        """``(record key, values)`` the task groups its episodes by (the per-target table), the
        values those of the episodes in order; ``(None, [])`` without grouping."""
        key = self.task.group_key
        if key is None:
            return None, []
        return key, sorted({round(float(r[key]), 6) for rs in self.episodes.values() for r in rs if key in r})

    def median_seed(self, method: str) -> int | None:
        """The median VAE seed of ``method`` (the paper's protocol), from train-vae's summary."""
        return (self.trained.get(method) or {}).get("median_seed")

    def vae_seeds(self, combo: str) -> list:
        """The VAE seeds ``combo``'s episodes ran on (one, unnamed, for a run from before
        ``evaluate.vae_seeds``)."""
        return sorted({r.get("vae_seed") for r in self.episodes.get(combo) or []}, key=lambda s: (s is None, s))

    def median_episodes(self, combo: str) -> list[dict]:
        """``combo``'s episodes on the median VAE alone (the paper's protocol)."""
        med = self.median_seed(combo.rsplit("_", 1)[0])
        return [r for r in self.episodes.get(combo) or [] if r.get("vae_seed", med) == med]

    def skipped_worlds(self) -> dict:
        """combo -> why train-world did not train it (the stage's record, e.g. an empty mask)."""
        summary = (self.stages.get("train-world") or {}).get("summary") or {}
        return {n: v["skipped"] for n, v in summary.items() if isinstance(v, dict) and "skipped" in v}


def load_run(root, cfg) -> Run:
    """Read every artifact the report uses, once, through the checked loaders of
    :mod:`mqvae_jax.experiment.artifacts`."""
    root = Path(root)
    stages = {s: read_stage_record(root, s) for s in ("collect", "train-vae", "analyze", "train-world", "evaluate")}
    methods = list(cfg.train.methods)
    analyses = {m: a for m in methods if (a := _read(root / "analyze" / m / "analysis.json"))}
    trained = {m: t for m in methods if (t := load_train_summary(root / "train-vae" / m / "summary.json", True))}
    worlds, test_eval = {}, {}
    for m in methods:
        for k in cfg.world.maskings:
            n = world_name(m, k)
            if (s := load_world_summary(root / "train-world" / n / "summary.json")):
                worlds[n] = s
                if (arrays := load_arrays(root / "train-world" / n / "test_eval.npz", optional="skipped" in s)):
                    test_eval[n] = arrays
    ev = load_evaluate_summary(root / "evaluate" / "summary.json")
    episodes = {}
    for n in (ev or {}).get("combos", {}):
        if (rec := load_episodes(root / "evaluate" / n / "episodes.json", optional=True)):
            episodes[n] = rec["records"]
    return Run(root, cfg, stages, analyses, trained, worlds, test_eval, ev, episodes)


class Figures:
    """Draws figures into ``out_dir/figures``; a figure that cannot be drawn is listed, not fatal."""

    def __init__(self, out_dir: Path, dpi: int):
        self.dir, self.dpi = out_dir / "figures", dpi
        self.dir.mkdir(parents=True, exist_ok=True)
        self.drawn: list[str] = []
        self.missing: list[str] = []

    def __call__(self, name: str, fn: Callable, *args, **kw) -> str | None:
        try:
            p = fn(*args, path=self.dir / f"{name}.png", dpi=self.dpi, **kw)
        except Exception as e:  # a figure that cannot be drawn is reported, not fatal
            self.missing.append(f"{name}: {type(e).__name__}: {e}")
            return None
        self.drawn.append(Path(p).name)
        return f"figures/{Path(p).name}"


def _paper(run: Run) -> dict:
    """The numbers the paper reports for the run's task."""
    return dict(run.task.report.paper)
