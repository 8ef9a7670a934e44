"""Closed-loop evaluation on stretch-reach (paper: 5 trials for each object height 0.2, 0.3, 0.4 m).

Episodes run step by step in Python, because the policy (the real-time CEM) plans between steps;
the env's reset and step are jitted once per :func:`evaluate` call. :func:`evaluate_parallel` runs
the same trials with many in flight: the env vmapped over slots and one batched plan per step.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .env import STEP_KEY, StretchReach, feedback_action


def episode_key(seed: int, height_index: int, trial: int) -> jax.Array:
    """The reset key of trial ``trial`` at the ``height_index``-th object height of an
    :func:`evaluate` call with ``seed`` (so other tools can replay exactly its episodes)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), height_index), trial)


def evaluate(policy, target_heights=(0.2, 0.3, 0.4), trials: int = 5, seed: int = 0, progress: bool = True,
             env: StretchReach | None = None, env_options: dict | None = None, first: int = 0,
             count: int | None = None) -> list[dict]:
    """Run ``trials`` episodes per object height from the home pose; one record per episode.
    ``first`` / ``count``: only episodes ``first .. first + count - 1`` of that order (all by default).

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
    if env is None:
        env = StretchReach(**(env_options or {}))
    jobs = _jobs(env, target_heights, trials, first, count)
    reset = env.jit_reset_with_target
    step = env.jit_step
    it = jobs
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm

        it = tqdm(jobs, desc="evaluate stretch-reach", unit="episode")
    records = []
    for episode, hi_idx, h, trial in it:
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
            "episode": episode, "target_z": h, "trial": trial, "steps": int(state.info[STEP_KEY]),
            "success": bool(float(state.info["success"]) > 0), "mean_reward": float(np.mean(rewards)),
            "total_reward": float(np.sum(rewards)), "rewards": rewards,
            "mean_iterations": float(np.mean(iters)) if iters else None, "iterations": iters,
            "final_distance": float(state.metrics["distance"]), "seconds": time.time() - t0,
        })
    return records


def _jobs(env: StretchReach, target_heights, trials: int, first: int = 0,
          count: int | None = None) -> list[tuple[int, int, float, int]]:
    """``(episode, height index, height, trial)`` of episodes ``first .. first + count - 1`` in
    :func:`evaluate`'s order (the heights in turn, ``trials`` each)."""
    if trials < 1:
        raise ValueError(f"trials: must be >= 1, got {trials}")
    lo, hi = env.options["target_z_range"]
    for h in target_heights:
        if not lo <= float(h) <= hi:
            raise ValueError(f"target_heights: {h} lies outside the env's target_z_range [{lo}, {hi}]")
    jobs = [(i, float(h), t) for i, h in enumerate(target_heights) for t in range(trials)]
    stop = len(jobs) if count is None else first + count
    return [(e, *jobs[e]) for e in range(first, min(stop, len(jobs)))]


class _Slots:
    """``B`` episodes of ``env`` in flight as one batched state: reset some slots, step all."""

    def __init__(self, env: StretchReach, batch: int):
        self.env, self.batch = env, batch
        self._reset = jax.jit(jax.vmap(env.reset_with_target))
        self._step = jax.jit(jax.vmap(env.step))
        self._splice = jax.jit(lambda old, new, pick: jax.tree.map(
            lambda o, n: jnp.where(pick.reshape((-1,) + (1,) * (o.ndim - 1)), n, o), old, new))
        self.state = None

    def reset(self, slots: dict[int, tuple[jax.Array, float]]) -> None:
        """Slot ``b`` starts the episode of ``slots[b] = (key, height)``; the others keep their state."""
        keys = jnp.stack([slots[b][0] if b in slots else jax.random.PRNGKey(0) for b in range(self.batch)])
        heights = jnp.asarray([slots.get(b, (None, 0.3))[1] for b in range(self.batch)], jnp.float32)
        fresh = self._reset(keys, heights)
        pick = jnp.asarray([b in slots for b in range(self.batch)])
        self.state = fresh if self.state is None else self._splice(self.state, fresh, pick)

    def step(self, actions) -> None:
        self.state = self._step(self.state, jnp.asarray(actions, jnp.float32))


def evaluate_parallel(policy, counts, target_heights=(0.2, 0.3, 0.4), trials: int = 5, seed: int = 0,
                      progress: bool = True, env: StretchReach | None = None,
                      env_options: dict | None = None, first: int = 0, count: int | None = None) -> list[dict]:
    """:func:`evaluate` with ``policy.batch`` trials in flight and one batched plan per step.

    ``policy``: ``batch``, ``reset(slot)`` and ``act(imgs [B], vecs [B], counts [B]) -> (actions [B, 2],
    info)`` (:class:`mqvae_jax.plan.batched.BatchedLatentPolicy`). ``counts(episode, step)`` is the CEM
    iteration count of that step of the ``episode``-th trial in :func:`evaluate`'s order (a batch has
    no per-trial clock, so the counts are given). Every trial has :func:`evaluate`'s reset key, starts
    in the first free slot, and its record is :func:`evaluate`'s (``seconds``: the trial's wall time
    in the batch); records come back in :func:`evaluate`'s order. ``first`` / ``count``: as :func:`evaluate`'s.
    """
    if env is None:
        env = StretchReach(**(env_options or {}))
    jobs = _jobs(env, target_heights, trials, first, count)
    B = int(policy.batch)
    slots = _Slots(env, B)
    slot_job: list[int | None] = [None] * B
    track: list[dict | None] = [None] * B
    records: dict[int, dict] = {}
    upcoming = iter(range(len(jobs)))
    bar = None
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"evaluate stretch-reach x{B}", unit="episode")

    def start(free):
        starting = {}
        for b in free:
            i = next(upcoming, None)
            if i is None:
                break
            _, hi_idx, h, trial = jobs[i]
            starting[b] = (episode_key(seed, hi_idx, trial), h)
            slot_job[b], track[b] = i, {"rewards": [], "iterations": [], "t0": time.time()}
            policy.reset(b)
        if starting:
            slots.reset(starting)

    start(range(B))
    try:
        while any(j is not None for j in slot_job):
            active = [b for b in range(B) if slot_job[b] is not None]
            c = np.zeros(B, np.int32)
            for b in active:
                c[b] = int(counts(jobs[slot_job[b]][0], len(track[b]["iterations"])))
            img, vec = env.observation(slots.state)
            actions, _ = policy.act(np.asarray(img), np.asarray(vec), c)
            slots.step(np.asarray(actions, np.float32))
            st = jax.device_get(slots.state)
            ended = []
            for b in active:
                track[b]["iterations"].append(int(c[b]))
                track[b]["rewards"].append(float(st.reward[b]))
                if float(st.done[b]) > 0:
                    records[slot_job[b]] = _record(jobs[slot_job[b]], st, b, track[b])
                    slot_job[b] = track[b] = None
                    ended.append(b)
                    if bar is not None:
                        bar.update(1)
            if ended:
                start(ended)
    finally:
        if bar is not None:
            bar.close()
    return [records[i] for i in range(len(jobs))]


def _record(job, st, b: int, track: dict) -> dict:
    """:func:`evaluate`'s record of the trial in slot ``b`` of the batched state ``st``."""
    episode, _, h, trial = job
    rewards, iters = track["rewards"], track["iterations"]
    return {"episode": episode, "target_z": h, "trial": trial, "steps": int(st.info[STEP_KEY][b]),
            "success": bool(float(st.info["success"][b]) > 0), "mean_reward": float(np.mean(rewards)),
            "total_reward": float(np.sum(rewards)), "rewards": rewards,
            "mean_iterations": float(np.mean(iters)) if iters else None, "iterations": iters,
            "final_distance": float(st.metrics["distance"][b]), "seconds": time.time() - track["t0"]}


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
        if self.target is None:
            raise ValueError("FeedbackPolicy: call set_target((y, z)) before use")
        return np.asarray(feedback_action(vec, self.target, v_max=self.env.options["v_max"])), {}
