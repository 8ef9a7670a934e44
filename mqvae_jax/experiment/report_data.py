"""A run folder's artifacts as the report reads them (:class:`Run`, :func:`load_run`) and the
report's number formatting and Markdown tables."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np


def _read(path) -> dict | None:
    p = Path(path)
    return json.loads(p.read_text()) if p.exists() else None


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

    def skipped_worlds(self) -> dict:
        """combo -> why train-world did not train it (the stage's record, e.g. an empty mask)."""
        summary = (self.stages.get("train-world") or {}).get("summary") or {}
        return {n: v["skipped"] for n, v in summary.items() if isinstance(v, dict) and "skipped" in v}


def load_run(root, cfg) -> Run:
    """Read every artifact the report uses, once."""
    from mqvae_jax.experiment.layout import read_stage, world_name

    root = Path(root)
    stages = {s: read_stage(root, s) for s in ("collect", "train-vae", "analyze", "train-world", "evaluate")}
    methods = list(cfg.train.methods)
    analyses = {m: a for m in methods if (a := _read(root / "analyze" / m / "analysis.json"))}
    trained = {m: t for m in methods if (t := _read(root / "train-vae" / m / "summary.json"))}
    worlds, test_eval = {}, {}
    for m in methods:
        for k in cfg.world.maskings:
            n = world_name(m, k)
            if (s := _read(root / "train-world" / n / "summary.json")):
                worlds[n] = s
                with np.load(root / "train-world" / n / "test_eval.npz") as f:
                    test_eval[n] = {key: f[key] for key in f.files}
    ev = _read(root / "evaluate" / "summary.json")
    episodes = {}
    for n in (ev or {}).get("combos", {}):
        if (rec := _read(root / "evaluate" / n / "episodes.json")):
            episodes[n] = rec["records"]
    return Run(root, cfg, stages, analyses, trained, worlds, test_eval, ev, episodes)
