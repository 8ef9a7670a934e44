"""Closed-loop evaluation on stretch-reach (paper: 5 trials for each object height 0.2, 0.3, 0.4 m).

Episodes run step by step in Python, because the policy (the real-time CEM) plans between steps;
the env's reset and step are jitted once per :func:`evaluate` call.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from .env import STEP_KEY, StretchReach


def episode_key(seed: int, height_index: int, trial: int) -> jax.Array:
    """The reset key of trial ``trial`` at the ``height_index``-th object height of an
    :func:`evaluate` call with ``seed`` (so other tools can replay exactly its episodes)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), height_index), trial)


def evaluate(policy, target_heights=(0.2, 0.3, 0.4), trials: int = 5, seed: int = 0, progress: bool = True,
             env: StretchReach | None = None, env_options: dict | None = None) -> list[dict]:
    """Run ``trials`` episodes per object height from the home pose; one record per episode.

    Args:
      policy: object with ``reset()`` and ``__call__(img uint8 [64, 64, 3], vec float32 [4]) -> (action [2], info)``;
        ``info`` may hold ``"iterations"`` (CEM iterations used at that step).
      target_heights: object heights (m), each in the env's ``target_z_range``.
      trials, seed: episodes per height; trial keys derive from ``seed`` (same seed, same episodes).
      env / env_options: the env to use (default ``StretchReach(**env_options)``, home start).
    Returns:
      list of dicts: ``target_z, trial, steps, success, mean_reward, total_reward, rewards,
      iterations`` (per step; empty when the policy reports none), ``mean_iterations`` (None
      then), ``final_distance`` (m, tip to target point in the y-z plane, after the last step),
      ``seconds``.
    """
    if trials < 1:
        raise ValueError(f"trials: must be >= 1, got {trials}")
    if env is None:
        env = StretchReach(**(env_options or {}))
    lo, hi = env.options["target_z_range"]
    for h in target_heights:
        if not lo <= float(h) <= hi:
            raise ValueError(f"target_heights: {h} lies outside the env's target_z_range [{lo}, {hi}]")
    reset = env.jit_reset_with_target
    step = env.jit_step
    jobs = [(i, float(h), t) for i, h in enumerate(target_heights) for t in range(trials)]
    it = jobs
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(jobs, desc="evaluate stretch-reach", unit="episode")
    records = []
    for hi_idx, h, trial in it:
        state = reset(episode_key(seed, hi_idx, trial), h)
        policy.reset()
        rewards, iters = [], []
        t0 = time.time()
        while True:
            img, vec = env.observation(state)
            action, info = policy(np.asarray(img), np.asarray(vec))
            if info and "iterations" in info:
                iters.append(int(info["iterations"]))
            state = step(state, np.asarray(action, np.float32))
            rewards.append(float(state.reward))
            if float(state.done) > 0:
                break
        records.append({
            "target_z": h, "trial": trial, "steps": int(state.info[STEP_KEY]),
            "success": bool(float(state.info["success"]) > 0), "mean_reward": float(np.mean(rewards)),
            "total_reward": float(np.sum(rewards)), "rewards": rewards,
            "mean_iterations": float(np.mean(iters)) if iters else None, "iterations": iters,
            "final_distance": float(state.metrics["distance"]), "seconds": time.time() - t0,
        })
    return records


class FeedbackPolicy:
    """The collection controller as an evaluation policy (it reads the true target: an upper bound)."""

    def __init__(self, env: StretchReach):
        self.env = env
        self.target = None

    def reset(self):
        pass

    def set_target(self, target_yz):
        self.target = np.asarray(target_yz, np.float32)

    def __call__(self, img, vec):
        from .env import feedback_action

        if self.target is None:
            raise ValueError("FeedbackPolicy: call set_target((y, z)) before use")
        return np.asarray(feedback_action(vec, self.target, v_max=self.env.options["v_max"])), {}
