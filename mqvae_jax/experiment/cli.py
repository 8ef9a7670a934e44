"""The ``mqvae`` command.

Each subcommand is a thin dispatch to ``module:function(argv)``; the module owns its own
argparse, so a stage can be run alone (``mqvae train-vae --help``) or from the pipeline.
Modules are imported lazily so ``mqvae --help`` stays fast.

The six pipeline stages (``collect`` .. ``report``) share one interface:
``mqvae STAGE [TASK] [--preset P] --out DIR [--set key=value] [--force [STAGE]]``; ``mqvae run``
chains them (see :mod:`mqvae_jax.experiment.pipeline` and docs/pipeline.md).
"""

from __future__ import annotations

import importlib
import sys

from mqvae_jax import __version__
from mqvae_jax.experiment.suggest import did_you_mean

# subcommand -> (module, function, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "run": ("mqvae_jax.experiment.pipeline", "run_main", "whole pipeline: collect -> train-vae -> analyze -> train-world -> evaluate -> report"),
    "collect": ("mqvae_jax.experiment.pipeline", "collect_main", "collect a task's dataset (stretch-reach | highway)"),
    "train-vae": ("mqvae_jax.experiment.pipeline", "train_vae_main", "train VAE / beta-VAE / q-VAE over many seeds; keep the median model"),
    "analyze": ("mqvae_jax.experiment.pipeline", "analyze_main", "sparsity, per-dimension std, mask, reconstructions"),
    "train-world": ("mqvae_jax.experiment.pipeline", "train_world_main", "world models on masked and unmasked latents"),
    "evaluate": ("mqvae_jax.experiment.pipeline", "evaluate_main", "closed-loop control with the real-time CEM"),
    "report": ("mqvae_jax.experiment.pipeline", "report_main", "report.md and figures"),
    "export": ("mqvae_jax.experiment.export", "export_main", "copy a finished run's report inputs without its datasets and models"),
    # Low-level tools outside the pipeline's run folder.
    "train": ("mqvae_jax.experiment.train_cli", "cli_main", "train one method on a dataset folder (no pipeline bookkeeping)"),
    "plot": ("mqvae_jax.experiment.learning_curves", "plot_main", "learning-curve PNGs from a training run's metrics.jsonl"),
}


def _usage() -> str:
    lines = ["usage: mqvae COMMAND [options]", "", "commands:"]
    width = max(map(len, COMMANDS))
    for name, (_, _, help_) in COMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {help_}")
    lines.append("")
    lines.append("mqvae COMMAND --help shows a command's options.")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(__version__)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"mqvae: error: unknown command {name!r}{did_you_mean(name, COMMANDS)}\n\n{_usage()}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    fn = getattr(importlib.import_module(module), func)
    rc = fn(rest)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
