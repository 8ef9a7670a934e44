"""The report's figures, one function per figure of the paper.

Each takes plain arrays / dicts and an output path, so notebooks can call them on their own
data. Paper labels: ``learn`` (sim_learn), ``recon_img`` / ``recon_vec`` (sim_recon),
``sparse`` (sim_sparse), ``latent`` (sim_latent / exp_latent), ``world_nll`` (sim_world),
``pred_img`` / ``pred_vec`` (exp_pred), ``reward`` (exp_reward), ``ctrl`` (sim_ctrl) and
``result`` (exp_result). ``mqvae plot`` draws the learning curves of training runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from mqvae_jax.vae.config import TrainingError
from mqvae_jax.vae.train import read_metrics

METHOD_LABEL = {"vae": "VAE", "beta_vae": "β-VAE", "qvae": "q-VAE"}
MASK_LABEL = {"masked": "w/ mask", "unmasked": "w/o mask"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, dpi):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path


def combo_label(name: str) -> str:
    """``qvae_masked`` -> ``q-VAE w/ mask``."""
    for k in ("unmasked", "masked"):  # "unmasked" first: it also ends with "masked"
        if name.endswith("_" + k):
            m = name[: -len(k) - 1]
            return f"{METHOD_LABEL.get(m, m)} {MASK_LABEL[k]}"
    return METHOD_LABEL.get(name, name)


def plot_latent_std(stds: Mapping[str, Sequence[float]], threshold: float, path, dpi: int = 110, title: str = ""):
    """Fig. sim_latent / exp_latent: per method, the per-dimension std of the encoder means
    sorted in decreasing order, with the ``threshold`` line; the count above it in the title."""
    plt = _plt()
    n = len(stds)
    fig, axes = plt.subplots(1, n, figsize=(5.0 * n, 3.4), squeeze=False)
    for ax, (m, std) in zip(axes[0], stds.items()):
        s = np.sort(np.asarray(std, float))[::-1]
        k = int(np.sum(s > threshold))
        ax.bar(np.arange(1, len(s) + 1), s, color=["tab:blue" if v > threshold else "tab:gray" for v in s])
        ax.axhline(threshold, color="tab:red", ls="--", lw=1, label=f"threshold {threshold}")
        ax.set_title(f"{METHOD_LABEL.get(m, m)}: {k} of {len(s)} dims above {threshold}")
        ax.set_xlabel("latent dimension (sorted by std)")
        ax.set_ylabel("std of encoder mean")
        ax.legend(loc="upper right")
    if title:
        fig.suptitle(title)
    return _save(fig, path, dpi)


def plot_sparsity(per_seed: Mapping[str, Sequence[float]], median_model: Mapping[str, float], path, dpi: int = 110):
    """Fig. sim_sparse: Hoyer sparsity per method, box over seeds (validation split, from
    training) and the median model's value (analysis split) as a red dot."""
    plt = _plt()
    methods = list(per_seed)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(methods), 3.4))
    data = [np.asarray(per_seed[m], float) for m in methods]
    ax.boxplot(data, showmeans=False)
    ax.set_xticks(np.arange(1, len(methods) + 1), [METHOD_LABEL.get(m, m) for m in methods])
    for i, m in enumerate(methods):
        if m in median_model:
            ax.plot(i + 1, median_model[m], "o", color="tab:red", label="median model" if i == 0 else None)
    ax.set_ylabel("Hoyer sparsity")
    ax.set_ylim(0, 1)
    ax.legend(loc="lower right")
    ax.set_title("Sparsity of the latent space")
    return _save(fig, path, dpi)


def plot_recon_images(originals, recons: Mapping[str, np.ndarray], path, dpi: int = 110):
    """Fig. sim_recon (a): first row the observed images, then one row per method."""
    plt = _plt()
    n = originals.shape[0]
    rows = 1 + len(recons)
    fig, axes = plt.subplots(rows, n, figsize=(1.6 * n, 1.7 * rows), squeeze=False)
    for j in range(n):
        axes[0, j].imshow(originals[j])
        for i, (m, r) in enumerate(recons.items()):
            axes[i + 1, j].imshow(r[j])
    axes[0, 0].set_ylabel("observed")
    for i, m in enumerate(recons):
        axes[i + 1, 0].set_ylabel(METHOD_LABEL.get(m, m))
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(fig, path, dpi)


def plot_recon_vectors(vec, recons: Mapping[str, np.ndarray], path, dpi: int = 110, names: Sequence[str] | None = None):
    """Fig. sim_recon (b): per sample, the observed vector and each method's reconstruction."""
    plt = _plt()
    n, d = vec.shape
    names = list(names) if names else [f"x{j}" for j in range(d)]
    fig, axes = plt.subplots(1, n, figsize=(2.4 * n, 2.8), squeeze=False, sharey=True)
    width = 0.8 / (1 + len(recons))
    for j in range(n):
        ax = axes[0, j]
        ax.bar(np.arange(d) - 0.4 + width / 2, vec[j], width, label="observed", color="k")
        for i, (m, r) in enumerate(recons.items()):
            ax.bar(np.arange(d) - 0.4 + width * (i + 1.5), r[j], width, label=METHOD_LABEL.get(m, m))
        ax.set_xticks(np.arange(d), names[:d], fontsize=7)
        ax.set_title(f"sample {j + 1}", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path, dpi)


def plot_learning(run_dirs: Mapping[str, Path], path, dpi: int = 110):
    """Fig. sim_learn via :func:`mqvae_jax.vae.train.plot_learning_curves` (median and 25-75 %
    band over seeds of the validation reconstruction errors)."""

    return plot_learning_curves([run_dirs[m] for m in run_dirs], path, metrics=("img_mse", "vec_mse"),
                                labels=[METHOD_LABEL.get(m, m) for m in run_dirs])


def plot_world_nll(nll: Mapping[str, Mapping[str, np.ndarray]], path, dpi: int = 110):
    """Fig. sim_world: test-set NLL of dynamics and reward, one box per method x masking."""
    plt = _plt()
    names = list(nll)
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 1.5 * len(names), 3.6), squeeze=False)
    for ax, key, title in zip(axes[0], ("dyn", "rew"), ("Dynamics", "Reward")):
        ax.boxplot([np.asarray(nll[n][key]) for n in names], showfliers=True)
        ax.set_xticks(np.arange(1, len(names) + 1), [combo_label(n) for n in names], rotation=30, ha="right",
                      fontsize=8)
        ax.set_title(f"{title}: test NLL")
        ax.set_ylabel("negative log-likelihood [nats]")
    return _save(fig, path, dpi)


def plot_predictions_images(preds: Mapping[str, Mapping[str, np.ndarray]], path, dpi: int = 110, sample: int = 0):
    """Fig. exp_pred (a): for one test window, true frames ``x_t .. x_{t+H}`` and each
    combo's decoded open-loop predictions."""
    plt = _plt()
    names = [n for n in preds if preds[n].get("pred_img") is not None and len(preds[n]["pred_img"]) > sample]
    if not names:
        raise ValueError("preds: no combo holds open-loop predictions")
    true = preds[names[0]]["pred_true_img"][sample]
    T = true.shape[0]
    rows = 1 + len(names)
    fig, axes = plt.subplots(rows, T, figsize=(1.5 * T, 1.6 * rows), squeeze=False)
    for t in range(T):
        axes[0, t].imshow(true[t])
        axes[0, t].set_title(f"t+{t}", fontsize=8)
        for i, n in enumerate(names):
            axes[i + 1, t].imshow(preds[n]["pred_img"][sample][t])
    axes[0, 0].set_ylabel("true", fontsize=8)
    for i, n in enumerate(names):
        axes[i + 1, 0].set_ylabel(combo_label(n), fontsize=7)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(fig, path, dpi)


def plot_predictions_vectors(preds: Mapping[str, Mapping[str, np.ndarray]], path, dpi: int = 110, sample: int = 0,
                             names_vec: Sequence[str] | None = None):
    """Fig. exp_pred (b): the vector observation over the horizon, true vs predicted."""
    plt = _plt()
    names = [n for n in preds if preds[n].get("pred_vec") is not None and len(preds[n]["pred_vec"]) > sample]
    if not names:
        raise ValueError("preds: no combo holds open-loop predictions")
    true = preds[names[0]]["pred_true_vec"][sample]
    T, d = true.shape
    labels = list(names_vec) if names_vec else [f"x{j}" for j in range(d)]
    fig, axes = plt.subplots(1, d, figsize=(2.8 * d, 2.8), squeeze=False)
    for j in range(d):
        ax = axes[0, j]
        ax.plot(np.arange(T), true[:, j], "k-o", label="true", ms=3)
        for n in names:
            ax.plot(np.arange(T), preds[n]["pred_vec"][sample][:, j], "--o", ms=3, label=combo_label(n))
        ax.set_title(labels[j] if j < len(labels) else f"x{j}", fontsize=9)
        ax.set_xlabel("steps ahead")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path, dpi)


def plot_reward_pred(rewards: Mapping[str, tuple], path, dpi: int = 110):
    """Fig. exp_reward: one-step predicted vs true reward on the test split, per combo."""
    plt = _plt()
    names = list(rewards)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.2), squeeze=False)
    for ax, n in zip(axes[0], names):
        true, pred = (np.asarray(v) for v in rewards[n])
        ax.scatter(true, pred, s=6, alpha=0.6)
        lo, hi = float(min(true.min(), pred.min())), float(max(true.max(), pred.max()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=1)
        ax.set_xlabel("true reward")
        ax.set_ylabel("predicted reward")
        rmse = float(np.sqrt(np.mean((true - pred) ** 2)))
        ax.set_title(f"{combo_label(n)}\nRMSE {rmse:.3g}", fontsize=9)
    return _save(fig, path, dpi)


def plot_ctrl(episodes: Mapping[str, Sequence[Mapping]], path, dpi: int = 110, max_steps: int | None = None):
    """Fig. sim_ctrl: per combo, CEM iterations per step (all steps pooled) and steps per
    episode, as boxes."""
    plt = _plt()
    names = list(episodes)
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 1.6 * len(names), 3.6), squeeze=False)
    iters = [np.concatenate([np.asarray(r.get("iterations") or [r["mean_iterations"]], float)
                             for r in episodes[n]]) for n in names]
    steps = [np.asarray([r["steps"] for r in episodes[n]], float) for n in names]
    for ax, data, title in ((axes[0, 0], iters, "#Iteration (per step)"), (axes[0, 1], steps, "#Step (per episode)")):
        ax.boxplot(data)
        ax.set_xticks(np.arange(1, len(names) + 1), [combo_label(n) for n in names], rotation=30, ha="right",
                      fontsize=8)
        ax.set_title(title)
    if max_steps:
        axes[0, 1].axhline(max_steps, color="tab:green", ls=":", lw=1, label="episode limit")
        axes[0, 1].legend(fontsize=7)
    return _save(fig, path, dpi)


def plot_result(episodes: Mapping[str, Sequence[Mapping]], heights: Sequence[float], path, dpi: int = 110):
    """Fig. exp_result: rows = target heights, columns = steps to termination, mean reward,
    mean CEM iterations; one box per combo."""
    plt = _plt()
    names = list(episodes)
    fig, axes = plt.subplots(len(heights), 3, figsize=(3.0 + 2.6 * len(names), 2.6 * len(heights)), squeeze=False)
    for i, h in enumerate(heights):
        for j, (key, title) in enumerate((("steps", "#Step"), ("mean_reward", "Reward"),
                                          ("mean_iterations", "#Iteration"))):
            ax = axes[i, j]
            data = [np.asarray([r[key] for r in episodes[n] if abs(float(r["target_z"]) - h) < 1e-6
                                and r.get(key) is not None], float) for n in names]
            ax.boxplot(data)
            for k, (n, d) in enumerate(zip(names, data)):
                ax.plot(np.full(len(d), k + 1.0), d, "o", ms=3, alpha=0.6)
            ax.set_xticks(np.arange(1, len(names) + 1), [combo_label(n) for n in names], fontsize=8)
            ax.set_title(f"{title} for {h:.1f} m", fontsize=9)
    return _save(fig, path, dpi)


def plot_learning_curves(run_dirs: Sequence, out_png, metrics: Sequence[str] = ("img_mse", "vec_mse"),
                         labels: Sequence[str] | None = None):
    """Fig. ``sim_learn``: validation reconstruction error vs epoch, median over seeds and
    the 25-75 % band, one line per run (method). Returns the output path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
        ax.set_ylabel(m)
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


def plot_main(argv=None) -> int:
    """``mqvae plot RUN_DIR [RUN_DIR...] --out PNG [--metrics img_mse,vec_mse]``."""
    p = argparse.ArgumentParser(prog="mqvae plot", description="learning curves (Fig. sim_learn) of training runs")
    p.add_argument("runs", nargs="+", help="run folders written by train-vae")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--metrics", default="img_mse,vec_mse", help="comma-separated metric names (metrics.jsonl keys)")
    p.add_argument("--labels", default=None, help="comma-separated legend names, one per run")
    a = p.parse_args(argv)
    labels = a.labels.split(",") if a.labels else None
    if labels is not None and len(labels) != len(a.runs):
        p.error(f"--labels: {len(labels)} names for {len(a.runs)} runs")
    out = plot_learning_curves(a.runs, a.out, tuple(a.metrics.split(",")), labels)
    print(out)
    return 0

