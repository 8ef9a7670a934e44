"""Closed-loop evaluation on highway-env.

Each control step the policy receives the rendered observation (``img`` uint8 [64, 64, 3],
``vec`` float32 [2]) and returns ``(action, info)``; the learned controllers of the
pipeline encode ``img``/``vec`` with the trained VAE, mask the latent and plan with the
real-time CEM (K = 10,000, H = 10, up to 10 iterations, 0.1 s). This module only runs the
episodes and records, per episode: the steps survived (at most ``max_steps``), the total
reward, whether it ended by a crash or by leaving the road, and, when the policy reports
them, the CEM iterations and planning time of every step.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from envs.highway.adapter import MAX_STEPS, VEHICLES_COUNT, episode_seed, make_env
from envs.highway.vector import EnvWorkers


def run_episode(env, policy, seed: int, max_steps: int = MAX_STEPS) -> dict:
    """One episode of ``policy`` on ``env`` (a HighwayAdapter) from simulator seed ``seed``."""
    obs = env.reset(seed)
    policy.reset()
    total, steps, iters, elapsed = 0.0, 0, [], []
    crashed = offroad = False
    t0 = time.perf_counter()
    while steps < max_steps:
        action, info = policy(obs["img"], obs["vec"])
        info = info or {}
        if "iterations" in info:
            iters.append(int(info["iterations"]))
        if "elapsed_s" in info:
            elapsed.append(float(info["elapsed_s"]))
        obs, reward, terminated, truncated, step_info = env.step(action)
        total += reward
        steps += 1
        if terminated:
            crashed, offroad = step_info["crashed"], step_info["offroad"]
            break
        if truncated:
            break
    return {
        "seed": int(seed), "steps": steps, "reward": float(total), "crashed": bool(crashed),
        "offroad": bool(offroad and not crashed), "survived": steps >= max_steps,
        "iterations": iters, "plan_elapsed_s": elapsed, "wall_s": time.perf_counter() - t0,
    }


def _check_episodes(episodes: int, max_steps: int) -> None:
    """The arguments :func:`evaluate` and :func:`evaluate_parallel` share."""
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    if not 1 <= max_steps:
        raise ValueError(f"max_steps: must be >= 1, got {max_steps}")


def evaluate(policy, episodes: int, seed: int = 0, max_steps: int = MAX_STEPS, progress: bool = True,
             env=None, vehicles_count: int = VEHICLES_COUNT, first: int = 0) -> list[dict]:
    """Run ``episodes`` episodes, ``first .. first + episodes - 1``; returns one record per
    episode (see :func:`run_episode`).

    Episode ``i`` uses simulator seed ``episode_seed(seed, "eval", i)``, so every method is
    evaluated on the same scenes, none of them seen in the collected data.
    ``policy`` has ``reset()`` and ``__call__(img, vec) -> (action, info)``.
    """
    _check_episodes(episodes, max_steps)
    own = env is None
    env = env if env is not None else make_env(vehicles_count=vehicles_count, max_steps=max_steps)
    if env.max_steps < max_steps:
        raise ValueError(f"max_steps: env allows {env.max_steps} steps, fewer than max_steps={max_steps}")
    records = []
    bar = None
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc="highway eval", unit="ep")
    try:
        for i in range(first, first + episodes):
            rec = run_episode(env, policy, episode_seed(seed, "eval", i), max_steps)
            rec["episode"] = i
            records.append(rec)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(steps=rec["steps"], mean=f"{np.mean([r['steps'] for r in records]):.1f}")
    finally:
        if bar is not None:
            bar.close()
        if own:
            env.close()
    return records


class _LocalEnvs:
    """``n`` simulators in this process (``envs_reset`` / ``envs_step`` as the workers do)."""

    def __init__(self, n: int, env_kwargs: dict):
        self.envs = [make_env(**env_kwargs) for _ in range(n)]

    def reset(self, jobs):
        return [self.envs[b].reset(seed) for b, seed in jobs]

    def step(self, jobs):
        return [self.envs[b].step(a) for b, a in jobs]

    def close(self):
        for e in self.envs:
            e.close()


class _WorkerEnvs:
    """``n`` simulators spread over ``workers`` processes (:class:`envs.highway.vector.EnvWorkers`):
    slot ``b`` is env ``b % per`` of worker ``b // per``; one message per worker and call."""

    def __init__(self, n: int, workers: int, env_kwargs: dict):
        workers = min(workers, n)
        self.per = -(-n // workers)
        self.w = EnvWorkers(-(-n // self.per), env_kwargs, None, VEHICLES_COUNT, envs_per_worker=self.per)

    def _run(self, cmd, jobs):
        by_worker: dict[int, list] = {}
        for b, x in jobs:
            by_worker.setdefault(b // self.per, []).append((b % self.per, x))
        for i, js in by_worker.items():
            self.w.send(i, cmd, js)
        out = {i: self.w.recv(i) for i in by_worker}
        pos = {i: 0 for i in by_worker}
        res = []
        for b, _ in jobs:  # back in the jobs' order
            i = b // self.per
            res.append(out[i][pos[i]])
            pos[i] += 1
        return res

    def reset(self, jobs):
        return self._run("envs_reset", jobs)

    def step(self, jobs):
        return self._run("envs_step", jobs)

    def close(self):
        self.w.close()


def _parallel_record(st: dict, episode: int, terminated: bool, info: dict, max_steps: int, batch: int) -> dict:
    """:func:`run_episode`'s record of a finished episode of :func:`evaluate_parallel`."""
    crashed, offroad = (info["crashed"], info["offroad"]) if terminated else (False, False)
    return {"seed": st["seed"], "steps": st["steps"], "reward": float(st["reward"]), "crashed": bool(crashed),
            "offroad": bool(offroad and not crashed), "survived": st["steps"] >= max_steps,
            "iterations": st["iterations"], "plan_elapsed_s": [], "wall_s": time.perf_counter() - st["t0"],
            "episode": episode, "parallel_episodes": batch}


def evaluate_parallel(policy, episodes: int, counts, seed: int = 0, max_steps: int = MAX_STEPS,
                      workers: int = 0, vehicles_count: int = VEHICLES_COUNT, progress: bool = True,
                      first: int = 0) -> list[dict]:
    """:func:`evaluate` with ``policy.batch`` episodes in flight at once and one batched plan per step.

    ``policy``: ``batch``, ``reset(slot)`` and ``act(imgs [B], vecs [B], counts [B]) -> (actions
    [B, A], info)`` (:class:`mqvae_jax.plan.batched.BatchedLatentPolicy`). ``counts(episode, step)``
    is the CEM iteration count of that step (a batch has no per-episode clock, so the counts are
    given). Episode ``i`` has the scene seed of :func:`evaluate`'s episode ``i``, starts in the
    first free slot, and its record is :func:`run_episode`'s (``plan_elapsed_s`` empty: the plan
    time is the batch's); records come back in episode order, ``first .. first + episodes - 1``.
    ``workers``: simulator processes (0: the simulators step in this process).
    """
    _check_episodes(episodes, max_steps)
    if workers < 0:
        raise ValueError(f"workers: must be >= 0, got {workers}")
    B = int(policy.batch)
    env_kwargs = {"vehicles_count": vehicles_count, "max_steps": max_steps}
    pool = _WorkerEnvs(B, workers, env_kwargs) if workers else _LocalEnvs(B, env_kwargs)
    slot_ep, state, obs = [None] * B, [None] * B, [None] * B
    records: dict[int, dict] = {}
    upcoming = iter(range(first, first + episodes))
    bar = None
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc=f"highway eval x{B}", unit="ep")

    def start(slots):
        jobs = []
        for b in slots:
            i = next(upcoming, None)
            if i is None:
                break
            s = episode_seed(seed, "eval", i)
            slot_ep[b], state[b] = i, {"seed": s, "steps": 0, "reward": 0.0, "iterations": [],
                                       "t0": time.perf_counter()}
            policy.reset(b)
            jobs.append((b, s))
        for (b, _), o in zip(jobs, pool.reset(jobs)):
            obs[b] = o

    try:
        start(range(B))
        img0 = next(o for o in obs if o is not None)
        blank = {"img": np.zeros_like(img0["img"]), "vec": np.zeros_like(img0["vec"])}
        while any(ep is not None for ep in slot_ep):
            active = [b for b in range(B) if slot_ep[b] is not None]
            view = [obs[b] if slot_ep[b] is not None else blank for b in range(B)]
            c = np.zeros(B, np.int32)
            for b in active:
                c[b] = int(counts(slot_ep[b], state[b]["steps"]))
            actions, _ = policy.act(np.stack([v["img"] for v in view]), np.stack([v["vec"] for v in view]), c)
            ended = []
            for b, (o, reward, terminated, truncated, info) in zip(active, pool.step([(b, actions[b]) for b in active])):
                st = state[b]
                st["iterations"].append(int(c[b]))
                st["steps"] += 1
                st["reward"] += reward
                obs[b] = o
                if terminated or truncated or st["steps"] >= max_steps:
                    records[slot_ep[b]] = _parallel_record(st, slot_ep[b], terminated, info, max_steps, B)
                    slot_ep[b] = state[b] = None
                    ended.append(b)
                    if bar is not None:
                        bar.update(1)
            if ended:
                start(ended)
    finally:
        if bar is not None:
            bar.close()
        pool.close()
    return [records[i] for i in range(first, first + episodes)]


def summarize(records: list[dict]) -> dict:
    """Mean / median / std of steps survived and reward, crash and off-road rates."""
    steps = np.array([r["steps"] for r in records], float)
    rew = np.array([r["reward"] for r in records], float)
    it = [i for r in records for i in r["iterations"]]
    return {
        "episodes": len(records), "steps_mean": float(steps.mean()), "steps_median": float(np.median(steps)),
        "steps_std": float(steps.std()), "reward_mean": float(rew.mean()),
        "crash_rate": float(np.mean([r["crashed"] for r in records])),
        "offroad_rate": float(np.mean([r["offroad"] for r in records])),
        "survival_rate": float(np.mean([r["survived"] for r in records])),
        "iterations_mean": float(np.mean(it)) if it else None,
    }


def evaluate_main(argv=None) -> int:
    """``python -m envs.highway.evaluate --policy expert|random --episodes N --out FILE``:
    baselines on the true simulator (the learned controllers run through the pipeline)."""
    from envs.highway.expert import ExpertPolicy, RandomPolicy  # the expert pulls in JAX and the planner (~1.9 s)

    p = argparse.ArgumentParser(prog="envs.highway.evaluate", description=evaluate_main.__doc__)
    p.add_argument("--policy", choices=("expert", "random"), default="expert")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=MAX_STEPS)
    p.add_argument("--vehicles", type=int, default=VEHICLES_COUNT)
    p.add_argument("--num-candidates", type=int, default=500)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--out", type=Path, default=None, help="JSON file for the records and summary")
    a = p.parse_args(argv)
    env = make_env(vehicles_count=a.vehicles, max_steps=a.max_steps)
    if a.policy == "expert":
        policy = ExpertPolicy(env, num_candidates=a.num_candidates, iterations=a.iterations, seed=a.seed)
    else:
        policy = RandomPolicy(seed=a.seed)
    records = evaluate(policy, a.episodes, seed=a.seed, max_steps=a.max_steps, env=env)
    summary = summarize(records)
    print(json.dumps(summary, indent=2))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "summary": summary,
                                     "records": records}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(evaluate_main())
