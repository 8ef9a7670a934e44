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


def evaluate(policy, episodes: int, seed: int = 0, max_steps: int = MAX_STEPS, progress: bool = True,
             env=None, vehicles_count: int = VEHICLES_COUNT) -> list[dict]:
    """Run ``episodes`` episodes; returns one record per episode (see :func:`run_episode`).

    Episode ``i`` uses simulator seed ``episode_seed(seed, "eval", i)``, so every method is
    evaluated on the same scenes, none of them seen in the collected data.
    ``policy`` has ``reset()`` and ``__call__(img, vec) -> (action, info)``.
    """
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    if not 1 <= max_steps:
        raise ValueError(f"max_steps: must be >= 1, got {max_steps}")
    own = env is None
    env = env if env is not None else make_env(vehicles_count=vehicles_count, max_steps=max_steps)
    if env.max_steps < max_steps:
        raise ValueError(f"max_steps: env allows {env.max_steps} steps, fewer than max_steps={max_steps}")
    records = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc="highway eval", unit="ep")
    try:
        for i in range(episodes):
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
    from envs.highway.expert import ExpertPolicy, RandomPolicy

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
