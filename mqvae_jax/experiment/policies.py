"""How the evaluate stage assembles a policy and its iteration counts: the method's VAE (median or
any VAE seed of the closed loop) and a world model trained on it, the real-time CEM or its batched
form, and the CEM iterations per step that ``evaluate.iterations_mode`` asks for (the budget's,
fixed, replayed from a recorded run, or calibrated on budgeted episodes)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from mqvae_jax.experiment.artifacts import load_episodes, load_world_summary
from mqvae_jax.experiment.config import RunConfig
from mqvae_jax.experiment.errors import StageError
from mqvae_jax.experiment.layout import median_seed, vae_seed_dir, world_name, world_seed_dir
from mqvae_jax.plan.batched import BatchedLatentPolicy
from mqvae_jax.plan.policy import LatentCEMPolicy
from mqvae_jax.vae.io import load_vae
from mqvae_jax.world.model import load_world_model


def world_seeds(root, method: str, masking: str, vae_seed: int | None = None) -> list[dict]:
    """The world-model seeds that ``train-world`` wrote for ``method`` / ``masking`` on the median
    VAE (or VAE seed ``vae_seed``), from its summary; a run from before world-model seeds has seed
    0 only."""
    folder = vae_seed_dir(Path(root) / "train-world" / world_name(method, masking), vae_seed,
                          median_seed(root, method))
    summ = load_world_summary(folder / "summary.json") or {}
    if "skipped" in summ:
        return []
    return summ.get("world_seeds") or [{"seed_index": 0, "dir": "."}]


def vae_units(root, method: str, masking: str) -> list[dict]:
    """Every VAE seed ``train-world`` trained world models on for ``method`` / ``masking``:
    ``[{"vae_seed", "dir", "world_seeds" | "skipped"}]``, the median model first (a run from
    before ``evaluate.vae_seeds`` has the median only)."""
    folder = Path(root) / "train-world" / world_name(method, masking)
    summ = load_world_summary(folder / "summary.json") or {}
    if summ.get("vae_units"):
        return summ["vae_units"]
    if not summ and not (folder / "world_model.npz").exists():
        return []  # skipped by train-world (an empty mask) or never trained
    return [{"vae_seed": median_seed(root, method), "dir": ".", "world_seeds": world_seeds(root, method, masking)}]


def planner_budget_s(cfg: RunConfig) -> float:
    """Wall time the planner gets per control step: ``budget_s * budget_scale``."""
    return cfg.evaluate.budget_s * cfg.evaluate.budget_scale


def load_run_world_model(root, method: str, masking: str, world_seed: int = 0, vae_seed: int | None = None):
    """World-model seed ``world_seed`` of ``method`` / ``masking`` on the median VAE (or VAE seed
    ``vae_seed``) in a run folder (it carries the mask it was trained with); a seed
    ``train-world`` did not write is one clear error."""
    seeds = sorted(int(s["seed_index"]) for s in world_seeds(root, method, masking, vae_seed))
    if world_seed not in seeds:
        raise ValueError(f"world_seed: {world_seed} is not among the run's world-model seeds {seeds}")
    unit = vae_seed_dir(Path(root) / "train-world" / world_name(method, masking), vae_seed, median_seed(root, method))
    return load_world_model(world_seed_dir(unit, world_seed) / "world_model.npz")


def _policy_parts(root, method: str, masking: str, world_seed: int, vae_seed: int | None = None):
    """``(vae_model, vae_params, world_model)`` of a policy: the method's median VAE (or VAE seed
    ``vae_seed``) and the world model of ``world_seed`` trained on it (which carries the mask it
    was trained with)."""
    median = median_seed(root, method)
    seed = None if vae_seed is None or vae_seed == median else vae_seed
    model, params = load_vae(Path(root) / "train-vae" / method, seed=seed)
    return model, params, load_run_world_model(root, method, masking, world_seed, vae_seed)


def make_policy(cfg: RunConfig, root, method: str, masking: str, world_seed: int = 0, vae_seed: int | None = None):
    """The closed-loop policy of ``method`` / ``masking``: encoder -> (mask) -> real-time CEM
    on the learned world model (world-model seed ``world_seed`` on the median VAE or VAE seed
    ``vae_seed``; an ensemble, propagated and scored as ``evaluate.propagation`` /
    ``evaluate.disagreement_penalty`` say, when ``train-world`` trained one)."""
    e = cfg.evaluate
    return LatentCEMPolicy(*_policy_parts(root, method, masking, world_seed, vae_seed), e.cem(),
                           budget_s=planner_budget_s(cfg), cpu_constrained=e.cpu_constrained,
                           propagation=e.propagation, disagreement_penalty=e.disagreement_penalty,
                           plan_devices=e.plan_devices)


def make_batched_policy(cfg: RunConfig, root, method: str, masking: str, world_seed: int = 0,
                        cpu_constrained: bool | None = None, vae_seed: int | None = None):
    """:func:`make_policy` for ``evaluate.parallel_episodes`` episodes at once
    (:class:`~mqvae_jax.plan.batched.BatchedLatentPolicy`: same encoder, mask, rollout and CEM
    per episode; the iteration counts are given, see ``evaluate.iterations_mode``).
    ``cpu_constrained``: None for ``evaluate.cpu_constrained``."""
    e = cfg.evaluate
    return BatchedLatentPolicy(*_policy_parts(root, method, masking, world_seed, vae_seed), e.cem(),
                               batch=e.parallel_episodes,
                               cpu_constrained=e.cpu_constrained if cpu_constrained is None else cpu_constrained,
                               propagation=e.propagation, disagreement_penalty=e.disagreement_penalty)


class StepIterations:
    """A policy whose CEM runs a given number of iterations at each step, not the budget's:
    ``counts(episode, step)`` for the ``first + i``-th episode at its ``i``-th :meth:`reset` since
    construction (the order the task's evaluation runs its episodes in)."""

    def __init__(self, policy, counts: Callable[[int, int], int], first: int = 0):
        self.policy, self.counts = policy, counts
        self.episode, self.step = first - 1, 0

    def reset(self):
        self.policy.reset()
        self.episode, self.step = self.episode + 1, 0

    def __call__(self, img, vec):
        n = self.counts(self.episode, self.step)
        self.step += 1
        return self.policy(img, vec, iterations=n)


def same_unit(r: Mapping, world_seed: int, vae_seed: int | None) -> bool:
    """Record ``r`` belongs to world-model seed ``world_seed`` on VAE seed ``vae_seed`` (a record
    without a VAE seed is the median model's, as every run before ``evaluate.vae_seeds``)."""
    return int(r.get("world_seed", 0)) == world_seed and (vae_seed is None or r.get("vae_seed", vae_seed) == vae_seed)


def replay_counts(replay_from, name: str, world_seed: int, vae_seed: int | None = None) -> list[list[int]]:
    """Per episode, the per-step CEM iteration counts that run ``replay_from`` recorded for
    combo ``name``, world-model seed ``world_seed`` and VAE seed ``vae_seed``, in episode order."""
    path = Path(replay_from) / "evaluate" / name / "episodes.json"
    if not path.is_file():
        raise StageError(f"evaluate.replay_from: {path} does not exist (combo {name} was not evaluated there)")
    recs = [r for r in load_episodes(path)["records"] if same_unit(r, world_seed, vae_seed)]
    if any(not r.get("iterations") for r in recs):
        raise StageError(f"evaluate.replay_from: {path} holds episodes without per-step iterations "
                         "(recorded before they were kept); rerun its evaluate stage")
    return [[int(n) for n in r["iterations"]] for r in recs]


def iteration_counts(cfg: RunConfig, name: str, world_seed: int, vae_seed: int | None = None):
    """``(counts(episode, step) -> int, replayed)`` of ``evaluate.iterations_mode`` fixed or
    replay (``replayed``: the recorded counts, or None); ``(None, None)`` for the budget."""
    e = cfg.evaluate
    if e.iterations_mode == "fixed":
        return (lambda ep, t: e.fixed_iterations), None
    if e.iterations_mode == "replay":
        counts = replay_counts(e.replay_from, name, world_seed, vae_seed)

        def at(ep, t):
            if ep >= len(counts) or t >= len(counts[ep]):
                raise StageError(f"evaluate.replay_from: {name} world seed {world_seed} episode {ep} step {t} "
                                 f"was not recorded there; the replayed run differs from this one (its world model, "
                                 f"seed, targets or platform)")
            return counts[ep][t]

        return at, counts
    return None, None


def calibrated_iterations(records: Sequence[Mapping], max_iterations: int) -> int:
    """The fixed count that ``iterations_mode=calibrate`` gives the episodes after the budgeted
    calibration ``records``: the median of their per-step counts, rounded half up, in
    ``[1, max_iterations]``."""
    its = [int(n) for r in records for n in r["iterations"]]
    return int(min(max(np.floor(np.median(its) + 0.5), 1), max_iterations))
