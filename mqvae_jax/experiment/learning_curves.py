"""Learning curves of VAE training runs (Fig. 6) and ``mqvae plot``, which draws them.

:func:`plot_learning_curves` reads each run folder's ``metrics.jsonl`` and draws, per metric,
the median over seeds and the 25-75 % band against the epoch; :func:`plot_main` is the
``mqvae plot`` command and :func:`build_plot_parser` its argument parser (also read by the
docs-command test).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from mqvae_jax.experiment.errors import CLIExit, ConfigError, Parser, cli_errors
from mqvae_jax.vae.config import TrainingError
from mqvae_jax.vae.records import read_metrics

#: Axis labels (with units) of metrics.jsonl keys.
YLABELS = {"img_mse": "validation MSE per pixel (intensity in [0, 1])", "vec_mse": "validation MSE per component",
           "img_nll": "validation CB NLL per image [nats]", "vec_nll": "validation NLL per vector [nats]"}


def plot_learning_curves(run_dirs: Sequence, out_png, metrics: Sequence[str] = ("img_mse", "vec_mse"),
                         labels: Sequence[str] | None = None):
    """Fig. 6: validation reconstruction error vs epoch, median over seeds and
    the 25-75 % band, one line per run (method). Returns the output path."""
    import matplotlib  # matplotlib (~0.4 s with pyplot) loads when curves are drawn, not with `mqvae plot --help`

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # the slow part (~0.3 s); after use("Agg"), so no GUI backend is tried

    titles = {"img_mse": "Image $x_{img}$: MSE", "vec_mse": "Vector $x_{vec}$: MSE",
              "img_nll": "Image $x_{img}$: CB NLL", "vec_nll": "Vector $x_{vec}$: NLL"}
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 3.8), squeeze=False)
    for j, rd in enumerate(run_dirs):
        rd = Path(rd)
        rows = read_metrics(rd)
        if not rows:
            raise TrainingError(f"{rd}/metrics.jsonl: no metrics to plot")
        if labels is not None:
            name = labels[j]
        else:
            try:
                name = json.loads((rd / "config.json").read_text()).get("label", rd.name)
            except (OSError, json.JSONDecodeError):
                name = rd.name
        epochs = sorted({r["epoch"] for r in rows})
        for ax, m in zip(axes[0], metrics):
            if m not in rows[0]:
                raise TrainingError(f"{rd}/metrics.jsonl: no metric {m!r}; have {sorted(rows[0])}")
            q = np.array([np.percentile([r[m] for r in rows if r["epoch"] == e], [25, 50, 75]) for e in epochs])
            line, = ax.plot(epochs, q[:, 1], label=name, marker="o" if len(epochs) < 12 else None, markersize=3)
            ax.fill_between(epochs, q[:, 0], q[:, 2], color=line.get_color(), alpha=0.25, linewidth=0)
    for ax, m in zip(axes[0], metrics):
        ax.set_xlabel("epoch")
        ax.set_ylabel(YLABELS.get(m, m))
        ax.set_title(titles.get(m, m))
        if m.endswith("mse"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png


def build_plot_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mqvae plot`` (also read by the docs-command test)."""
    p = Parser(prog="mqvae plot", description="learning curves (Fig. 6) of training runs")
    p.add_argument("runs", nargs="+", help="training run folders: train-vae/<method> of a run folder, or mqvae train's --out")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--metrics", default="img_mse,vec_mse", help="comma-separated metric names (metrics.jsonl keys)")
    p.add_argument("--labels", default=None, help="comma-separated legend names, one per run")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    return p


def plot_main(argv=None) -> int:
    """``mqvae plot RUN_DIR [RUN_DIR...] --out PNG [--metrics img_mse,vec_mse]``."""
    p = build_plot_parser()
    a = p.parse_args(argv)
    labels = a.labels.split(",") if a.labels else None
    if labels is not None and len(labels) != len(a.runs):
        p.error(f"--labels: {len(labels)} names for {len(a.runs)} runs")
    try:
        with cli_errors("mqvae plot", debug=a.debug):
            for rd in a.runs:
                if not Path(rd).is_dir():
                    raise ConfigError("runs", f"{rd} is not a folder (give a training run: train-vae/<method> of "
                                              "a run folder, or the --out of mqvae train)")
                if not (Path(rd) / "metrics.jsonl").is_file():
                    raise ConfigError("runs", f"{rd} holds no metrics.jsonl: not a training run folder")
            out = plot_learning_curves(a.runs, a.out, tuple(a.metrics.split(",")), labels)
    except CLIExit as e:
        return e.code
    print(out)
    return 0
