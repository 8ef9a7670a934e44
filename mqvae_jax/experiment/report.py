"""The run report: ``report.md`` and one PNG per table / figure of the paper.

:func:`write_report` reads the artifacts of a run folder (docs/pipeline.md) once
(:func:`load_run`) and writes ``DIR/report/report.md`` and ``DIR/report/figures/*.png`` (drawn
by :mod:`mqvae_jax.experiment.figures`), one function per section. The report opens with the
Claims table (:func:`claims`, verdicts computed in :mod:`mqvae_jax.experiment.claims`). A stage
that has not run is reported as such; the report never invents a number.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment.report_claims import claims  # noqa: F401  (the Claims table rows)
from mqvae_jax.experiment.report_control import (  # noqa: F401  (the control part)
    _budget_words, _iteration_table, _mode_words, control_section,
)
from mqvae_jax.experiment.report_data import Figures, Run, _fmt, _paper, _read, _table, load_run  # noqa: F401
from mqvae_jax.experiment.config import diff_from
from mqvae_jax.experiment.presets import make_config
from mqvae_jax.experiment.records import command_line
from mqvae_jax.experiment.schema import METHODS, task_of, task_stages
from mqvae_jax.experiment.report_realization import realization_section
from mqvae_jax.experiment.figures import (
    METHOD_LABEL, combo_label, plot_latent_std, plot_learning, plot_predictions_images, plot_predictions_vectors,
    plot_recon_images, plot_recon_vectors, plot_reward_pred, plot_sparsity, plot_world_nll,
)



def write_report(root, out_dir, cfg, progress: bool = True) -> dict:
    """Write ``out_dir/report.md`` and ``out_dir/figures/*.png`` from the run in ``root``.

    Returns ``{"figures": [...], "missing": [...], "summary": {...}}``.
    """
    out_dir = Path(out_dir)
    run = load_run(root, cfg)
    figs = Figures(out_dir, cfg.report.dpi)
    summary: dict = {}
    rows = claims(run)
    summary["claims"] = [dataclasses.asdict(c) for c in rows]
    md = [header(run), claims_section(rows), stages_section(run), settings_section(run), dataset_section(run, summary),
          latent_section(run, figs, summary), realization_section(run, figs), world_section(run, figs, summary), control_section(run, figs, summary),
          paper_section(run, summary)]
    if figs.missing:
        md.append("## Not produced\n\n" + "\n".join(f"- {m}" for m in figs.missing) + "\n")
    text = "\n".join(x for x in md if x)
    (out_dir / "report.md").write_text(text)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
    return {"figures": figs.drawn, "missing": figs.missing, "summary": summary}


def claims_section(rows: Sequence[CL.Claim]) -> str:
    body = _table(["claim", "paper", "this run", "95 % interval", "verdict", "how"],
                  [[c.claim, c.paper, c.ours, c.interval, f"**{c.verdict}**", c.why] for c in rows])
    return ("## Claims\n\nEach of the paper's claims, this run's number and the verdict its interval gives "
            "(holds / does not hold / inconclusive / not measured at this scale; `mqvae_jax/experiment/claims.py`). The VAE seed is "
            f"the unit of replication: a claim gets a verdict only with >= {CL.MIN_VAE_SEEDS} VAE seeds per method "
            f"(and, in the closed loop, >= {CL.MIN_WORLD_MODELS} world models on each, `evaluate.vae_seeds`, "
            "`world.num_seeds`); otherwise the row says what is missing.\n\n" + body + "\n")


# --------------------------------------------------------------------------- sections


def header(run: Run) -> str:
    cfg = run.cfg
    md = [f"# mqvae-jax run report: {cfg.task}, preset `{cfg.preset}`\n"]
    if cfg.label:
        md.append(f"**{cfg.label}**\n")
    if run.ev:
        md.append(f"Evaluation: CEM iterations per step **{_mode_words(run.ev)}**.\n")
    return "\n".join(md)


def stages_section(run: Run) -> str:
    md = []
    machines: dict[str, list[str]] = {}  # machine -> the stages that ran on it (a run may span several)
    for name, rec in run.stages.items():
        if rec and rec.get("environment"):
            env = rec["environment"]
            machines.setdefault(f"{env['node']} ({env['machine']}, {env['cpus']} CPUs), JAX {env['jax']} backend "
                                f"`{env['backend']}` ({', '.join(env['devices'])}), Python {env['python']}", []).append(name)
    if len(machines) == 1:
        md.append(f"Machine: {next(iter(machines))}.\n")
    elif machines:
        md.append("Machines:\n\n" + "\n".join(f"- {', '.join(st)}: {m}" for m, st in machines.items()) + "\n")
    cmds: dict[str, list[str]] = {}  # command -> the stages it ran (a stage rerun alone has its own)
    for name, rec in run.stages.items():
        if rec and rec.get("command"):
            # records written before command_line() existed hold the program's path
            cmds.setdefault(command_line(rec["command"].split(" ")), []).append(name)
    if len(cmds) == 1:
        md.append(f"Command: `{next(iter(cmds))}`\n")
    elif cmds:
        md.append("Commands:\n\n" + "\n".join(f"- {', '.join(st)}: `{c}`" for c, st in cmds.items()) + "\n")
    md.append(f"Generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')}.\n")
    own = task_stages(run.cfg) if hasattr(run, "cfg") else tuple(run.stages)
    rows = [[s, "done" if rec else "not run", _fmt(rec["wall_s"], 4) + " s" if rec else "–",
             rec["config_hash"] if rec else "–"] for s, rec in run.stages.items() if s in own]
    md.append("## Stages\n\n" + _table(["stage", "status", "wall time", "config hash"], rows) + "\n")
    return "\n".join(md)


def unused_keys(cfg) -> set[str]:
    """Config keys this run's settings never read (left out of the settings table); a task's
    sections hold only its own keys."""
    out = {f"methods.{m}" for m in METHODS if m not in cfg.train.methods}
    if not task_of(cfg.task).control:
        return out | {"world", "evaluate"}  # no closed loop: nothing reads them
    e = cfg.evaluate
    if e.iterations_mode != "fixed":
        out.add("evaluate.fixed_iterations")
    if e.iterations_mode != "replay":
        out.add("evaluate.replay_from")
    if e.iterations_mode not in ("budget", "calibrate"):
        out.add("evaluate.budget_s")
    if e.iterations_mode != "calibrate":
        out.add("evaluate.calibration_episodes")
    if e.parallel_episodes == 1:
        out.add("evaluate.env_workers")
    return out


def settings_section(run: Run) -> str:
    cfg = run.cfg
    skip = unused_keys(cfg)
    # paper-exact runs are compared with their own preset; the paper preset's changes are named
    base = "paper-exact" if cfg.preset == "paper-exact" else "paper"
    head = ""
    if base == "paper-exact":
        dev = [f"`{k}` = {json.dumps(a)} (paper preset: {json.dumps(b)})"
               for k, a, b in diff_from(make_config(cfg.task, base), make_config(cfg.task, "paper"))
               if k not in ("preset", "label")]
        head = ("The paper's own settings (`--preset paper-exact`): the paper preset's changes to what the paper "
                "specifies are undone" + (": " + "; ".join(dev) if dev else " (none on this task)") + ".\n\n")
    diffs = [d for d in diff_from(cfg, make_config(cfg.task, base)) if d[0] not in ("preset", "label")
             and not any(d[0] == k or d[0].startswith(k + ".") for k in skip)]
    if not diffs:
        return head + (f"All settings are the {base} preset's (docs/pipeline.md lists where the paper is silent and "
                       "what the preset chose).\n")
    return (head + f"## Settings that differ from the {base} preset\n\n"
            "This run is **not** at the paper's scale or settings in these values (keys the task does not "
            "read are left out):\n\n"
            + _table(["key", "this run", f"{base} preset"], [[k, json.dumps(a), json.dumps(b)] for k, a, b in diffs])
            + "\n")


def dataset_section(run: Run, summary: dict) -> str:
    rec = run.stages["collect"]
    if not rec:
        return ""
    sizes = rec["summary"].get("sizes") or {}
    summary["dataset"] = sizes
    md = ["## Dataset\n\n" + _table(["split", "tuples"], [[k, v] for k, v in sizes.items()]) + "\n"]
    if (text := run.task.describe_collection(run.cfg.collect)):
        md.append(text + "\n")
    return "\n".join(md)


def latent_section(run: Run, fig: Figures, summary: dict) -> str:
    cfg, md = run.cfg, []
    methods = list(cfg.train.methods)
    if run.stages["train-vae"]:
        md.append("## Latent space\n")
        run_dirs = {m: run.root / "train-vae" / m for m in methods
                    if (run.root / "train-vae" / m / "metrics.jsonl").exists()}
        if (p := fig("learn", plot_learning, run_dirs)):
            md.append(f"Fig. 6 — validation reconstruction error during training (median and 25–75 % band "
                      f"over {cfg.train.num_seeds} seeds):\n\n![learning curves]({p})\n")
        rows = [[METHOD_LABEL[m], len(t.get("seeds", [])), len(t.get("diverged", [])), str(t.get("median_seed")),
                 (run.analyses.get(m) or {}).get("recon_mse_img"), (run.analyses.get(m) or {}).get("recon_mse_vec")]
                for m in methods for t in [run.trained.get(m) or {}]]
        md.append(_table(["method", "seeds", "diverged", "median seed", "test MSE image", "test MSE vector"], rows) + "\n")
    if run.analyses:
        md.append(_recon_figures(run, fig))
        md.append(_sparsity_figures(run, fig, summary))
    return "\n".join(md)


def _recon_figures(run: Run, fig: Figures) -> str:
    recon = {}
    for m in run.analyses:
        with np.load(run.root / "analyze" / m / "recon.npz") as f:
            recon[m] = {k: f[k] for k in f.files}
    first = next(iter(recon.values()))
    md = []
    p = fig("recon_img", plot_recon_images, first["img"], {m: r["recon_img"] for m, r in recon.items()})
    q = fig("recon_vec", plot_recon_vectors, first["vec"], {m: r["recon_vec"] for m, r in recon.items()},
            names=list(run.task.observation.vector))
    if p:
        md.append(f"Fig. 7 — {first['img'].shape[0]} test observations and their reconstructions "
                  f"(at z = E[z|x]):\n\n![reconstructed images]({p})\n")
    if q:
        md.append(f"![reconstructed vectors]({q})\n")
    return "\n".join(md)


def _sparsity_figures(run: Run, fig: Figures, summary: dict) -> str:
    cfg, paper = run.cfg, _paper(run)
    split, thr = cfg.analyze.split, cfg.analyze.threshold
    per_seed = {m: [v["hoyer"] for v in ((run.trained.get(m) or {}).get("final_val") or {}).values() if "hoyer" in v]
                for m in run.analyses}
    md = []
    if (p := fig("sparse", plot_sparsity, per_seed, {m: a["hoyer"][split] for m, a in run.analyses.items()})):
        md.append(f"Fig. 8 — Hoyer sparsity (dots: every seed on the validation split; diamond: the median "
                  f"model on the {split} split):\n\n![sparsity]({p})\n")
    label = run.task.report.latent_figure
    if (p := fig("latent", plot_latent_std, {m: a["std"] for m, a in run.analyses.items()}, thr)):
        md.append(f"{f'Fig. {label} — ' if label else ''}Sorted per-dimension std of the encoder means ({split} split), one y-scale for "
                  f"every method, threshold {thr} dashed; the last panel overlays them on a log scale:\n\n"
                  f"![latent std]({p})\n")
    rows = [[METHOD_LABEL[m], a["latent_dim"], a["n_active"], a["hoyer"][split],
             f"{paper['active_dims'].get(m, '–')} of {paper['latent_dim']}"] for m, a in run.analyses.items()]
    md.append(_table(["method", "latent dim", f"active dims (std > {thr})", "Hoyer", "paper: active dims"], rows) + "\n")
    summary["active_dims"] = {m: a["n_active"] for m, a in run.analyses.items()}
    summary["hoyer"] = {m: a["hoyer"][split] for m, a in run.analyses.items()}
    return "\n".join(md)


def world_section(run: Run, fig: Figures, summary: dict) -> str:
    if not run.worlds:
        return ""
    cfg, paper = run.cfg, _paper(run)
    md = ["## World models\n"]
    # a combo whose median VAE has an empty mask is listed as not trained, even where other VAE
    # seeds' world models exist (those count in the control section's method-level rows)
    worlds = {n: s for n, s in run.worlds.items() if "skipped" not in s}
    rows = [[combo_label(n), s["state_dim"], s["io"]["dynamics"]["io"], s["io"]["reward"]["io"],
             s["params"]["dynamics"], s["params"]["reward"], s["params"]["total"]] for n, s in worlds.items()]
    md.append("Table 2 — world-model size (inputs+outputs summed over all layers, and parameters):\n\n"
              + _table(["model", "state dim", "dyn I/O", "rew I/O", "dyn params", "rew params", "total params"], rows)
              + "\n")
    skipped = run.skipped_worlds()
    if skipped:
        def why(n, w):
            others = [u for u in (run.worlds.get(n) or {}).get("vae_units") or [] if "skipped" not in u]
            return f"{w} on the median VAE; trained on {len(others)} other VAE seed(s)" if others else w
        md.append("Not trained: " + "; ".join(f"{combo_label(n)} ({why(n, w)})" for n, w in skipped.items()) + ".\n")
    if "size" in paper:  # the paper gives the world models' sizes for highway
        sz = paper["size"]
        md.append(f"Paper ({cfg.task}, q-VAE, {paper['latent_dim']} → {paper['active_dims']['qvae']} dims): dynamics {sz['dynamics'][0]:,} → {sz['dynamics'][1]:,} "
                  f"params, reward {sz['reward'][0]:,} → {sz['reward'][1]:,}, total {sz['total'][0]:,} → "
                  f"{sz['total'][1]:,}.\n")
    summary["world_params"] = {n: s["params"] for n, s in worlds.items()}
    te = run.test_eval
    if (p := fig("world_nll", plot_world_nll, {n: {"dyn": d["nll_dyn"], "rew": d["nll_rew"]} for n, d in te.items()})):
        md.append(f"Fig. 11 — test-split negative log-likelihood:\n\n![world-model NLL]({p})\n")
    rows = [[combo_label(n), s["test_nll_dyn_mean"], s["test_nll_dyn_max"], s["test_nll_rew_mean"],
             s["test_nll_rew_max"]] for n, s in worlds.items()]
    md.append(_table(["model", "dyn NLL mean", "dyn NLL max", "rew NLL mean", "rew NLL max"], rows) + "\n")
    preds = {n: d for n, d in te.items() if "pred_img" in d}
    if preds:
        p = fig("pred_img", plot_predictions_images, preds)
        q = fig("pred_vec", plot_predictions_vectors, preds, names_vec=list(run.task.observation.vector))
        if p:
            md.append(f"Fig. 14 — open-loop predictions H = {cfg.world.horizon} steps ahead from a test "
                      f"window under the recorded actions, decoded by the VAE:\n\n![predicted images]({p})\n")
        if q:
            md.append(f"![predicted vectors]({q})\n")
    else:
        fig.missing.append("pred_img / pred_vec: no test window of H consecutive steps")
    if (p := fig("reward", plot_reward_pred, {n: (d["reward_true"], d["reward_pred"]) for n, d in te.items()})):
        md.append(f"Fig. 15 — one-step reward prediction on the test split:\n\n![reward prediction]({p})\n")
    return "\n".join(md)


def paper_section(run: Run, summary: dict) -> str:
    cfg, paper, ev = run.cfg, _paper(run), run.ev
    rows = []
    ad = summary.get("active_dims", {})
    zdim = cfg.train.latent_dim
    for m, label in (("qvae", "q-VAE"), ("beta_vae", "β-VAE")):
        rows.append([f"active dims, {label} (this run of {zdim}, paper of {paper['latent_dim']})", _fmt(ad.get(m)),
                     str((paper.get("active_dims") or {}).get(m, "–"))])
    if not run.task.control:
        return "## This run beside the paper\n\n" + _table(["quantity", "this run", "paper"], rows) + "\n"
    if "size" in paper:
        wp = summary.get("world_params", {})
        for k in ("dynamics", "reward", "total"):
            ours = (wp.get("qvae_unmasked", {}).get(k), wp.get("qvae_masked", {}).get(k))
            rows.append([f"q-VAE world model {k} params, w/o → w/ mask", f"{_fmt(ours[0])} → {_fmt(ours[1])}",
                         f"{paper['size'][k][0]:,} → {paper['size'][k][1]:,}"])
    ctrl = summary.get("control", {})
    rows.append(["mean CEM iterations per step",
                 "; ".join(f"{combo_label(n)} {_fmt(c.get('mean_iterations'))}" for n, c in ctrl.items()) or "–",
                 paper["iterations"]])
    rows.append([run.task.report.success_label,
                 "; ".join(f"{combo_label(n)} {_fmt(c.get('success_rate'))}" for n, c in ctrl.items()) or "–",
                 paper["success"]])
    if any(c.value == "success_steps" for c in run.task.report.claims) and ev:
        rows.append(["mean steps of successful trials", "; ".join(
            f"{combo_label(n)} {_fmt(s.get('mean_steps_success'))}" for n, s in ev["combos"].items() if "episodes" in s),
            "q-VAE ≈20% fewer than β-VAE"])
    return "## This run beside the paper\n\n" + _table(["quantity", "this run", "paper"], rows) + "\n"
