"""The ``evaluate`` stage: every policy in closed loop, once per world-model seed, on the same
targets / scenes; iteration counts budgeted (the paper), fixed or replayed from a recorded run."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import json

import numpy as np

from mqvae_jax.experiment.config import ConfigError, RunConfig, run_seed
from mqvae_jax.experiment.layout import json_default, read_json, world_name, world_seed_dir, write_json
from mqvae_jax.experiment.context import StageContext, StageError, task_module


def cem_config_for(cfg: RunConfig):
    from mqvae_jax.plan.cem import CEMConfig

    e = cfg.evaluate
    return CEMConfig(horizon=e.horizon, max_iterations=e.max_iterations, action_dim=2, action_low=-1.0,
                     action_high=1.0, num_candidates=e.num_candidates, elite_ratio=e.elite_ratio,
                     smoothing=e.smoothing, init_std=e.init_std)


def world_seeds(root, method: str, masking: str) -> list[dict]:
    """The world-model seeds that ``train-world`` wrote for ``method`` / ``masking`` (from its
    summary; a run from before world-model seeds has seed 0 only)."""
    folder = Path(root) / "train-world" / world_name(method, masking)
    summ = read_json(folder / "summary.json") if (folder / "summary.json").exists() else {}
    return summ.get("world_seeds") or [{"seed_index": 0, "dir": "."}]


def planner_budget_s(cfg: RunConfig) -> float:
    """Wall time the planner gets per control step: ``budget_s * budget_scale``."""
    return cfg.evaluate.budget_s * cfg.evaluate.budget_scale


def load_run_world_model(root, method: str, masking: str, world_seed: int = 0):
    """World-model seed ``world_seed`` of ``method`` / ``masking`` in a run folder (it carries
    the mask it was trained with); a seed ``train-world`` did not write is one clear error."""
    from mqvae_jax.world import load_world_model

    seeds = sorted(int(s["seed_index"]) for s in world_seeds(root, method, masking))
    if world_seed not in seeds:
        raise ValueError(f"world_seed: {world_seed} is not among the run's world-model seeds {seeds}")
    folder = world_seed_dir(Path(root) / "train-world" / world_name(method, masking), world_seed)
    return load_world_model(folder / "world_model.npz")


def _policy_parts(root, method: str, masking: str, world_seed: int):
    """``(vae_model, vae_params, world_model)`` of a policy: the method's VAE and the world model
    of ``world_seed`` (which carries the mask it was trained with)."""
    from mqvae_jax import vae as train_mod

    model, params = train_mod.load_vae(Path(root) / "train-vae" / method)
    return model, params, load_run_world_model(root, method, masking, world_seed)


def make_policy(cfg: RunConfig, root, method: str, masking: str, world_seed: int = 0):
    """The closed-loop policy of ``method`` / ``masking``: encoder -> (mask) -> real-time CEM
    on the learned world model (world-model seed ``world_seed``; an ensemble, propagated and
    scored as ``evaluate.propagation`` / ``evaluate.disagreement_penalty`` say, when
    ``train-world`` trained one)."""
    from mqvae_jax.plan.policy import LatentCEMPolicy

    e = cfg.evaluate
    return LatentCEMPolicy(*_policy_parts(root, method, masking, world_seed), cem_config_for(cfg),
                           budget_s=planner_budget_s(cfg), cpu_constrained=e.cpu_constrained,
                           propagation=e.propagation, disagreement_penalty=e.disagreement_penalty,
                           plan_devices=e.plan_devices)


def make_batched_policy(cfg: RunConfig, root, method: str, masking: str, world_seed: int = 0,
                        cpu_constrained: bool | None = None):
    """:func:`make_policy` for ``evaluate.parallel_episodes`` episodes at once
    (:class:`~mqvae_jax.plan.batched.BatchedLatentPolicy`: same encoder, mask, rollout and CEM
    per episode; the iteration counts are given, see ``evaluate.iterations_mode``).
    ``cpu_constrained``: None for ``evaluate.cpu_constrained``."""
    from mqvae_jax.plan.batched import BatchedLatentPolicy

    e = cfg.evaluate
    return BatchedLatentPolicy(*_policy_parts(root, method, masking, world_seed), cem_config_for(cfg),
                               batch=e.parallel_episodes,
                               cpu_constrained=e.cpu_constrained if cpu_constrained is None else cpu_constrained,
                               propagation=e.propagation, disagreement_penalty=e.disagreement_penalty)


class StepIterations:
    """A policy whose CEM runs a given number of iterations at each step, not the budget's:
    ``counts[episode][step]`` for the ``episode``-th :meth:`reset` since construction (the
    order the task's ``evaluate`` runs its episodes in). ``counts`` is a callable
    ``(episode, step) -> int``."""

    def __init__(self, policy, counts: Callable[[int, int], int]):
        self.policy, self.counts = policy, counts
        self.episode, self.step = -1, 0

    def reset(self):
        self.policy.reset()
        self.episode, self.step = self.episode + 1, 0

    def __call__(self, img, vec):
        n = self.counts(self.episode, self.step)
        self.step += 1
        return self.policy(img, vec, iterations=n)


def _episode_key(r: Mapping) -> tuple:
    """What identifies one evaluation episode across runs: world seed and target + trial
    (stretch-reach) or scene seed (highway)."""
    if "target_z" in r:
        return (int(r.get("world_seed", 0)), round(float(r["target_z"]), 6), int(r["trial"]))
    return (int(r.get("world_seed", 0)), int(r["seed"]))


def replay_counts(replay_from, name: str, world_seed: int) -> list[list[int]]:
    """Per episode, the per-step CEM iteration counts that run ``replay_from`` recorded for
    combo ``name`` and world-model seed ``world_seed``, in episode order."""
    path = Path(replay_from) / "evaluate" / name / "episodes.json"
    if not path.is_file():
        raise StageError(f"evaluate.replay_from: {path} does not exist (combo {name} was not evaluated there)")
    recs = [r for r in read_json(path)["records"] if int(r.get("world_seed", 0)) == world_seed]
    if any(not r.get("iterations") for r in recs):
        raise StageError(f"evaluate.replay_from: {path} holds episodes without per-step iterations "
                         "(recorded before they were kept); rerun its evaluate stage")
    return [[int(n) for n in r["iterations"]] for r in recs]


def iteration_counts(cfg: RunConfig, name: str, world_seed: int):
    """``(counts(episode, step) -> int, replayed)`` of ``evaluate.iterations_mode`` fixed or
    replay (``replayed``: the recorded counts, or None); ``(None, None)`` for the budget."""
    e = cfg.evaluate
    if e.iterations_mode == "fixed":
        return (lambda ep, t: e.fixed_iterations), None
    if e.iterations_mode == "replay":
        counts = replay_counts(e.replay_from, name, world_seed)

        def at(ep, t):
            if ep >= len(counts) or t >= len(counts[ep]):
                raise StageError(f"evaluate.replay_from: {name} world seed {world_seed} episode {ep} step {t} "
                                 f"was not recorded there; the replayed run differs from this one (its world model, "
                                 f"seed, targets or platform)")
            return counts[ep][t]

        return at, counts
    return None, None


def _iteration_policy(cfg: RunConfig, policy, name: str, world_seed: int):
    """``policy`` as ``evaluate.iterations_mode`` asks: budgeted, fixed or replayed counts;
    the replayed episodes (or None) come back too, for checking what was replayed."""
    at, replayed = iteration_counts(cfg, name, world_seed)
    return (policy, None) if at is None else (StepIterations(policy, at), replayed)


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


def normalize_record(r: Mapping) -> dict:
    """One episode record in the pipeline's vocabulary, whatever the task module called it:
    ``steps``, ``total_reward``, ``mean_reward``, ``mean_iterations``, ``success`` (reached
    the target / survived every step) and ``target_z`` (stretch-reach)."""
    out = dict(r)
    steps = int(r["steps"])
    total = r.get("total_reward", r.get("reward"))
    if isinstance(total, (list, tuple)):
        total = float(np.sum(total))
    rewards = r.get("rewards")
    if total is None and rewards is not None:
        total = float(np.sum(rewards))
    out["total_reward"] = None if total is None else float(total)
    if r.get("mean_reward") is None and out["total_reward"] is not None:
        out["mean_reward"] = out["total_reward"] / max(steps, 1)
    it = r.get("mean_iterations")
    if it is None and r.get("iterations"):
        it = float(np.mean(r["iterations"]))
    out["mean_iterations"] = None if it is None else float(it)
    if "success" not in r and "survived" in r:
        out["success"] = bool(r["survived"])
    out["steps"] = steps
    return out


def episode_summary(records: Sequence[Mapping]) -> dict:
    """Means over episodes (``records`` normalised by :func:`normalize_record`)."""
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


# A combo's summary, written after its episodes: its presence says the combo is complete.
COMBO_DONE = "combo_summary.json"


def stage_evaluate(ctx: StageContext) -> dict:
    import jax

    from mqvae_jax.plan.policy import plan_devices_of

    cfg, e = ctx.cfg, ctx.cfg.evaluate
    try:  # before any episode: a split the backend cannot give fails at once, in one line
        plan_devices_of(e.plan_devices, e.cpu_constrained)
    except ValueError as err:
        raise ConfigError("evaluate.plan_devices", str(err).split(": ", 1)[-1]) from None
    env = task_module(cfg.task)
    done_worlds = {p.name for p in (ctx.path("train-world")).iterdir() if (p / "world_model.npz").exists()}
    # One env for every combo (its jitted step compiles once).
    # the evaluation renders with the collection's camera, so the policy sees the images it was trained on
    sim = env.StretchReach(max_steps=e.max_steps, **cfg.collect.env_options()) if cfg.task == "stretch-reach" else None
    out = {"mode": "cpu-constrained" if e.cpu_constrained else f"native ({jax.default_backend()})",
           "budget_s": e.budget_s, "budget_scale": e.budget_scale, "planner_budget_s": planner_budget_s(cfg),
           "backend": jax.default_backend(), "iterations_mode": e.iterations_mode,
           "fixed_iterations": e.fixed_iterations if e.iterations_mode == "fixed" else None,
           "replay_from": str(Path(e.replay_from).resolve()) if e.iterations_mode == "replay" else None,
           "parallel_episodes": e.parallel_episodes, "plan_devices": e.plan_devices,
           "calibration_episodes": e.calibration_episodes if e.iterations_mode == "calibrate" else None, "combos": {}}
    if cfg.world.ensemble_size > 1:
        out["ensemble"] = {"ensemble_size": cfg.world.ensemble_size, "propagation": e.propagation,
                           "disagreement_penalty": e.disagreement_penalty}
    for j, (m, k) in enumerate(cfg.combos()):
        name = world_name(m, k)
        if name not in done_worlds:
            ctx.log(f"{name}: no world model (see train-world), not evaluated")
            out["combos"][name] = {"skipped": "no world model"}
            continue
        folder = ctx.dir / name
        if (folder / COMBO_DONE).exists():
            # an interrupted attempt of this same config already evaluated this combo (the partial
            # folder is kept only when config and inputs match), so a rerun picks up after it
            out["combos"][name] = read_json(folder / COMBO_DONE)
            ctx.log(f"{name} ({j + 1}/{len(cfg.combos())}): evaluated by the interrupted attempt, kept")
            continue
        ctx.log(f"{name} ({j + 1}/{len(cfg.combos())})")
        # One seed for every combo and world model: all of them face the same targets / scenes.
        seed = run_seed(cfg, "evaluate")
        records, per_seed = [], []
        for ws in world_seeds(ctx.root, m, k):
            w_i = int(ws["seed_index"])
            extra = {}
            if cfg.task == "stretch-reach":
                policy, replayed = _iteration_policy(cfg, make_policy(cfg, ctx.root, m, k, world_seed=w_i), name, w_i)
                recs = env.evaluate(policy, target_heights=tuple(e.target_heights), trials=e.trials, seed=seed,
                                    progress=ctx.progress, env=sim)
            else:
                recs, replayed, extra = _highway_records(ctx, env, m, k, w_i, seed)
            recs = [{**normalize_record(r), "world_seed": w_i} for r in recs]
            if replayed is not None:
                _check_replayed(cfg.evaluate.replay_from, name, w_i, recs)
            per_seed.append({"world_seed": w_i, **episode_summary(recs), **extra})
            records += recs
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "episodes.json", {"method": m, "masking": k, "seed": seed, "records": records})
        summ = episode_summary(records)
        summ["world_seeds"] = len(per_seed)
        summ["per_world_seed"] = per_seed
        if e.iterations_mode == "calibrate":
            summ["calibration"] = episode_summary([r for r in records if r.get("calibration")])
        if cfg.task == "stretch-reach":
            summ["per_height"] = {
                f"{h:.2f}": episode_summary([r for r in records if abs(float(r["target_z"]) - h) < 1e-6])
                for h in e.target_heights}
        out["combos"][name] = summ
        write_json(folder / COMBO_DONE, summ)  # written last: the combo's marker of completion
        ctx.log(f"{name}: {json.dumps(summ, default=json_default)[:300]}")
    write_json(ctx.dir / "summary.json", out)
    return out


def calibrated_iterations(records: Sequence[Mapping], max_iterations: int) -> int:
    """The fixed count that ``iterations_mode=calibrate`` gives the episodes after the budgeted
    calibration ``records``: the median of their per-step counts, rounded half up, in
    ``[1, max_iterations]``."""
    its = [int(n) for r in records for n in r["iterations"]]
    return int(min(max(np.floor(np.median(its) + 0.5), 1), max_iterations))


def _highway_records(ctx: StageContext, env, m: str, k: str, w_i: int, seed: int):
    """``(records, replayed, extra)`` of one highway policy and world-model seed: one episode at
    a time or ``parallel_episodes`` together, the counts as ``iterations_mode`` says (with
    ``calibrate``: budgeted calibration episodes first, ``extra`` the count they gave)."""
    cfg, e = ctx.cfg, ctx.cfg.evaluate
    name = world_name(m, k)
    first, extra, cal = 0, {}, []
    if e.iterations_mode == "calibrate":
        policy = make_policy(cfg, ctx.root, m, k, world_seed=w_i)
        cal = env.evaluate(policy, episodes=e.calibration_episodes, seed=seed, max_steps=e.max_steps,
                           progress=ctx.progress)
        cal = [{**r, "calibration": True} for r in cal]
        n = calibrated_iterations(cal, e.max_iterations)
        counts, replayed, first, extra = (lambda ep, t: n), None, len(cal), {"calibrated_iterations": n}
        ctx.log(f"{name} world seed {w_i}: {len(cal)} budgeted calibration episodes, median {n} iterations per step")
        if first == e.episodes:
            return cal, None, extra
    else:
        counts, replayed = iteration_counts(cfg, name, w_i)
    if e.parallel_episodes > 1:
        # After a calibration the count is all the clock decided: the episodes plan on the default
        # device (the CPU-constrained controller's count, the accelerator's speed).
        cpu = False if e.iterations_mode == "calibrate" else None
        recs = env.evaluate_parallel(make_batched_policy(cfg, ctx.root, m, k, world_seed=w_i, cpu_constrained=cpu),
                                     e.episodes - first,
                                     counts, seed=seed, max_steps=e.max_steps, workers=e.env_workers,
                                     progress=ctx.progress, first=first)
    else:
        if not cal:
            policy = make_policy(cfg, ctx.root, m, k, world_seed=w_i)
        policy = policy if counts is None else StepIterations(policy, counts)
        recs = env.evaluate(policy, episodes=e.episodes - first, seed=seed, max_steps=e.max_steps,
                            progress=ctx.progress, first=first)
    return cal + recs, replayed, extra


def _check_replayed(replay_from, name: str, world_seed: int, recs: Sequence[Mapping]) -> None:
    """The replay ran the recorded run's episodes (same targets / scenes, same count), not others."""
    path = Path(replay_from) / "evaluate" / name / "episodes.json"
    old = [r for r in read_json(path)["records"] if int(r.get("world_seed", 0)) == world_seed]
    if [_episode_key(r) for r in old] != [_episode_key(r) for r in recs]:
        raise StageError(f"evaluate.replay_from: {path} recorded other episodes (targets, trials or scenes) than "
                         f"this run's {name} world seed {world_seed}; a replay needs the same evaluate settings")


