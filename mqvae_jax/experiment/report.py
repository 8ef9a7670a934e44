"""The run report: ``report.md`` and one PNG per table / figure of the paper.

:func:`write_report` reads the artifacts of a run folder (docs/pipeline.md) and writes
``DIR/report/report.md`` and ``DIR/report/figures/*.png`` (the figures are drawn by
:mod:`mqvae_jax.experiment.figures`). A stage that has not run is reported as such; the
report never invents a number. Table size is a markdown table.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mqvae_jax.experiment.figures import (
    METHOD_LABEL, combo_label, plot_ctrl, plot_latent_std, plot_learning, plot_predictions_images,
    plot_predictions_vectors, plot_recon_images, plot_recon_vectors, plot_result, plot_reward_pred, plot_sparsity,
    plot_world_nll,
)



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
    from mqvae_jax.experiment.config import diff_from
    from mqvae_jax.experiment.presets import PAPER, make_config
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
                  f"(paper {paper['budget_s']} s)"
                  + (f", scaled by {ev['budget_scale']} to {ev['planner_budget_s']:.4g} s of planning per step "
                     f"(a controller {1 / ev['budget_scale']:.3g}x slower than this machine)"
                     if ev.get("budget_scale", 1.0) != 1.0 else "")
                  + f". Planning mode: **{ev['mode']}**"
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
        it_rows = [[combo_label(n), s["iterations_per_step"]["mean"], s["iterations_per_step"]["min"],
                    s["iterations_per_step"]["max"], s["iterations_per_step"]["steps"]]
                   for n, s in ev["combos"].items() if s.get("iterations_per_step")]
        if it_rows:
            md.append(f"CEM iterations per control step (planner budget {ev.get('planner_budget_s', ev['budget_s']):.4g} s):"
                      "\n\n" + _table(["policy", "mean", "min", "max", "steps"], it_rows) + "\n")
        its = [s.get("mean_iterations") for s in ev["combos"].values() if s.get("mean_iterations") is not None]
        if its and min(its) >= 0.95 * cfg.evaluate.max_iterations:
            md.append(f"Every policy ran (nearly) all {cfg.evaluate.max_iterations} CEM iterations within the "
                      f"{ev['budget_s']} s budget on this machine, so the budget did not bind and the iteration "
                      f"counts cannot show what masking saves. The paper's controller was slower; "
                      f"`--set evaluate.budget_scale=...` (below 1) emulates a slower one.\n")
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
