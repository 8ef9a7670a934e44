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
from typing import Callable, Sequence

import numpy as np

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment.report_claims import claims  # noqa: F401  (the Claims table rows)
from mqvae_jax.experiment.report_data import Run, _fmt, _read, _table, load_run  # noqa: F401
from mqvae_jax.experiment.records import command_line
from mqvae_jax.experiment.report_realization import realization_section
from mqvae_jax.experiment.figures import (
    METHOD_LABEL, combo_label, plot_ctrl, plot_latent_std, plot_learning, plot_predictions_images,
    plot_predictions_vectors, plot_recon_images, plot_recon_vectors, plot_result, plot_reward_pred, plot_sparsity,
    plot_world_nll,
)

#: Vector-observation names with units, per task (figure axes).
VEC_NAMES = {"stretch-reach": ["y [m]", "z [m]", "v_y [m/s]", "v_z [m/s]"], "highway": ["v_x [m/s]", "v_y [m/s]"]}
#: Success on stretch-reach is reward -(e + 0.3 v) >= -0.02: at rest, a distance of 0.02 m.
SUCCESS_DISTANCE_M = 0.02


class Figures:
    """Draws figures into ``out_dir/figures``; a figure that cannot be drawn is listed, not fatal."""

    def __init__(self, out_dir: Path, dpi: int):
        self.dir, self.dpi = out_dir / "figures", dpi
        self.dir.mkdir(parents=True, exist_ok=True)
        self.drawn: list[str] = []
        self.missing: list[str] = []

    def __call__(self, name: str, fn: Callable, *args, **kw) -> str | None:
        try:
            p = fn(*args, path=self.dir / f"{name}.png", dpi=self.dpi, **kw)
        except Exception as e:  # a figure that cannot be drawn is reported, not fatal
            self.missing.append(f"{name}: {type(e).__name__}: {e}")
            return None
        self.drawn.append(Path(p).name)
        return f"figures/{Path(p).name}"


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
            "(holds / does not hold / not measured at this scale; `mqvae_jax/experiment/claims.py`):\n\n" + body + "\n")


# --------------------------------------------------------------------------- sections


def header(run: Run) -> str:
    cfg = run.cfg
    md = [f"# mqvae-jax run report: {cfg.task}, preset `{cfg.preset}`\n"]
    if cfg.label:
        md.append(f"**{cfg.label}**\n")
    if run.ev:
        md.append(f"Evaluation: CEM iterations per step **{_mode_words(run.ev)}**.\n")
    return "\n".join(md)


def _budget_words(ev: dict) -> str:
    """The planner's budget per step as the evaluation ran it: ``budget_s`` times ``budget_scale``."""
    scale = ev.get("budget_scale", 1.0)
    if scale == 1.0:
        return f"{ev['budget_s']} s budget"
    return f"{ev['planner_budget_s']:.4g} s budget ({ev['budget_s']} s x budget_scale {scale})"


def _mode_words(ev: dict) -> str:
    mode = ev.get("iterations_mode", "budget")
    if mode == "fixed":
        return f"fixed at {ev.get('fixed_iterations')} (`evaluate.iterations_mode=fixed`; reproducible, not the paper's)"
    if mode == "calibrate":
        return (f"as many as fit the {_budget_words(ev)} in the first {ev.get('calibration_episodes')} "
                "episodes of each policy and world model (`evaluate.iterations_mode=calibrate`; only they measure "
                "the iterations per step), then fixed at their median per-step count for the others")
    if mode == "replay":
        return (f"replayed from the run `{ev.get('replay_from')}` (`evaluate.iterations_mode=replay`: that run's "
                "budgeted counts, step by step, so its episodes are reproduced without its clock)")
    return (f"as many as fit the {_budget_words(ev)} (`evaluate.iterations_mode=budget`, the paper's; the count "
            "depends on the machine and its load, `evaluate.iterations_mode=fixed` or `replay` makes it reproducible)")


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
    rows = [[s, "done" if rec else "not run", _fmt(rec["wall_s"], 4) + " s" if rec else "–",
             rec["config_hash"] if rec else "–"] for s, rec in run.stages.items()]
    md.append("## Stages\n\n" + _table(["stage", "status", "wall time", "config hash"], rows) + "\n")
    return "\n".join(md)


def unused_keys(cfg) -> set[str]:
    """Config keys this run's task and settings never read (left out of the settings table)."""
    from mqvae_jax.experiment.config import METHODS

    out = {f"methods.{m}" for m in METHODS if m not in cfg.train.methods}
    if cfg.task == "stretch-reach":
        out |= {"evaluate.episodes"}
    else:
        out |= {"evaluate.target_heights", "evaluate.trials", "collect.explore_prob", "collect.random_goal_prob"}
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
    from mqvae_jax.experiment.config import diff_from
    from mqvae_jax.experiment.presets import make_config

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
    if run.cfg.task == "stretch-reach":
        p = run.cfg.collect.explore_prob
        md.append("Collector: the paper's feedback controller + N(0, 0.025²) action noise"
                  + (f", and in {p:.0%} of the steps a uniform random action instead (`collect.explore_prob`, "
                     "ours: without it the world model never sees the actions CEM tries; docs/stretch_reach.md)."
                     if p > 0 else " (the paper's collector, `collect.explore_prob = 0`).") + "\n")
        g = run.cfg.collect.random_goal_prob
        if g > 0:
            md.append(f"In {g:.0%} of the episodes the controller steers toward a uniform random point of the "
                      "workspace instead of the target (`collect.random_goal_prob`, ours: so that raised arms away "
                      "from the target appear for every object height; docs/stretch_reach.md).\n")
    return "\n".join(md)


def latent_section(run: Run, fig: Figures, summary: dict) -> str:
    cfg, md = run.cfg, []
    methods = list(cfg.train.methods)
    if run.stages["train-vae"]:
        md.append("## Latent space\n")
        run_dirs = {m: run.root / "train-vae" / m for m in methods
                    if (run.root / "train-vae" / m / "metrics.jsonl").exists()}
        if (p := fig("learn", plot_learning, run_dirs)):
            md.append(f"Fig. sim_learn — validation reconstruction error during training (median and 25–75 % band "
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
            names=VEC_NAMES[run.cfg.task])
    if p:
        md.append(f"Fig. sim_recon — {first['img'].shape[0]} test observations and their reconstructions "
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
        md.append(f"Fig. sim_sparse — Hoyer sparsity (dots: every seed on the validation split; diamond: the median "
                  f"model on the {split} split):\n\n![sparsity]({p})\n")
    label = "sim_latent" if cfg.task == "highway" else "exp_latent"
    if (p := fig("latent", plot_latent_std, {m: a["std"] for m, a in run.analyses.items()}, thr)):
        md.append(f"Fig. {label} — sorted per-dimension std of the encoder means ({split} split), one y-scale for "
                  f"every method, threshold {thr} dashed; the last panel overlays them on a log scale:\n\n"
                  f"![latent std]({p})\n")
    rows = [[METHOD_LABEL[m], a["latent_dim"], a["n_active"], a["hoyer"][split],
             f"{paper['active_dims'].get(m, '–')} of {paper['latent_dim']}"] for m, a in run.analyses.items()]
    md.append(_table(["method", "latent dim", f"active dims (std > {thr})", "Hoyer", "paper: active dims"], rows) + "\n")
    summary["active_dims"] = {m: a["n_active"] for m, a in run.analyses.items()}
    summary["hoyer"] = {m: a["hoyer"][split] for m, a in run.analyses.items()}
    return "\n".join(md)


def _paper(run: Run) -> dict:
    from mqvae_jax.experiment.presets import PAPER

    return PAPER[run.cfg.task]


def world_section(run: Run, fig: Figures, summary: dict) -> str:
    if not run.worlds:
        return ""
    cfg, paper = run.cfg, _paper(run)
    md = ["## World models\n"]
    rows = [[combo_label(n), s["state_dim"], s["io"]["dynamics"]["io"], s["io"]["reward"]["io"],
             s["params"]["dynamics"], s["params"]["reward"], s["params"]["total"]] for n, s in run.worlds.items()]
    md.append("Table size — world-model size (inputs+outputs summed over all layers, and parameters):\n\n"
              + _table(["model", "state dim", "dyn I/O", "rew I/O", "dyn params", "rew params", "total params"], rows)
              + "\n")
    skipped = run.skipped_worlds()
    if skipped:
        md.append("Not trained: " + "; ".join(f"{combo_label(n)} ({why})" for n, why in skipped.items()) + ".\n")
    if cfg.task == "highway":
        sz = paper["size"]
        md.append(f"Paper (highway, q-VAE, 50 → 8 dims): dynamics {sz['dynamics'][0]:,} → {sz['dynamics'][1]:,} "
                  f"params, reward {sz['reward'][0]:,} → {sz['reward'][1]:,}, total {sz['total'][0]:,} → "
                  f"{sz['total'][1]:,}.\n")
    summary["world_params"] = {n: s["params"] for n, s in run.worlds.items()}
    te = run.test_eval
    if (p := fig("world_nll", plot_world_nll, {n: {"dyn": d["nll_dyn"], "rew": d["nll_rew"]} for n, d in te.items()})):
        md.append(f"Fig. sim_world — test-split negative log-likelihood:\n\n![world-model NLL]({p})\n")
    rows = [[combo_label(n), s["test_nll_dyn_mean"], s["test_nll_dyn_max"], s["test_nll_rew_mean"],
             s["test_nll_rew_max"]] for n, s in run.worlds.items()]
    md.append(_table(["model", "dyn NLL mean", "dyn NLL max", "rew NLL mean", "rew NLL max"], rows) + "\n")
    preds = {n: d for n, d in te.items() if "pred_img" in d}
    if preds:
        p = fig("pred_img", plot_predictions_images, preds)
        q = fig("pred_vec", plot_predictions_vectors, preds, names_vec=VEC_NAMES[cfg.task])
        if p:
            md.append(f"Fig. exp_pred — open-loop predictions H = {cfg.world.horizon} steps ahead from a test "
                      f"window under the recorded actions, decoded by the VAE:\n\n![predicted images]({p})\n")
        if q:
            md.append(f"![predicted vectors]({q})\n")
    else:
        fig.missing.append("pred_img / pred_vec: no test window of H consecutive steps")
    if (p := fig("reward", plot_reward_pred, {n: (d["reward_true"], d["reward_pred"]) for n, d in te.items()})):
        md.append(f"Fig. exp_reward — one-step reward prediction on the test split:\n\n![reward prediction]({p})\n")
    return "\n".join(md)


def _per_seed(s: dict, key: str) -> str:  # "a / b / c" over world-model seeds
    vals = [p.get(key) for p in s.get("per_world_seed") or []]
    return " / ".join(_fmt(v) for v in vals) if len(vals) > 1 else "–"


def _mean_ci(vals: Sequence, fallback) -> str:
    """Mean and Student t 95 % interval over episodes; the summary's mean alone when the episode
    records do not hold the value (or fewer than 2 do)."""
    x = [float(v) for v in vals if v is not None]
    t = CL.t_interval(x) if len(x) == len(vals) else None
    if t is None:
        return _fmt(fallback)
    m, lo, hi = t
    return f"{_fmt(m)} [{_fmt(lo)}, {_fmt(hi)}]"


def _rate_ci(s: dict) -> str:
    k, n = s.get("successes"), s.get("episodes")
    if k is None or not n:
        return "–"
    lo, hi = CL.wilson(int(k), int(n))
    return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def control_section(run: Run, fig: Figures, summary: dict) -> str:
    ev, cfg = run.ev, run.cfg
    if not ev:
        return ""
    e, paper = cfg.evaluate, _paper(run)
    md = ["## Control\n",
          f"Real-time CEM: K = {e.num_candidates:,}, H = {e.horizon}, at most {e.max_iterations} iterations, "
          f"budget {ev['budget_s']} s per step (paper {paper['budget_s']} s)"
          + (f", scaled by {ev['budget_scale']} to {ev['planner_budget_s']:.4g} s of planning per step "
             f"(a controller {1 / ev['budget_scale']:.3g}x slower than this machine)"
             if ev.get("budget_scale", 1.0) != 1.0 else "")
          + f". Planning mode: **{ev['mode']}**"
          + (" — planning on the host CPU even if an accelerator is present, as in the paper." if e.cpu_constrained
             else " — planning on this machine's CPU, as in the paper." if ev.get("backend") == "cpu" else
             " — an accelerator may finish every iteration within the budget, unlike the paper's CPU; "
             "`--set evaluate.cpu_constrained=true` plans on the host CPU.")
          + f" Iterations per step: {_mode_words(ev)}.\n"]
    if cfg.task == "stretch-reach":
        md.append(_stretch_control(run, fig))
    elif (p := fig("ctrl", plot_ctrl, run.episodes, max_steps=e.max_steps, max_iterations=e.max_iterations,
                   calibration_only=ev.get("iterations_mode") == "calibrate")):
        md.append(f"Fig. sim_ctrl — {e.episodes} episode(s) per policy (paper: 300), at most {e.max_steps} steps:"
                  f"\n\n![control]({p})\n")
    md.append(_iteration_table(run))
    calibrated = ev.get("iterations_mode") == "calibrate"
    rows = []
    for n, s in ev["combos"].items():
        if "episodes" not in s:
            continue
        recs = run.episodes.get(n) or []
        rows.append([combo_label(n), s.get("world_seeds", 1), s.get("episodes"), _rate_ci(s),
                     _per_seed(s, "success_rate"), _mean_ci([r.get("steps") for r in recs], s.get("mean_steps")),
                     _mean_ci([r.get("total_reward") for r in recs], s.get("mean_total_reward")),
                     _mean_ci([r.get("mean_iterations") for r in run.budgeted_episodes(n)],
                              s.get("mean_iterations"))])
    md.append(_table(["policy", "world-model seeds", "episodes", "successes [Wilson 95 %]",
                      "success rate per world-model seed", "mean steps [t 95 %]", "mean total reward [t 95 %]",
                      "mean CEM iterations [t 95 %" + (", budgeted calibration episodes]" if calibrated else "]")],
                     rows) + "\n")
    if any((s.get("world_seeds") or 1) > 1 for s in ev["combos"].values()):
        md.append("Every policy ran with each of its world-model seeds (`world.num_seeds`) on the same "
                  "targets; the success rate pools their episodes, the column beside it shows each seed's. "
                  "A difference between policies smaller than the spread between one policy's world-model "
                  "seeds does not rank them.\n")
    summary["control"] = {n: {**{k: s.get(k) for k in ("success_rate", "successes", "episodes", "mean_steps",
                                                         "mean_iterations", "mean_total_reward", "world_seeds",
                                                         "iterations_per_step")},
                              "success_rate_per_world_seed": [p.get("success_rate") for p in s.get("per_world_seed") or []]}
                          for n, s in ev["combos"].items()}
    summary["control_mode"] = ev["mode"]
    summary["iterations_mode"] = ev.get("iterations_mode", "budget")
    return "\n".join(md)


def _distances(rs: Sequence[dict]) -> str:
    d = [r["final_distance"] for r in rs if r.get("final_distance") is not None]
    if not d:
        return "–"
    if len(d) <= 12:
        return ", ".join(f"{v:.3f}" for v in d)
    return f"median {np.median(d):.3f} ({min(d):.3f}–{max(d):.3f}, {len(d)} trials in episodes.json)"


def _stretch_control(run: Run, fig: Figures) -> str:
    e, md = run.cfg.evaluate, []
    if (p := fig("result", plot_result, run.episodes, list(e.target_heights), max_steps=e.max_steps,
                 max_iterations=e.max_iterations, success_distance=SUCCESS_DISTANCE_M)):
        md.append(f"Fig. exp_result — {e.trials} trial(s) per target height and world-model seed (paper: 5); success "
                  f"rate, final distance, steps until success or the {e.max_steps}-step limit, mean reward and CEM "
                  f"iterations of every trial:\n\n![control results]({p})\n")
    rows = []
    for n, rs in run.episodes.items():
        for h in e.target_heights:
            hs = [r for r in rs if abs(float(r["target_z"]) - h) < 1e-6]
            k = sum(bool(r["success"]) for r in hs)
            lo, hi = CL.wilson(k, len(hs)) if hs else (None, None)
            rows.append([combo_label(n), f"{h:.2f}", f"{k}/{len(hs)}" + (f" [{lo:.2f}, {hi:.2f}]" if hs else ""),
                         _distances(hs), float(np.mean([r["steps"] for r in hs])) if hs else None,
                         float(np.mean([r["mean_reward"] for r in hs])) if hs else None])
    md.append("Per target height (success: Wilson 95 % interval; final tip-target distance of each trial, "
              f"success needs about {SUCCESS_DISTANCE_M} m at rest):\n\n"
              + _table(["policy", "target [m]", "successes", "final distance per trial [m]", "mean steps",
                        "mean reward"], rows) + "\n")
    return "\n".join(md)


def _iteration_table(run: Run) -> str:
    rows = []
    calibrated = run.ev.get("iterations_mode") == "calibrate"
    for n, s in run.ev["combos"].items():
        # with calibrate, the budgeted calibration episodes' steps (the others ran a given count)
        it = (s.get("calibration") or {}).get("iterations_per_step") if calibrated else s.get("iterations_per_step")
        if it:
            hist = ", ".join(f"{k}: {v}" for k, v in sorted(it["histogram"].items(), key=lambda kv: int(kv[0])))
            rows.append([combo_label(n), it["steps"], it["min"], it["median"], it["max"], hist])
    if not rows:
        return ""
    e = run.cfg.evaluate
    capped = (run.ev.get("iterations_mode", "budget") == "budget"
              and all(r[2] >= e.max_iterations for r in rows))  # every step's min is the cap
    note = (f"\nEvery step of every policy ran all {e.max_iterations} CEM iterations within the {_budget_words(run.ev)} "
            "on this machine, so the budget did not bind and the counts cannot show what masking saves; the "
            "paper's controller was slower (`--set evaluate.budget_scale=...` below 1 emulates a slower one).\n"
            if capped else "")
    over = "the budgeted calibration episodes' steps" if calibrated else "every step"
    return (f"CEM iterations per control step (distribution over {over}; histogram `iterations: steps`):\n\n"
            + _table(["policy", "steps", "min", "median", "max", "histogram"], rows) + "\n" + note)


def paper_section(run: Run, summary: dict) -> str:
    cfg, paper, ev = run.cfg, _paper(run), run.ev
    rows = []
    ad = summary.get("active_dims", {})
    zdim = cfg.train.latent_dim
    for m, label in (("qvae", "q-VAE"), ("beta_vae", "β-VAE")):
        rows.append([f"active dims, {label} (this run of {zdim}, paper of {paper['latent_dim']})", _fmt(ad.get(m)),
                     str(paper["active_dims"][m])])
    if cfg.task == "highway":
        wp = summary.get("world_params", {})
        for k in ("dynamics", "reward", "total"):
            ours = (wp.get("qvae_unmasked", {}).get(k), wp.get("qvae_masked", {}).get(k))
            rows.append([f"q-VAE world model {k} params, w/o → w/ mask", f"{_fmt(ours[0])} → {_fmt(ours[1])}",
                         f"{paper['size'][k][0]:,} → {paper['size'][k][1]:,}"])
    ctrl = summary.get("control", {})
    rows.append(["mean CEM iterations per step",
                 "; ".join(f"{combo_label(n)} {_fmt(c.get('mean_iterations'))}" for n, c in ctrl.items()) or "–",
                 paper["iterations"]])
    rows.append(["success rate" if cfg.task == "stretch-reach" else "survived all steps (rate)",
                 "; ".join(f"{combo_label(n)} {_fmt(c.get('success_rate'))}" for n, c in ctrl.items()) or "–",
                 paper["success"]])
    if cfg.task == "stretch-reach" and ev:
        rows.append(["mean steps of successful trials", "; ".join(
            f"{combo_label(n)} {_fmt(s.get('mean_steps_success'))}" for n, s in ev["combos"].items() if "episodes" in s),
            "q-VAE ≈20% fewer than β-VAE"])
    return "## This run beside the paper\n\n" + _table(["quantity", "this run", "paper"], rows) + "\n"
