"""The simulator's measured minimal realization: which true factors predict (s', r) given a.

Fits small MLPs on a dataset's true state (``state`` / ``next_state``, see mqvae_jax.core.data) with
factors dropped, scores them on the test split and eliminates factors greedily
(:func:`mqvae_jax.core.latent.minimal_factors`). Prints a table and writes JSON.

    python scripts/minimal_realization.py --data DIR [--max-loss 0.01] [--out result.json]
    python scripts/minimal_realization.py --collect stretch-reach --preset paper --out result.json

``DIR`` is a dataset folder (``RUN/collect/dataset`` of a pipeline run). ``--collect`` collects a
fresh stretch-reach dataset into a temporary folder first.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

import numpy as np


def measure(data_dir, max_loss: float = 0.01, steps: int = 1500, seed: int = 0, fit_split: str = "train",
            score_split: str = "test") -> dict:
    """:func:`mqvae_jax.core.latent.minimal_factors` on a dataset folder (train -> test by default)."""
    from mqvae_jax.core.data import DatasetError, load_dataset, state_names
    from mqvae_jax.core.latent import minimal_factors

    splits, meta = load_dataset(data_dir)
    if "state" not in splits[fit_split]:
        raise DatasetError(f"{data_dir}: the splits hold no 'state' array (collected before it existed); recollect")
    t0 = time.time()
    out = minimal_factors(splits[fit_split], splits[score_split], state_names(meta), max_loss=max_loss,
                          mlp_kwargs={"steps": steps, "seed": seed})
    out.update({"data": str(data_dir), "task": meta.get("task"), "fit_split": fit_split, "score_split": score_split,
                "sizes": {s: int(splits[s]["state"].shape[0]) for s in (fit_split, score_split)},
                "seconds": round(time.time() - t0, 1)})
    return out


def format_table(res: dict) -> str:
    """Markdown: R^2 of each target with all factors and with each factor dropped."""
    head = "| factors | " + " | ".join(res["targets"]) + " |"
    lines = [head, "|" + "---|" * (len(res["targets"]) + 1)]

    def row(label, r2):
        return f"| {label} | " + " | ".join("–" if np.isnan(v) else f"{v:.3f}" for v in np.asarray(r2, float)) + " |"

    lines.append(row("all", res["full"]))
    for n, r2 in res["drop_one"].items():
        lines.append(row(f"all but {n}", r2))
    if "target_std" in res:  # the same fits as RMSE in the targets' units
        sd = np.asarray(res["target_std"])
        rmse = lambda r2: np.sqrt(np.clip(1.0 - np.asarray(r2, float), 0, None)) * sd  # noqa: E731
        lines.append(row("RMSE, all", rmse(res["full"])))
        for n, r2 in res["drop_one"].items():
            lines.append(row(f"RMSE, all but {n}", rmse(r2)))
    for st in res["steps"]:
        lines.append(row("{" + ", ".join(st["remaining"]) + "}", st["r2"]))
    lines.append("")
    lines.append(f"minimal: {res['minimal']} (dimension {res['dimension']}; a factor goes when every remaining "
                 f"target keeps R^2 within {res['max_loss']} of the full fit)")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="dataset folder")
    p.add_argument("--collect", choices=["stretch-reach"], help="collect a fresh dataset of this task first")
    p.add_argument("--preset", default="paper", help="collection preset with --collect")
    p.add_argument("--sizes", type=int, nargs=3, metavar=("TRAIN", "VAL", "TEST"),
                   help="tuple counts with --collect (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="collection seed (with --collect) and probe seed")
    p.add_argument("--max-loss", type=float, default=0.01)
    p.add_argument("--steps", type=int, default=1500, help="Adam steps per MLP fit")
    p.add_argument("--out", help="write the result as JSON here")
    args = p.parse_args(argv)
    if bool(args.data) == bool(args.collect):
        p.error("give exactly one of --data DIR or --collect TASK")
    data = args.data
    if args.collect:
        from envs.stretch_reach.collect import collect

        data = tempfile.mkdtemp(prefix="minreal_")
        sizes = dict(zip(("train", "val", "test"), args.sizes)) if args.sizes else None
        collect(data, preset=args.preset, seed=args.seed, progress=False, sizes=sizes)
    res = measure(data, max_loss=args.max_loss, steps=args.steps, seed=args.seed)
    print(format_table(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
