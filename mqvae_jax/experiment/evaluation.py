"""The ``evaluate`` stage: every policy in closed loop on every VAE seed of the closed loop and
every world model trained on it, on the same episodes (the task's :class:`envs.task.Evaluation`);
iteration counts budgeted (the paper), fixed, replayed or calibrated (:mod:`.policies`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from mqvae_jax.experiment.artifacts import load_episodes, read_record
from mqvae_jax.experiment.config import RunConfig, run_seed
from mqvae_jax.experiment.context import StageContext
from mqvae_jax.experiment.errors import ConfigError, StageError
from mqvae_jax.experiment.layout import json_default, median_seed, world_name, write_json
from mqvae_jax.experiment.policies import (  # noqa: F401  (the stage's parts, re-exported)
    StepIterations, calibrated_iterations, iteration_counts, load_run_world_model, make_batched_policy, make_policy,
    planner_budget_s, replay_counts, same_unit, vae_units, world_seeds,
)
from mqvae_jax.plan.policy import plan_devices_of

# A combo's summary, written after its episodes: its presence says the combo is complete.
COMBO_DONE = "combo_summary.json"
# One VAE seed's episodes of a combo, written when they are complete (so a rerun picks up after it).
UNIT_DONE = "vae_seed_{}.json"


def iteration_stats(records: Sequence[Mapping]) -> dict | None:
    """Distribution of the CEM iterations per control step over ``records``: min, median, mean, max
    and ``{count: steps}``; None when no record holds per-step iterations."""
    its = [int(n) for r in records for n in (r.get("iterations") or [])]
    if not its:
        return None
    vals, cnt = np.unique(its, return_counts=True)
    return {"steps": len(its), "min": int(vals[0]), "median": float(np.median(its)), "mean": float(np.mean(its)),
            "max": int(vals[-1]),
            "histogram": {str(int(v)): int(c) for v, c in zip(vals, cnt)}}


def episode_summary(records: Sequence[Mapping]) -> dict:
    """Means over episodes (records in the task's vocabulary, :data:`envs.task.RECORD_KEYS`)."""
    def mean_of(key):
        vals = [float(r[key]) for r in records if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    out = {"episodes": len(records), "mean_steps": mean_of("steps"), "mean_total_reward": mean_of("total_reward"),
           "mean_reward": mean_of("mean_reward"), "mean_iterations": mean_of("mean_iterations")}
    if records and "success" in records[0]:
        out["successes"] = int(sum(bool(r["success"]) for r in records))
        out["success_rate"] = float(np.mean([bool(r["success"]) for r in records]))
        ok = [float(r["steps"]) for r in records if r["success"]]
        out["mean_steps_success"] = float(np.mean(ok)) if ok else None
    if records and "final_distance" in records[0]:
        out["mean_final_distance"] = mean_of("final_distance")
    out["iterations_per_step"] = iteration_stats(records)
    return out


def _stage_summary(cfg: RunConfig) -> dict:
    import jax  # the backend's name only

    e = cfg.evaluate
    out = {"mode": "cpu-constrained" if e.cpu_constrained else f"native ({jax.default_backend()})",
           "budget_s": e.budget_s, "budget_scale": e.budget_scale, "planner_budget_s": planner_budget_s(cfg),
           "backend": jax.default_backend(), "iterations_mode": e.iterations_mode,
           "fixed_iterations": e.fixed_iterations if e.iterations_mode == "fixed" else None,
           "replay_from": str(Path(e.replay_from).resolve()) if e.iterations_mode == "replay" else None,
           "parallel_episodes": e.parallel_episodes, "plan_devices": e.plan_devices, "vae_seeds": e.vae_seeds,
           "calibration_episodes": e.calibration_episodes if e.iterations_mode == "calibrate" else None, "combos": {}}
    if cfg.world.ensemble_size > 1:
        out["ensemble"] = {"ensemble_size": cfg.world.ensemble_size, "propagation": e.propagation,
                           "disagreement_penalty": e.disagreement_penalty}
    return out


def stage_evaluate(ctx: StageContext) -> dict:
    cfg, e = ctx.cfg, ctx.cfg.evaluate
    try:  # before any episode: a split the backend cannot give fails at once, in one line
        plan_devices_of(e.plan_devices, e.cpu_constrained)
    except ValueError as err:
        raise ConfigError("evaluate.plan_devices", str(err).split(": ", 1)[-1]) from None
    # One evaluation for every combo (its simulator compiles once).
    evaluation = ctx.task.evaluation(e.episodes_config(), cfg.collect)
    out = _stage_summary(cfg)
    for j, (m, k) in enumerate(cfg.combos()):
        name = world_name(m, k)
        units = [u for u in vae_units(ctx.root, m, k) if "skipped" not in u]
        if not units:
            ctx.log(f"{name}: no world model (see train-world), not evaluated")
            out["combos"][name] = {"skipped": "no world model"}
            continue
        folder = ctx.dir / name
        if (folder / COMBO_DONE).exists():
            # an interrupted attempt of this same config already evaluated this combo (the partial
            # folder is kept only when config and inputs match), so a rerun picks up after it
            out["combos"][name] = read_record(folder / COMBO_DONE)
            ctx.log(f"{name} ({j + 1}/{len(cfg.combos())}): evaluated by the interrupted attempt, kept")
            continue
        ctx.log(f"{name} ({j + 1}/{len(cfg.combos())}): {len(units)} VAE seed(s)")
        records, per_seed = [], []
        for u in units:
            recs, seeds_u = _evaluate_unit(ctx, evaluation, m, k, u, folder)
            records += recs
            per_seed += seeds_u
        write_json(folder / "episodes.json", {"method": m, "masking": k, "seed": run_seed(cfg, "evaluate"),
                                              "records": records})
        summ = _combo_summary(ctx.task.group_key, evaluation, records, per_seed, units, median_seed(ctx.root, m),
                              e.iterations_mode)
        out["combos"][name] = summ
        write_json(folder / COMBO_DONE, summ)  # written last: the combo's marker of completion
        ctx.log(f"{name}: {json.dumps(summ, default=json_default)[:300]}")
    write_json(ctx.dir / "summary.json", out)
    return out


def _evaluate_unit(ctx: StageContext, evaluation, m: str, k: str, unit: Mapping, folder: Path):
    """``(records, per-world-seed summaries)`` of combo ``m`` / ``k`` on one VAE seed, every
    world-model seed of it; kept in ``folder/vae_seed_<seed>.json`` once complete, so an
    interrupted evaluation resumes after the last complete VAE seed."""
    name, s = world_name(m, k), unit["vae_seed"]
    done = folder / UNIT_DONE.format(s)
    if done.exists():
        rec = load_episodes(done)
        if not isinstance(rec.get("per_world_seed"), list):
            raise StageError(f"{done}: per_world_seed: expected a list; delete the file to evaluate VAE seed {s} again")
        ctx.log(f"{name} VAE seed {s}: evaluated by the interrupted attempt, kept")
        return rec["records"], rec["per_world_seed"]
    records, per_seed = [], []
    for ws in unit.get("world_seeds") or [{"seed_index": 0}]:
        w_i = int(ws["seed_index"])
        recs, replayed, extra = _run_policy(ctx, evaluation, m, k, w_i, s)
        recs = [{**r, "vae_seed": s, "world_seed": w_i} for r in recs]
        if replayed is not None:
            _check_replayed(ctx.cfg.evaluate.replay_from, name, w_i, recs, s, evaluation)
        per_seed.append({"vae_seed": s, "world_seed": w_i, **episode_summary(recs), **extra})
        records += recs
    folder.mkdir(parents=True, exist_ok=True)
    write_json(done, {"vae_seed": s, "records": records, "per_world_seed": per_seed})
    return records, per_seed


def _combo_summary(key, evaluation, records: Sequence[Mapping], per_seed: Sequence[Mapping], units, median,
                   mode: str) -> dict:
    """A combo's summary: pooled over every VAE seed and world model, per world model (``per_unit``),
    the median VAE's world models alone (``per_world_seed``, the paper's protocol), per group."""
    summ = episode_summary(records)
    summ["vae_seeds"] = [u["vae_seed"] for u in units]
    summ["world_seeds"] = len([p for p in per_seed if p["vae_seed"] == median]) or len(per_seed)
    summ["per_unit"] = list(per_seed)
    summ["per_world_seed"] = [p for p in per_seed if p["vae_seed"] == median] or list(per_seed)
    if len(units) > 1:
        summ["median_vae"] = episode_summary([r for r in records if r["vae_seed"] == median])
    if mode == "calibrate":
        summ["calibration"] = episode_summary([r for r in records if r.get("calibration")])
    if key is not None:
        summ["per_group"] = {"key": key, "groups": {
            f"{g:.2f}" if isinstance(g, float) else str(g): episode_summary(
                [r for r in records if abs(float(r[key]) - float(g)) < 1e-6])
            for g in evaluation.groups()}}
        summ["per_height"] = summ["per_group"]["groups"]  # the name earlier runs' summaries used
    return summ


def _run_policy(ctx: StageContext, evaluation, m: str, k: str, w_i: int, vae_seed: int):
    """``(records, replayed, extra)`` of one policy, VAE seed and world-model seed: every episode
    one at a time or ``parallel_episodes`` together, the counts as ``iterations_mode`` says (with
    ``calibrate``: budgeted calibration episodes first, ``extra`` the count they gave)."""
    cfg, e = ctx.cfg, ctx.cfg.evaluate
    name = world_name(m, k)
    seed = run_seed(cfg, "evaluate")  # every combo, VAE seed and world model faces the same episodes
    first, extra, cal, policy = 0, {}, [], None
    if e.iterations_mode == "calibrate":
        policy = make_policy(cfg, ctx.root, m, k, world_seed=w_i, vae_seed=vae_seed)
        cal = evaluation.run(policy, seed, first=0, count=e.calibration_episodes, progress=ctx.progress)
        cal = [{**r, "calibration": True} for r in cal]
        n = calibrated_iterations(cal, e.max_iterations)
        counts, replayed, first, extra = (lambda ep, t: n), None, len(cal), {"calibrated_iterations": n}
        ctx.log(f"{name} VAE seed {vae_seed} world seed {w_i}: {len(cal)} budgeted calibration episodes, "
                f"median {n} iterations per step")
        if first == evaluation.count:
            return cal, None, extra
    else:
        counts, replayed = iteration_counts(cfg, name, w_i, vae_seed)
    if e.parallel_episodes > 1:
        # After a calibration the count is all the clock decided: the episodes plan on the default
        # device (the CPU-constrained controller's count, the accelerator's speed).
        cpu = False if e.iterations_mode == "calibrate" else None
        batched = make_batched_policy(cfg, ctx.root, m, k, world_seed=w_i, cpu_constrained=cpu, vae_seed=vae_seed)
        recs = evaluation.run_parallel(batched, counts, seed, first=first, progress=ctx.progress,
                                       workers=e.env_workers)
    else:
        if policy is None:
            policy = make_policy(cfg, ctx.root, m, k, world_seed=w_i, vae_seed=vae_seed)
        policy = policy if counts is None else StepIterations(policy, counts, first)
        recs = evaluation.run(policy, seed, first=first, progress=ctx.progress)
    return cal + recs, replayed, extra


def _check_replayed(replay_from, name: str, world_seed: int, recs: Sequence[Mapping], vae_seed, evaluation) -> None:
    """The replay ran the recorded run's episodes (same targets / scenes, same count), not others."""
    path = Path(replay_from) / "evaluate" / name / "episodes.json"
    old = [r for r in load_episodes(path)["records"] if same_unit(r, world_seed, vae_seed)]
    if [evaluation.episode_key(r) for r in old] != [evaluation.episode_key(r) for r in recs]:
        raise StageError(f"evaluate.replay_from: {path} recorded other episodes (targets, trials or scenes) than "
                         f"this run's {name} world seed {world_seed}; a replay needs the same evaluate settings")
