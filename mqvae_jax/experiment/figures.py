"""The report's figures, one function per figure of the paper.

Each takes plain arrays / dicts and an output path, so notebooks can call them on their own
data. The paper's figures: ``learn`` (Fig. 6), ``recon_img`` / ``recon_vec`` (Fig. 7),
``sparse`` (Fig. 8), ``latent`` (Figs. 9, 13), ``world_nll`` (Fig. 11), ``pred_img`` /
``pred_vec`` (Fig. 14), ``reward`` (Fig. 15), ``ctrl`` (Fig. 10) and ``result`` (Fig. 16). The learning curves of training runs (Fig. 6, ``mqvae plot``)
are :mod:`mqvae_jax.experiment.learning_curves`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from mqvae_jax.experiment.learning_curves import (  # noqa: F401 - the `mqvae plot` names: importable from here
    YLABELS, build_plot_parser, plot_learning_curves, plot_main,
)

from mqvae_jax.experiment.schema import METHOD_LABEL  # noqa: F401  (one owner of the labels)
from mqvae_jax.experiment.stats import mean_interval as t_interval
from mqvae_jax.experiment.stats import wilson

MASK_LABEL = {"masked": "w/ mask", "unmasked": "w/o mask"}


def _plt():
    import matplotlib  # matplotlib (~0.4 s with pyplot) loads on the first figure, not with the report's imports

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # the slow part (~0.3 s); after use("Agg"), so no GUI backend is tried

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
    """Figs. 9 and 13: per method, the per-dimension std of the encoder means
    sorted in decreasing order, on one y-scale shared by the methods, with the ``threshold``
    line; the count above it in each title. A last panel overlays every method's spectrum on a
    log scale, so a spectrum that declines smoothly (no clear cut) is told from one that
    collapses past a few dimensions."""
    plt = _plt()
    n = len(stds)
    fig, axes = plt.subplots(1, n + 1, figsize=(4.4 * (n + 1), 3.4), squeeze=False)
    top = max(float(np.max(v)) for v in stds.values()) if stds else 1.0
    for ax, (m, std) in zip(axes[0], stds.items()):
        s = np.sort(np.asarray(std, float))[::-1]
        k = int(np.sum(s > threshold))
        ax.bar(np.arange(1, len(s) + 1), s, color=["tab:blue" if v > threshold else "tab:gray" for v in s])
        ax.axhline(threshold, color="tab:red", ls="--", lw=1, label=f"threshold {threshold}")
        ax.set_ylim(0, 1.05 * max(top, threshold))  # shared: the methods' scales are comparable
        ax.set_title(f"{METHOD_LABEL.get(m, m)}: {k} of {len(s)} dims above {threshold}", fontsize=9)
        ax.set_xlabel("latent dimension (sorted by std)")
        ax.set_ylabel("std of encoder mean")
        ax.legend(loc="upper right", fontsize=7)
    ax = axes[0, n]
    for m, std in stds.items():
        s = np.sort(np.asarray(std, float))[::-1]
        ax.plot(np.arange(1, len(s) + 1), np.maximum(s, 1e-6), "o-", ms=3, label=METHOD_LABEL.get(m, m))
    ax.axhline(threshold, color="tab:red", ls="--", lw=1, label=f"threshold {threshold}")
    ax.set_yscale("log")
    ax.set_xlabel("latent dimension (sorted by std)")
    ax.set_ylabel("std of encoder mean (log)")
    ax.set_title("all methods, log scale", fontsize=9)
    ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path, dpi)


def plot_sparsity(per_seed: Mapping[str, Sequence[float]], median_model: Mapping[str, float], path, dpi: int = 110):
    """Fig. 8: Hoyer sparsity per method, one dot per seed (validation split, from
    training) with their mean, and the median model's value (analysis split) as a red diamond.
    Dots, not boxes: the quick presets train two seeds."""
    plt = _plt()
    methods = list(per_seed)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(methods), 3.4))
    for i, m in enumerate(methods):
        v = np.asarray(per_seed[m], float)
        ax.plot(i + _jitter(len(v)), v, "o", color="tab:blue", alpha=0.6, ms=4, label="seeds" if i == 0 else None)
        if len(v):
            ax.hlines(v.mean(), i - 0.25, i + 0.25, color="k", lw=1.5, label="mean over seeds" if i == 0 else None)
        if m in median_model:
            ax.plot(i, median_model[m], "D", color="tab:red", ms=6, label="median model" if i == 0 else None)
    ax.set_xticks(np.arange(len(methods)), [METHOD_LABEL.get(m, m) for m in methods])
    ax.set_xlim(-0.6, len(methods) - 0.4)
    ax.set_ylabel("Hoyer sparsity (0 dense, 1 one-hot)")
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(f"Sparsity of the latent space ({max((len(v) for v in per_seed.values()), default=0)} seeds)")
    return _save(fig, path, dpi)


def _jitter(n: int, width: float = 0.18) -> np.ndarray:
    """Deterministic horizontal offsets for ``n`` strip-plot dots (no random jitter: figures
    are reproducible)."""
    return np.zeros(n) if n <= 1 else np.linspace(-width, width, n)


def plot_recon_images(originals, recons: Mapping[str, np.ndarray], path, dpi: int = 110):
    """Fig. 7 (a): first row the observed images, then one row per method."""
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
    """Fig. 7 (b): per sample, the observed vector and each method's reconstruction."""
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
    axes[0, 0].set_ylabel("vector observation (units on the axis)")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path, dpi)


def plot_learning(run_dirs: Mapping[str, Path], path, dpi: int = 110):
    """Fig. 6 via :func:`mqvae_jax.experiment.learning_curves.plot_learning_curves`
    (median and 25-75 % band over seeds of the validation reconstruction errors)."""

    return plot_learning_curves([run_dirs[m] for m in run_dirs], path, metrics=("img_mse", "vec_mse"),
                                labels=[METHOD_LABEL.get(m, m) for m in run_dirs])


def plot_world_nll(nll: Mapping[str, Mapping[str, np.ndarray]], path, dpi: int = 110):
    """Fig. 11: test-set NLL of dynamics and reward, one box per method x masking (over
    hundreds of test tuples). The dynamics NLL sums over the state's dimensions, so a masked
    model (fewer dims) and an unmasked one are not on the same footing; the reward NLL is."""
    plt = _plt()
    names = list(nll)
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 1.5 * len(names), 3.6), squeeze=False)
    for ax, key, title in zip(axes[0], ("dyn", "rew"), ("Dynamics", "Reward")):
        ax.boxplot([np.asarray(nll[n][key]) for n in names], showfliers=True)
        ax.set_xticks(np.arange(1, len(names) + 1), [combo_label(n) for n in names], rotation=30, ha="right",
                      fontsize=8)
        ax.set_title(f"{title}: test NLL" + (" (sum over state dims)" if key == "dyn" else ""), fontsize=9)
        ax.set_ylabel("NLL per test tuple [nats]")
    return _save(fig, path, dpi)


def plot_predictions_images(preds: Mapping[str, Mapping[str, np.ndarray]], path, dpi: int = 110, sample: int = 0):
    """Fig. 14 (a): for one test window, true frames ``x_t .. x_{t+H}`` and each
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
    """Fig. 14 (b): the vector observation over the horizon, true vs predicted."""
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
        ax.set_ylabel(labels[j] if j < len(labels) else f"x{j}", fontsize=8)
        ax.set_xlabel("steps ahead")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path, dpi)


def plot_reward_pred(rewards: Mapping[str, tuple], path, dpi: int = 110):
    """Fig. 15: one-step predicted vs true reward on the test split, per combo."""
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


def _mean_ci(ax, x, values, color, label=None):
    """The mean of ``values`` at ``x`` with its t 95 % interval as an error bar (a dot alone
    for a single value)."""
    v = np.asarray(values, float)
    if v.size == 0:
        return
    iv = t_interval(v)
    m, lo, hi = (float(v.mean()), float(v.mean()), float(v.mean())) if iv is None else iv
    ax.errorbar([x], [m], yerr=[[m - lo], [hi - m]], fmt="s", color=color, ms=5, capsize=4, lw=1.5, label=label)


def _rate_ci(ax, x, k, n, color, label=None):
    """A success rate ``k / n`` at ``x`` with its Wilson 95 % interval."""
    if n < 1:
        return
    lo, hi = wilson(k, n)
    p = k / n
    ax.errorbar([x], [p], yerr=[[p - lo], [hi - p]], fmt="o", color=color, ms=6, capsize=4, lw=1.5, label=label)
    ax.annotate(f"{k}/{n}", (x, p), textcoords="offset points", xytext=(6, 4), fontsize=7)


def _flat_note(ax, data, value, what):
    """Say in the panel when every value sits at ``value`` (a limit): flat by construction."""
    allv = np.concatenate([np.asarray(d, float) for d in data]) if data else np.zeros(0)
    if allv.size and np.all(allv == value):
        ax.text(0.5, 0.5, f"every {what} = {value:g}\n(flat by construction)", transform=ax.transAxes,
                ha="center", va="center", fontsize=8, color="tab:red", alpha=0.9)


def plot_ctrl(episodes: Mapping[str, Sequence[Mapping]], path, dpi: int = 110, max_steps: int | None = None,
              max_iterations: int | None = None, calibration_only: bool = False):
    """Fig. 10: per policy, the rate of episodes that survived every step (Wilson 95 %
    interval), the steps survived per episode (one dot per episode, mean and t interval; the
    axis spans 0 .. ``max_steps``) and the CEM iterations per control step (mean of each
    episode, t interval; the axis spans 0 .. ``max_iterations``, the most a step may run).
    ``calibration_only``: the iterations of the episodes marked ``calibration`` only (the
    budgeted ones of ``evaluate.iterations_mode=calibrate``; the others ran a given count)."""
    plt = _plt()
    names = list(episodes)
    colors = [f"C{i}" for i in range(len(names))]
    fig, axes = plt.subplots(1, 3, figsize=(3.0 + 2.4 * len(names) * 1.5, 3.8), squeeze=False)
    ax_s, ax_st, ax_it = axes[0]
    steps = [np.asarray([r["steps"] for r in episodes[n]], float) for n in names]
    iters = [np.asarray([r["mean_iterations"] for r in episodes[n] if r.get("mean_iterations") is not None
                         and (r.get("calibration") or not calibration_only)], float) for n in names]
    for i, n in enumerate(names):
        ok = sum(bool(r.get("success", r.get("survived"))) for r in episodes[n])
        _rate_ci(ax_s, i, ok, len(episodes[n]), colors[i])
        ax_st.plot(i + _jitter(len(steps[i])), steps[i], "o", color=colors[i], alpha=0.5, ms=3)
        _mean_ci(ax_st, i + 0.3, steps[i], "k")
        ax_it.plot(i + _jitter(len(iters[i])), iters[i], "o", color=colors[i], alpha=0.5, ms=3)
        _mean_ci(ax_it, i + 0.3, iters[i], "k")
    ax_s.set_ylim(-0.05, 1.05)
    ax_s.set_ylabel("episodes surviving every step (rate)")
    ax_s.set_title("Survived (Wilson 95 %)", fontsize=9)
    _limit_panel(ax_st, steps, max_steps, "steps survived per episode",
                 "#Step (dots: episodes; square: mean, t 95 %)", "episode limit", "episode")
    _limit_panel(ax_it, iters, max_iterations, "CEM iterations per step (episode mean)",
                 "#Iteration" + (", budgeted calibration episodes" if calibration_only else "")
                 + " (axis: 0 .. the most a step may run)", "max_iterations",
                 "step's iterations (the budget never bound)")
    for ax in axes[0]:
        ax.set_xticks(np.arange(len(names)), [combo_label(n) for n in names], rotation=20, ha="right", fontsize=8)
        ax.set_xlim(-0.6, len(names) - 0.2)
    return _save(fig, path, dpi)


def plot_result(episodes: Mapping[str, Sequence[Mapping]], heights: Sequence[float], path, dpi: int = 110,
                max_steps: int | None = None, max_iterations: int | None = None, success_distance: float | None = None):
    """Fig. 16, per target height (x axis) and policy (colour): the success rate with its
    Wilson 95 % interval; the final tip-target distance of every trial [m]; the steps until
    success or the ``max_steps`` limit of every trial; the mean reward per step of every trial;
    the CEM iterations per step (each trial's mean, and their mean with a t 95 % interval; the
    axis spans 0 .. ``max_iterations``). Dots and intervals, no boxes: a few trials per height."""
    plt = _plt()
    names = list(episodes)
    colors = {n: f"C{i}" for i, n in enumerate(names)}
    width = 0.7 / max(len(names), 1)
    fig, axes = plt.subplots(1, 5, figsize=(4.0 * 5, 3.8), squeeze=False)
    ax_sr, ax_d, ax_st, ax_rw, ax_it = axes[0]

    def trials(n, h):
        return [r for r in episodes[n] if abs(float(r["target_z"]) - h) < 1e-6]

    steps_all, iters_all = [], []
    for j, n in enumerate(names):
        for i, h in enumerate(heights):
            x = i + (j - (len(names) - 1) / 2) * width
            rs = trials(n, h)
            lab = combo_label(n) if i == 0 else None
            _rate_ci(ax_sr, x, sum(bool(r["success"]) for r in rs), len(rs), colors[n], lab)
            for ax, key in ((ax_d, "final_distance"), (ax_st, "steps"), (ax_rw, "mean_reward"), (ax_it, "mean_iterations")):
                v = np.asarray([r[key] for r in rs if r.get(key) is not None], float)
                ax.plot(x + _jitter(len(v), 0.35 * width), v, "o", color=colors[n], alpha=0.6, ms=3, label=lab)
                if key in ("mean_iterations", "steps"):
                    _mean_ci(ax, x, v, "k")
                if key == "steps":
                    steps_all.append(v)
                if key == "mean_iterations":
                    iters_all.append(v)
    ax_sr.set_ylim(-0.05, 1.1)
    ax_sr.set_ylabel("success rate")
    ax_sr.set_title("Success (Wilson 95 %)", fontsize=9)
    ax_d.set_ylim(0, None)
    ax_d.set_ylabel("final tip-target distance [m]")
    ax_d.set_title("Final distance per trial", fontsize=9)
    if success_distance:
        ax_d.axhline(success_distance, color="tab:green", ls=":", lw=1, label=f"{success_distance} m (success at rest)")
    ax_st.set_ylim(0, 1.08 * (max_steps or max((v.max() for v in steps_all if v.size), default=1)))
    ax_st.set_ylabel("steps to success (or the limit)")
    ax_st.set_title("#Step per trial (square: mean, t 95 %)", fontsize=9)
    if max_steps:
        ax_st.axhline(max_steps, color="tab:green", ls=":", lw=1, label="step limit")
        _flat_note(ax_st, steps_all, max_steps, "trial's steps")
    ax_rw.set_ylabel("mean reward per step")
    ax_rw.set_title("Reward per trial: -(distance + 0.3 speed)", fontsize=9)
    ax_it.set_ylim(0, 1.05 * (max_iterations or 1))
    ax_it.set_ylabel("CEM iterations per step (trial mean)")
    ax_it.set_title("#Iteration (axis: 0 .. the most a step may run)", fontsize=9)
    if max_iterations:
        ax_it.axhline(max_iterations, color="tab:green", ls=":", lw=1, label="max_iterations")
        _flat_note(ax_it, iters_all, max_iterations, "step's iterations (the budget never bound)")
    for ax in axes[0]:
        ax.set_xticks(np.arange(len(heights)), [f"{h:.2f}" for h in heights])
        ax.set_xlabel("target height [m]")
        ax.set_xlim(-0.6, len(heights) - 0.4)
    ax_sr.legend(fontsize=7, loc="upper right")
    ax_d.legend(fontsize=7, loc="upper left")
    return _save(fig, path, dpi)


def _limit_panel(ax, data, limit, ylabel: str, title: str, limit_label: str, what: str):
    """A panel whose values run from 0 to ``limit`` (or the data's maximum): axis, labels, the
    limit line, and the note when every value sits at the limit."""
    ax.set_ylim(0, 1.05 * (limit or max((d.max() for d in data if d.size), default=1)))
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    if limit:
        ax.axhline(limit, color="tab:green", ls=":", lw=1, label=limit_label)
        ax.legend(fontsize=7)
        _flat_note(ax, data, limit, what)


def plot_seed_spectra(per_seed: Mapping[str, Sequence[Sequence[float]]], threshold: float, path, dpi: int = 110):
    """Every seed's sorted std spectrum of the encoder means, one panel per method on one shared
    log y-scale, with the threshold line: whether the spectrum separates into used and collapsed
    dims (a knee) in every seed, or declines smoothly."""
    plt = _plt()
    n = len(per_seed)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.4), squeeze=False, sharey=True)
    for ax, (m, spectra) in zip(axes[0], per_seed.items()):
        for s in spectra:
            s = np.maximum(np.sort(np.asarray(s, float))[::-1], 1e-6)
            ax.plot(np.arange(1, len(s) + 1), s, "-", lw=0.8, alpha=0.6, color="tab:blue")
        ax.axhline(threshold, color="tab:red", ls="--", lw=1, label=f"threshold {threshold}")
        ax.set_yscale("log")
        ax.set_xlabel("latent dimension (sorted by std)")
        ax.set_ylabel("std of encoder mean (log)")
        ax.set_title(f"{METHOD_LABEL.get(m, m)}: {len(spectra)} seeds", fontsize=9)
        ax.legend(fontsize=7)
    return _save(fig, path, dpi)


def plot_factor_corr(corr: Mapping[str, Sequence[Sequence[float]]], names: Sequence[str], std: Mapping[str, Sequence[float]],
                     threshold: float, path, dpi: int = 110):
    """|corr| of each latent dim (rows, sorted by std, active dims marked) with each true factor
    (columns), one heat map per method: which dims hold which factor."""
    plt = _plt()
    n = len(corr)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n + 1.0, 6.0), squeeze=False)
    im = None
    for ax, (m, c) in zip(axes[0], corr.items()):
        s = np.asarray(std[m], float)
        order = np.argsort(-s, kind="stable")
        c = np.asarray(c, float)[order]
        im = ax.imshow(np.nan_to_num(c), vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(names)), names, rotation=60, fontsize=7)
        ax.set_yticks(range(len(order)), [f"{d}{'*' if s[d] > threshold else ''}" for d in order], fontsize=6)
        ax.set_ylabel(f"latent dim by std (* std > {threshold})")
        ax.set_title(METHOD_LABEL.get(m, m), fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="|corr(dim, factor)|")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path
