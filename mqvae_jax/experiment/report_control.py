"""The report's control part: the closed-loop tables (per policy, per target height, the CEM
iterations per step) and how the evaluation's iteration counts are described."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from mqvae_jax.experiment import stats as ST
from mqvae_jax.experiment.figures import combo_label, plot_ctrl, plot_result
from mqvae_jax.experiment.report_data import Figures, Run, _fmt, _paper, _table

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


def _per_unit(records, value) -> str:
    """The rate (or mean) of each VAE seed, or with one VAE seed of each world model: "a / b / c"."""
    x = ST.Nested.from_records(records, value)
    vals = ST.top_means(x) if x.trials() else []
    return " / ".join(_fmt(float(v)) for v in vals) if len(vals) > 1 else "–"


def _mean_ci(run: Run, records, value, fallback=None) -> str:
    """Mean and 95 % interval over the VAE seeds (or the one VAE's world models), by
    ``report.interval``; the summary's mean ``fallback`` alone when no record holds the value."""
    x = ST.Nested.from_records(records, value)
    if not x.trials():
        return _fmt(fallback)
    iv = ST.interval(x, run.cfg.report.interval)
    if iv is None:
        return _fmt(x.mean())
    return f"{_fmt(x.mean())} [{_fmt(iv[1])}, {_fmt(iv[2])}]"


def _rate_ci(run: Run, records) -> str:
    x = ST.Nested.from_records(records, lambda r: float(bool(r["success"])) if "success" in r else None)
    if not x.trials():
        return "–"
    k, n = int(x.pooled().sum()), x.trials()
    iv = ST.interval(x, run.cfg.report.interval)  # a rate's interval, clipped to [0, 1]
    return f"{k}/{n}" + (f" [{max(iv[1], 0.0):.2f}, {min(iv[2], 1.0):.2f}]" if iv else "")


def _design(records) -> str:
    x = ST.Nested.from_records(records, lambda r: 1.0)
    worlds = sorted(set(x.world_counts().values()))
    return f"{x.vae_seeds} x {'/'.join(map(str, worlds))}" if x.trials() else "–"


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
    if run.task.report.control_figure == "per_target":
        md.append(_per_target_control(run, fig))
    elif (p := fig("ctrl", plot_ctrl, run.episodes, max_steps=e.max_steps, max_iterations=e.max_iterations,
                   calibration_only=ev.get("iterations_mode") == "calibrate")):
        n = run.task.episode_count(e.episodes_config())
        md.append(f"Fig. 10 — {n} episode(s) per policy, VAE seed and world model (paper: "
                  f"{paper.get('episodes', '–')} per policy), at most {e.max_steps} steps:\n\n![control]({p})\n")
    md.append(_iteration_table(run))
    calibrated = ev.get("iterations_mode") == "calibrate"
    rows = []
    for n, s in ev["combos"].items():
        if "episodes" not in s:
            continue
        recs = run.episodes.get(n) or []
        rows.append([combo_label(n), _design(recs), s.get("episodes"), _rate_ci(run, recs),
                     _per_unit(recs, lambda r: float(bool(r["success"])) if "success" in r else None),
                     _mean_ci(run, recs, lambda r: r.get("steps"), s.get("mean_steps")),
                     _mean_ci(run, recs, lambda r: r.get("total_reward"), s.get("mean_total_reward")),
                     _mean_ci(run, run.budgeted_episodes(n), lambda r: r.get("mean_iterations"),
                              s.get("mean_iterations"))])
    how = ("hierarchical bootstrap" if run.cfg.report.interval == "hierarchical_bootstrap"
           else "t over the VAE seeds' means (with one VAE seed, over its world models')")
    md.append(_table(["policy", "VAE seeds x world models", "episodes", "successes [95 %]",
                      "success rate per VAE seed (one VAE: per world model)", "mean steps [95 %]",
                      "mean total reward [95 %]",
                      "mean CEM iterations [95 %" + (", budgeted calibration episodes]" if calibrated else "]")],
                     rows) + "\n")
    md.append(f"Intervals: {how} (`report.interval`; mqvae_jax/experiment/stats.py). Trials of one world model "
              "and world models of one VAE are not independent draws: the VAE seed is the unit of replication, "
              "so a policy's spread between VAE seeds, not its trial count, decides how well it is measured.\n")
    summary["control"] = {n: {**{k: s.get(k) for k in ("success_rate", "successes", "episodes", "mean_steps",
                                                         "mean_iterations", "mean_total_reward", "world_seeds",
                                                         "vae_seeds", "iterations_per_step")},
                              "success_rate_per_world_seed": [p.get("success_rate") for p in s.get("per_world_seed") or []],
                              "success_rate_per_unit": [[p.get("vae_seed"), p.get("world_seed"), p.get("success_rate")]
                                                        for p in s.get("per_unit") or []]}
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


def _per_target_control(run: Run, fig: Figures) -> str:
    """The per-target part of a reaching task's control section: Fig. 16 and the table."""
    e, md = run.cfg.evaluate, []
    key, targets = run.groups()
    dist = run.task.report.success_distance_m
    per = run.task.episode_count(e.episodes_config()) // max(len(targets), 1)
    if (p := fig("result", plot_result, run.episodes, targets, max_steps=e.max_steps,
                 max_iterations=e.max_iterations, success_distance=dist)):
        md.append(f"Fig. 16 — {per} trial(s) per target height, VAE seed and world-model seed (paper: "
                  f"{_paper(run).get('trials', '–')}); success rate, final distance, steps until success or the "
                  f"{e.max_steps}-step limit, mean reward and CEM iterations of every trial:\n\n![control results]({p})\n")
    rows = []
    for n, rs in run.episodes.items():
        for h in targets:
            hs = [r for r in rs if abs(float(r[key]) - h) < 1e-6]
            rows.append([combo_label(n), f"{h:.2f}", _rate_ci(run, hs),
                         _distances(hs), float(np.mean([r["steps"] for r in hs])) if hs else None,
                         float(np.mean([r["mean_reward"] for r in hs])) if hs else None])
    md.append("Per target height (successes and their 95 % interval over VAE seeds or world models; final tip-target "
              "distance of each trial, "
              f"success needs about {dist} m at rest):\n\n"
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
