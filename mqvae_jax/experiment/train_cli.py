"""``mqvae train``: train one method's seeds on a dataset folder, outside a pipeline run folder."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Sequence

from mqvae_jax.core.losses import QVAEConfig
from envs.registry import task_names
from mqvae_jax.experiment.config import apply_overrides as apply_overrides_tree
from mqvae_jax.experiment.errors import CLIExit, ConfigError, Parser, cli_errors, quiet_library_warnings
from mqvae_jax.experiment.lock import run_folder_lock
from mqvae_jax.experiment.presets import paper_config, qvae_preset
from mqvae_jax.experiment.schema import METHOD_LABEL, METHODS
from mqvae_jax.vae.config import TrainConfig, TrainingError
from mqvae_jax.vae.train import train_vae


def apply_overrides(qc: QVAEConfig, tc: TrainConfig, sets: Sequence[str]) -> tuple[QVAEConfig, TrainConfig]:
    """Apply ``key=value`` overrides to the QVAEConfig or TrainConfig field of that name, with the
    project's one override parser (:func:`mqvae_jax.experiment.config.apply_overrides`)."""
    qf = {f.name for f in dataclasses.fields(QVAEConfig)}
    tf = {f.name for f in dataclasses.fields(TrainConfig)}
    for s in sets:
        k = s.split("=", 1)[0].strip()
        if k in qf:
            qc = apply_overrides_tree(qc, [s])
        elif k in tf:
            tc = apply_overrides_tree(tc, [s])
        else:
            raise ConfigError(k, f"unknown key; QVAEConfig: {sorted(qf)}; TrainConfig: {sorted(tf)}")
    return qc, tc


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mqvae train`` (also read by the docs-command test)."""
    p = Parser(
        prog="mqvae train",
        description="Train VAE / beta-VAE / q-VAE over many seeds in one compiled program; keep the median model.",
    )
    p.add_argument("--data", required=True, help="dataset folder (train/val/test .npz + meta.json)")
    p.add_argument("--out", required=True, help="run folder (resumed if it holds the same run)")
    p.add_argument("--task", required=True, choices=task_names(),
                   help="the task whose paper settings (q-VAE table, latent size) the run takes")
    p.add_argument("--method", required=True, choices=METHODS, help="which of the paper's methods")
    p.add_argument("--seeds", type=int, default=25, help="number of seeds (default 25, as the paper)")
    p.add_argument("--epochs", type=int, default=100, help="passes over the training split (default 100)")
    p.add_argument("--seed", type=int, default=0, help="base seed (seed i of the run uses seed + i)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a QVAEConfig or TrainConfig field, e.g. --set beta=5 --set latent_dim=30")
    p.add_argument("--no-resume", action="store_true", help="start over, replacing an existing run in --out")
    p.add_argument("--no-progress", action="store_true", help="no per-epoch progress line")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    return p


def cli_main(argv=None) -> int:
    """``mqvae train --data DIR --out DIR --task T --method M --seeds N --epochs E [--set k=v ...]``.

    Exit codes as ``mqvae run`` (docs/pipeline.md): 2 config, 3 dataset, 4 checkpoint, 5 training
    failed (every seed diverged), 7 ``--out`` locked by another command."""
    p = build_parser()
    a = p.parse_args(argv)
    prog = "mqvae train"
    try:
        with cli_errors(prog, debug=a.debug), quiet_library_warnings(a.debug):
            qc = qvae_preset(a.task, a.method)
            tc = TrainConfig(epochs=a.epochs, num_seeds=a.seeds, seed=a.seed,
                             latent_dim=paper_config(a.task).train.latent_dim)
            qc, tc = apply_overrides(qc, tc, a.set)
            qc, tc = qc.validate(), tc.validate()  # before --out is touched
            out = Path(a.out)
            if out.exists() and not out.is_dir():
                raise ConfigError("--out", f"{out} is a file, not a run folder")
            label = METHOD_LABEL[a.method]
            with run_folder_lock(out, command=" ".join([prog, *(argv if argv is not None else sys.argv[1:])])):
                summary = train_vae(a.data, out, qc, tc, resume=not a.no_resume, progress=not a.no_progress,
                                    label=label)
            brief = {k: summary[k] for k in ("median_seed", "diverged", "images_per_s", "train_wall_s")}
            print(json.dumps(brief, indent=2))
            if summary["median_seed"] is None:
                raise TrainingError(f"{out}: every seed diverged, no median model (summary.json lists where); "
                                    f"lower the learning rate")
    except CLIExit as e:
        return e.code
    return 0


if __name__ == "__main__":
    sys.exit(cli_main())

