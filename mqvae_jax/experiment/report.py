"""The run report: ``report.md`` and one PNG per table / figure of the paper.

:func:`write_report` reads the artifacts of a run folder (docs/pipeline.md) and writes
``DIR/report/report.md`` and ``DIR/report/figures/*.png``. Every figure function takes plain
arrays / dicts and an output path, so notebooks can call them on their own data. A stage that
has not run is reported as such; the report never invents a number.

Figures (paper labels): ``learn`` (sim_learn), ``recon_img`` / ``recon_vec`` (sim_recon),
``sparse`` (sim_sparse), ``latent`` (sim_latent / exp_latent), ``world_nll`` (sim_world),
``pred_img`` / ``pred_vec`` (exp_pred), ``reward`` (exp_reward), ``ctrl`` (sim_ctrl) and
``result`` (exp_result). Table size is a markdown table.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

METHOD_LABEL = {"vae": "VAE", "beta_vae": "β-VAE", "qvae": "q-VAE"}
MASK_LABEL = {"masked": "w/ mask", "unmasked": "w/o mask"}

#: The paper's numbers set beside this run's (quoted from the text / tables; None = not given).
PAPER = {
    "highway": {
        "latent_dim": 50,
        "active_dims": {"qvae": 8, "beta_vae": "~25 (about half of 50 'important')"},
        "size": {"dynamics": (5810, 1526), "reward": (3752, 1232), "total": (9562, 2758)},
        "io": {"dynamics": (302, 92), "reward": (155, 71), "total": (457, 163)},
        "iterations": "≈4 CEM iterations per step, stable, with masking (10 Hz, 0.1 s)",
        "success": "masked q-VAE: most steps survived (of 200); masked β-VAE: worse than unmasked",
        "episodes": 300,
        "budget_s": 0.1,
    },
    "stretch-reach": {
        "latent_dim": 30,
        "active_dims": {"qvae": 6, "beta_vae": "no clear cut"},
        "iterations": "q-VAE (masked) more than double β-VAE's (unmasked) at every height",
        "success": "β-VAE failed all trials at 0.4 m; q-VAE succeeded in most; q-VAE reached ≈20% sooner",
        "trials": 5,
        "budget_s": 0.56,
    },
}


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


# --------------------------------------------------------------------------- figures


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
    from mqvae_jax.vae.train import plot_learning_curves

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


# --------------------------------------------------------------------------- report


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


def write_report(root, out_dir, cfg, progress: bool = True) -> dict:
    """Write ``out_dir/report.md`` and ``out_dir/figures/*.png`` from the run in ``root``.

    Returns ``{"figures": [...], "missing": [...], "summary": {...}}``.
    """
    from mqvae_jax.experiment.config import diff_from, make_config
    from mqvae_jax.experiment.layout import read_stage, world_name

    root, out_dir = Path(root), Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    dpi = cfg.report.dpi
    task = cfg.task
    paper = PAPER[task]
    figures, missing = [], []
    summary: dict = {}
    md: list[str] = []
    stages = {s: read_stage(root, s) for s in ("collect", "train-vae", "analyze", "train-world", "evaluate")}
    vec_names = ["y", "z", "v_y", "v_z"] if task == "stretch-reach" else ["v_x", "v_y"]

    def fig(name, fn, *args, **kw):
        try:
            p = fn(*args, path=fig_dir / f"{name}.png", dpi=dpi, **kw)
        except Exception as e:  # a figure that cannot be drawn is reported, not fatal
            missing.append(f"{name}: {type(e).__name__}: {e}")
            return None
        figures.append(Path(p).name)
        return f"figures/{Path(p).name}"

    # ---- header
    md.append(f"# mqvae-jax run report: {task}, preset `{cfg.preset}`\n")
    md.append(f"**{cfg.label}**\n" if cfg.label else "")
    env = next((s["environment"] for s in stages.values() if s), None)
    if env:
        md.append(f"Machine: {env['node']} ({env['machine']}, {env['cpus']} CPUs), JAX {env['jax']} backend "
                  f"`{env['backend']}` ({', '.join(env['devices'])}), Python {env['python']}.\n")
    cmd = next((s.get("command") for s in stages.values() if s and s.get("command")), None)
    if cmd:
        md.append(f"Command: `{cmd}`\n")
    md.append(f"Generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')}.\n")
    rows = []
    for s, rec in stages.items():
        rows.append([s, "done" if rec else "not run", _fmt(rec["wall_s"], 4) + " s" if rec else "–",
                     rec["config_hash"] if rec else "–"])
    md.append("## Stages\n\n" + _table(["stage", "status", "wall time", "config hash"], rows) + "\n")

    diffs = [d for d in diff_from(cfg, make_config(task, "paper")) if d[0] not in ("preset", "label")]
    if diffs:
        md.append("## Settings that differ from the paper preset\n\n"
                  "This run is **not** at the paper's scale or settings in these values:\n\n"
                  + _table(["key", "this run", "paper preset"], [[k, json.dumps(a), json.dumps(b)] for k, a, b in diffs])
                  + "\n")
    else:
        md.append("All settings are the paper preset's (docs/pipeline.md lists where the paper is silent and "
                  "what the preset chose).\n")

    # ---- dataset
    if stages["collect"]:
        sizes = stages["collect"]["summary"].get("sizes") or {}
        md.append("## Dataset\n\n" + _table(["split", "tuples"], [[k, v] for k, v in sizes.items()]) + "\n")
        summary["dataset"] = sizes
        if cfg.task == "stretch-reach":
            p_explore = cfg.collect.explore_prob
            md.append("Collector: the paper's feedback controller + N(0, 0.025²) action noise"
                      + (f", and in {p_explore:.0%} of the steps a uniform random action instead (`collect.explore_prob`, "
                         "ours: without it the world model never sees the actions CEM tries; docs/stretch_reach.md)."
                         if p_explore > 0 else " (the paper's collector, `collect.explore_prob = 0`).") + "\n")

    # ---- VAEs: learning curves, reconstructions, sparsity, latent std
    methods = list(cfg.train.methods)
    analyses = {m: _read(root / "analyze" / m / "analysis.json") for m in methods}
    analyses = {m: a for m, a in analyses.items() if a}
    if stages["train-vae"]:
        md.append("## Latent space\n")
        run_dirs = {m: root / "train-vae" / m for m in methods if (root / "train-vae" / m / "metrics.jsonl").exists()}
        p = fig("learn", plot_learning, run_dirs)
        if p:
            md.append(f"Fig. sim_learn — validation reconstruction error during training (median and 25–75 % band "
                      f"over {cfg.train.num_seeds} seeds):\n\n![learning curves]({p})\n")
        tr = {m: _read(root / "train-vae" / m / "summary.json") for m in methods}
        rows = []
        for m in methods:
            t = tr.get(m) or {}
            a = analyses.get(m) or {}
            rows.append([METHOD_LABEL[m], len(t.get("seeds", [])), len(t.get("diverged", [])), str(t.get("median_seed")),
                         a.get("recon_mse_img"), a.get("recon_mse_vec")])
        md.append(_table(["method", "seeds", "diverged", "median seed", "test MSE image", "test MSE vector"], rows) + "\n")
    if analyses:
        recon = {}
        for m in analyses:
            with np.load(root / "analyze" / m / "recon.npz") as f:
                recon[m] = {k: f[k] for k in f.files}
        first = next(iter(recon.values()))
        p = fig("recon_img", plot_recon_images, first["img"], {m: r["recon_img"] for m, r in recon.items()})
        q = fig("recon_vec", plot_recon_vectors, first["vec"], {m: r["recon_vec"] for m, r in recon.items()},
                names=vec_names)
        if p:
            md.append(f"Fig. sim_recon — {first['img'].shape[0]} test observations and their reconstructions "
                      f"(at z = E[z|x]):\n\n![reconstructed images]({p})\n")
        if q:
            md.append(f"![reconstructed vectors]({q})\n")

        per_seed = {}
        for m in analyses:
            t = _read(root / "train-vae" / m / "summary.json") or {}
            per_seed[m] = [v["hoyer"] for v in (t.get("final_val") or {}).values() if "hoyer" in v]
        split = cfg.analyze.split
        p = fig("sparse", plot_sparsity, per_seed, {m: a["hoyer"][split] for m, a in analyses.items()})
        if p:
            md.append(f"Fig. sim_sparse — Hoyer sparsity (boxes: every seed on the validation split; dot: the median "
                      f"model on the {split} split):\n\n![sparsity]({p})\n")
        p = fig("latent", plot_latent_std, {m: a["std"] for m, a in analyses.items()}, cfg.analyze.threshold)
        label = "sim_latent" if task == "highway" else "exp_latent"
        if p:
            md.append(f"Fig. {label} — sorted per-dimension std of the encoder means ({split} split), threshold "
                      f"{cfg.analyze.threshold}:\n\n![latent std]({p})\n")
        rows = [[METHOD_LABEL[m], a["latent_dim"], a["n_active"], a["hoyer"][split],
                 f"{paper['active_dims'].get(m, '–')} of {paper['latent_dim']}"] for m, a in analyses.items()]
        md.append(_table(["method", "latent dim", f"active dims (std > {cfg.analyze.threshold})", "Hoyer",
                          "paper: active dims"], rows) + "\n")
        summary["active_dims"] = {m: a["n_active"] for m, a in analyses.items()}
        summary["hoyer"] = {m: a["hoyer"][split] for m, a in analyses.items()}

    # ---- world models
    worlds = {}
    for m in methods:
        for k in cfg.world.maskings:
            s = _read(root / "train-world" / world_name(m, k) / "summary.json")
            if s:
                worlds[world_name(m, k)] = s
    if worlds:
        md.append("## World models\n")
        rows = []
        for n, s in worlds.items():
            rows.append([combo_label(n), s["state_dim"], s["io"]["dynamics"]["io"], s["io"]["reward"]["io"],
                         s["params"]["dynamics"], s["params"]["reward"], s["params"]["total"]])
        md.append("Table size — world-model size (inputs+outputs summed over all layers, and parameters):\n\n"
                  + _table(["model", "state dim", "dyn I/O", "rew I/O", "dyn params", "rew params", "total params"], rows)
                  + "\n")
        skipped = {n: v["skipped"] for n, v in ((stages["train-world"] or {}).get("summary") or {}).items()
                   if isinstance(v, dict) and "skipped" in v}
        if skipped:
            md.append("Not trained: " + "; ".join(f"{combo_label(n)} ({why})" for n, why in skipped.items()) + ".\n")
        if task == "highway":
            sz = paper["size"]
            md.append(f"Paper (highway, q-VAE, 50 → 8 dims): dynamics {sz['dynamics'][0]:,} → {sz['dynamics'][1]:,} "
                      f"params, reward {sz['reward'][0]:,} → {sz['reward'][1]:,}, total {sz['total'][0]:,} → "
                      f"{sz['total'][1]:,}.\n")
        summary["world_params"] = {n: s["params"] for n, s in worlds.items()}
        nll, preds, rews = {}, {}, {}
        for n in worlds:
            with np.load(root / "train-world" / n / "test_eval.npz") as f:
                d = {k: f[k] for k in f.files}
            nll[n] = {"dyn": d["nll_dyn"], "rew": d["nll_rew"]}
            rews[n] = (d["reward_true"], d["reward_pred"])
            if "pred_img" in d:
                preds[n] = d
        p = fig("world_nll", plot_world_nll, nll)
        if p:
            md.append(f"Fig. sim_world — test-split negative log-likelihood:\n\n![world-model NLL]({p})\n")
        rows = [[combo_label(n), s["test_nll_dyn_mean"], s["test_nll_dyn_max"], s["test_nll_rew_mean"],
                 s["test_nll_rew_max"]] for n, s in worlds.items()]
        md.append(_table(["model", "dyn NLL mean", "dyn NLL max", "rew NLL mean", "rew NLL max"], rows) + "\n")
        if preds:
            p = fig("pred_img", plot_predictions_images, preds)
            q = fig("pred_vec", plot_predictions_vectors, preds, names_vec=vec_names)
            if p:
                md.append(f"Fig. exp_pred — open-loop predictions H = {cfg.world.horizon} steps ahead from a test "
                          f"window under the recorded actions, decoded by the VAE:\n\n![predicted images]({p})\n")
            if q:
                md.append(f"![predicted vectors]({q})\n")
        else:
            missing.append("pred_img / pred_vec: no test window of H consecutive steps")
        p = fig("reward", plot_reward_pred, rews)
        if p:
            md.append(f"Fig. exp_reward — one-step reward prediction on the test split:\n\n![reward prediction]({p})\n")

    # ---- control
    ev = _read(root / "evaluate" / "summary.json")
    if ev:
        md.append("## Control\n")
        md.append(f"Real-time CEM: K = {cfg.evaluate.num_candidates:,}, H = {cfg.evaluate.horizon}, at most "
                  f"{cfg.evaluate.max_iterations} iterations, budget {ev['budget_s']} s per step "
                  f"(paper {paper['budget_s']} s). Planning mode: **{ev['mode']}**"
                  + (" — planning on the host CPU even if an accelerator is present, as in the paper."
                     if cfg.evaluate.cpu_constrained else
                     " — planning on this machine's CPU, as in the paper." if ev.get("backend") == "cpu" else
                     " — an accelerator may finish every iteration within the budget, unlike the paper's CPU; "
                     "`--set evaluate.cpu_constrained=true` plans on the host CPU.") + "\n")
        episodes = {}
        for n, s in ev["combos"].items():
            rec = _read(root / "evaluate" / n / "episodes.json")
            if rec:
                episodes[n] = rec["records"]
        if task == "stretch-reach":
            p = fig("result", plot_result, episodes, list(cfg.evaluate.target_heights))
            if p:
                md.append(f"Fig. exp_result — {cfg.evaluate.trials} trial(s) per target height (paper: 5); steps until "
                          f"success or the {cfg.evaluate.max_steps}-step limit, mean reward, mean CEM iterations:\n\n"
                          f"![control results]({p})\n")
            rows = []
            for n, s in ev["combos"].items():
                for h, hs in (s.get("per_height") or {}).items():
                    rows.append([combo_label(n), h, hs["episodes"], hs.get("success_rate"), hs.get("mean_steps"),
                                 hs.get("mean_reward"), hs.get("mean_iterations")])
            md.append(_table(["policy", "target [m]", "trials", "success rate", "mean steps", "mean reward",
                              "mean iterations"], rows) + "\n")
        else:
            p = fig("ctrl", plot_ctrl, episodes, max_steps=cfg.evaluate.max_steps)
            if p:
                md.append(f"Fig. sim_ctrl — {cfg.evaluate.episodes} episode(s) per policy (paper: 300), at most "
                          f"{cfg.evaluate.max_steps} steps:\n\n![control]({p})\n")
        its = [s.get("mean_iterations") for s in ev["combos"].values() if s.get("mean_iterations") is not None]
        if its and min(its) >= 0.95 * cfg.evaluate.max_iterations:
            md.append(f"Every policy ran (nearly) all {cfg.evaluate.max_iterations} CEM iterations within the "
                      f"{ev['budget_s']} s budget on this machine, so the budget did not bind and the iteration "
                      f"counts cannot show what masking saves. The paper's controller was slower; a smaller "
                      f"`--set evaluate.budget_s=...` emulates a slower one.\n")
        def per_seed(s, key):  # "a / b / c" over world-model seeds
            vals = [p.get(key) for p in s.get("per_world_seed") or []]
            return " / ".join(_fmt(v) for v in vals) if len(vals) > 1 else "–"

        rows = [[combo_label(n), s.get("world_seeds", 1), s.get("episodes"), s.get("success_rate"),
                 per_seed(s, "success_rate"), s.get("mean_steps"), s.get("mean_total_reward"), s.get("mean_iterations")]
                for n, s in ev["combos"].items() if "episodes" in s]
        md.append(_table(["policy", "world-model seeds", "episodes", "success rate", "success rate per world-model seed",
                          "mean steps", "mean total reward", "mean CEM iterations"], rows) + "\n")
        if any((s.get("world_seeds") or 1) > 1 for s in ev["combos"].values()):
            md.append("Every policy ran with each of its world-model seeds (`world.num_seeds`) on the same "
                      "targets; the success rate pools their episodes, the column beside it shows each seed's. "
                      "A difference between policies smaller than the spread between one policy's world-model "
                      "seeds does not rank them.\n")
        summary["control"] = {n: {**{k: s.get(k) for k in ("success_rate", "mean_steps", "mean_iterations",
                                                             "mean_total_reward", "world_seeds")},
                                  "success_rate_per_world_seed": [p.get("success_rate")
                                                                  for p in s.get("per_world_seed") or []]}
                              for n, s in ev["combos"].items()}
        summary["control_mode"] = ev["mode"]

    # ---- side by side with the paper
    md.append("## This run beside the paper\n")
    rows = []
    ad = summary.get("active_dims", {})
    zdim = cfg.train.latent_dim
    rows.append([f"active dims, q-VAE (this run of {zdim}, paper of {paper['latent_dim']})", _fmt(ad.get("qvae")),
                 str(paper["active_dims"]["qvae"])])
    rows.append([f"active dims, β-VAE (this run of {zdim}, paper of {paper['latent_dim']})", _fmt(ad.get("beta_vae")),
                 str(paper["active_dims"]["beta_vae"])])
    if task == "highway":
        wp = summary.get("world_params", {})
        for k in ("dynamics", "reward", "total"):
            ours = (wp.get("qvae_unmasked", {}).get(k), wp.get("qvae_masked", {}).get(k))
            rows.append([f"q-VAE world model {k} params, w/o → w/ mask", f"{_fmt(ours[0])} → {_fmt(ours[1])}",
                         f"{paper['size'][k][0]:,} → {paper['size'][k][1]:,}"])
    ctrl = summary.get("control", {})
    it = "; ".join(f"{combo_label(n)} {_fmt(c.get('mean_iterations'))}" for n, c in ctrl.items()) or "–"
    rows.append(["mean CEM iterations per step", it, paper["iterations"]])
    sr = "; ".join(f"{combo_label(n)} {_fmt(c.get('success_rate'))}" for n, c in ctrl.items()) or "–"
    rows.append(["success rate" if task == "stretch-reach" else "survived all steps (rate)", sr, paper["success"]])
    if task == "stretch-reach" and ev:
        rows.append(["mean steps of successful trials", "; ".join(
            f"{combo_label(n)} {_fmt(s.get('mean_steps_success'))}" for n, s in ev["combos"].items() if "episodes" in s),
            "q-VAE ≈20% fewer than β-VAE"])
        rows.append(["success at 0.4 m", "; ".join(
            f"{combo_label(n)} {_fmt(((s.get('per_height') or {}).get('0.40') or {}).get('success_rate'))}"
            for n, s in ev["combos"].items() if "episodes" in s), "β-VAE 0/5, q-VAE most of 5"])
    md.append(_table(["quantity", "this run", "paper"], rows) + "\n")

    if missing:
        md.append("## Not produced\n\n" + "\n".join(f"- {m}" for m in missing) + "\n")
    text = "\n".join(x for x in md if x)
    (out_dir / "report.md").write_text(text)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
    return {"figures": figures, "missing": missing, "summary": summary}
