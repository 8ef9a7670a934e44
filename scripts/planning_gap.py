#!/usr/bin/env python
"""stretch-reach: how far the learned world model's predictions are from the sim along the
states the closed-loop policy visits.

For a pipeline run's policy (``RUN/train-vae/METHOD`` + ``RUN/train-world/METHOD_MASKING``, the
run's CEM settings), runs episodes with a fixed number of CEM iterations per step (so the result
does not depend on the machine's speed) and records at every step:

* ``predicted``: the world model's return of the plan CEM chose (the H-step score it maximised);
* ``true``: the sim's return of that same action sequence, executed open loop from the true
  state (the plan's own H steps, no replanning);
* the one-step reward error ``r_hat(s_t, a_t) - r_t`` of the executed action;
* the one-step latent error ``s_hat_{t+1} - s_{t+1}`` (``s`` the encoder mean of the next frame,
  the world model's own mask), reported as its mean square over the training split's latent
  variance (``RUN/analyze/METHOD/latents.npz``, the same dims) so that latents of different
  scales compare: 0 is exact, 1 is no better than the data's mean.

A gap ``predicted - true`` > 0 says the model overrates the plan CEM chose. A world model can
have a good test-split error and still fail in closed loop, where the planner drives it into
actions the data rarely hold or the policy dwells in states the data rarely hold; comparing the
closed-loop errors with the test split's says which of the two a policy's failures come from
(docs/stretch_reach.md, "Where the q-VAE's world models lose").

    python scripts/planning_gap.py runs/paper --method qvae --masking unmasked --trials 3
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def episode_gaps(root: Path, method: str, masking: str, world_seed: int, trials: int, iterations: int,
                 heights=None, seed: int | None = None) -> list[dict]:
    """One record per step of ``trials`` episodes per height (default: the run's
    ``evaluate.target_heights``): ``target_z, trial, t, predicted, true, action, reward,
    reward_pred, latent_err2`` (squared error of the predicted next latent over the training
    split's latent variance) plus the episode's ``success``."""
    import jax
    import jax.numpy as jnp

    from envs.stretch_reach.env import StretchReach
    from envs.stretch_reach.evaluate import episode_key
    from mqvae_jax.experiment.config import load_config, run_seed
    from mqvae_jax.experiment.evaluation import make_policy
    from mqvae_jax.plan.cem import solution
    from mqvae_jax.world import model_fn

    cfg = load_config(root / "config.json")
    if cfg.task != "stretch-reach":
        raise SystemExit(f"planning_gap: error: run: {root} is a {cfg.task} run; this measurement is for stretch-reach")
    if not 1 <= iterations <= cfg.evaluate.max_iterations:
        raise SystemExit(f"planning_gap: error: --iterations: must be in [1, {cfg.evaluate.max_iterations}] (evaluate.max_iterations)")
    policy = make_policy(cfg, root, method, masking, world_seed=world_seed)
    mfn = model_fn(policy.wm)
    data_var = data_latent_variance(root, method, policy.wm.mask)
    step_model = jax.jit(lambda m, s, a: m(s, a))
    env = StretchReach(max_steps=cfg.evaluate.max_steps, **cfg.collect.env_options())
    reset, step = env.jit_reset_with_target, env.jit_step

    @jax.jit
    def open_loop_return(state, plan):
        def body(st, a):
            st = env.step(st, a)
            return st, st.reward
        _, rewards = jax.lax.scan(body, state, plan)
        return jnp.sum(rewards)

    seed = run_seed(cfg, "evaluate") if seed is None else seed
    heights = tuple(cfg.evaluate.target_heights) if heights is None else tuple(heights)

    def encoded(state):  # the policy's state: the encoder mean on the world model's dims
        img, vec = env.observation(state)
        return policy.encode(np.asarray(img), np.asarray(vec))

    rows = []
    for hi_idx, h in enumerate(heights):
        for trial in range(trials):
            # the evaluation's own episode keys: the same starts and targets as evaluate/
            state = reset(episode_key(seed, hi_idx, trial), float(h))
            policy.reset()
            s, ep = encoded(state), []
            while True:
                # the policy's step (encode, then plan) with the encoding shared with the errors
                action, info = policy.planner.act(s, iterations=iterations)
                plan = solution(policy.planner.config, policy.planner.state)
                true = float(open_loop_return(state, plan))
                s_hat, r_hat = step_model(mfn, s, jnp.asarray(action, jnp.float32))
                state = step(state, np.asarray(action, np.float32))
                s_next = encoded(state)
                ep.append({"target_z": float(h), "trial": trial, "t": len(ep), "predicted": info["best_score"],
                           "true": true, "action": np.asarray(action, float).tolist(),
                           "reward": float(state.reward), "reward_pred": float(r_hat),
                           "latent_err2": float(np.sum((np.asarray(s_hat) - np.asarray(s_next)) ** 2) / data_var)})
                s = s_next
                if float(state.done) > 0:
                    break
            success = bool(float(state.info["success"]) > 0)
            rows += [{**r, "success": success} for r in ep]
    return rows


def test_split_errors(root: Path, method: str, wm) -> dict:
    """The same one-step errors on the data's test split (in distribution): the reference for
    the closed-loop ones. Latents from ``RUN/analyze/METHOD/latents.npz``, actions and rewards
    from ``RUN/collect/dataset/test.npz`` (same tuple order)."""
    import jax
    import jax.numpy as jnp

    from mqvae_jax.world import model_fn

    lat = np.load(root / "analyze" / method / "latents.npz")
    data = np.load(root / "collect" / "dataset" / "test.npz")
    z, z_next = lat["test_z_mean"], lat["test_next_z_mean"]
    if wm.mask is not None:
        m = np.asarray(wm.mask, bool).reshape(-1)
        z, z_next = z[:, m], z_next[:, m]
    s_hat, r_hat = jax.vmap(model_fn(wm))(jnp.asarray(z), jnp.asarray(data["action"], jnp.float32))
    err = np.sum((np.asarray(s_hat) - z_next) ** 2, axis=1) / data_latent_variance(root, method, wm.mask)
    dr = np.asarray(r_hat) - data["reward"]
    return {"tuples": int(len(z)), "reward_rmse": float(np.sqrt(np.mean(dr ** 2))), "reward_bias": float(np.mean(dr)),
            "latent_err": float(np.mean(err))}


def data_latent_variance(root: Path, method: str, mask) -> float:
    """Total variance of the encoder means over the training split, on the world model's dims."""
    z = np.load(root / "analyze" / method / "latents.npz")["train_z_mean"]
    if mask is not None:
        z = z[:, np.asarray(mask, bool).reshape(-1)]
    return float(np.sum(np.var(z, axis=0)))


def summarize(rows: list[dict]) -> dict:
    """Means over steps, and the same split by the episode's success."""
    def stats(rs):
        if not rs:
            return None
        pred = np.array([r["predicted"] for r in rs])
        true = np.array([r["true"] for r in rs])
        rew, rew_hat = np.array([r["reward"] for r in rs]), np.array([r["reward_pred"] for r in rs])
        gap = pred - true
        n = len(rs)
        return {"steps": n, "predicted": float(pred.mean()), "true": float(true.mean()),
                "gap": float(gap.mean()), "gap_ci95": float(1.96 * gap.std(ddof=1) / np.sqrt(n)) if n > 1 else None,
                "corr_predicted_true": float(np.corrcoef(pred, true)[0, 1]) if n > 2 else None,
                "reward_rmse": float(np.sqrt(np.mean((rew_hat - rew) ** 2))),
                "reward_bias": float(np.mean(rew_hat - rew)),
                "latent_err": float(np.mean([r["latent_err2"] for r in rs]))}

    return {"all": stats(rows), "success": stats([r for r in rows if r["success"]]),
            "failure": stats([r for r in rows if not r["success"]]),
            "episodes": len({(r["target_z"], r["trial"]) for r in rows}),
            "successes": len({(r["target_z"], r["trial"]) for r in rows if r["success"]})}


def load_world(root: Path, method: str, masking: str, world_seed: int):
    from mqvae_jax.experiment.evaluation import load_run_world_model

    try:
        return load_run_world_model(root, method, masking, world_seed)
    except ValueError as e:
        raise SystemExit(f"planning_gap: error: {e}")


def main(argv=None) -> int:
    from _policy_args import policy_parser  # scripts/ is on sys.path when this runs as a script

    p = policy_parser(__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=3, help="episodes per object height")
    p.add_argument("--iterations", type=int, default=20, help="CEM iterations per step (fixed)")
    p.add_argument("--out", type=Path, default=None, help="JSON: the summary and every step")
    args = p.parse_args(argv)
    if not (args.run / "train-world").is_dir():
        print(f"planning_gap: error: run: {args.run} has no train-world stage", file=sys.stderr)
        return 2
    if args.trials < 1:
        print("planning_gap: error: --trials: must be >= 1", file=sys.stderr)
        return 2
    wm = load_world(args.run, args.method, args.masking, args.world_seed)  # a seed it lacks: one line, first
    rows = episode_gaps(args.run, args.method, args.masking, args.world_seed, args.trials, args.iterations)
    summ = summarize(rows)
    summ["test_split"] = test_split_errors(args.run, args.method, wm)
    print(f"{args.method} {args.masking} world seed {args.world_seed}: {summ['successes']} / {summ['episodes']} "
          f"episodes reached the target")
    for part in ("all", "success", "failure"):
        s = summ[part]
        if s is None:
            continue
        print(f"  {part:8s} steps {s['steps']:3d}  predicted {s['predicted']:7.3f}  true {s['true']:7.3f}  "
              f"gap {s['gap']:+.3f} (+-{s['gap_ci95'] or 0:.3f})  corr {s['corr_predicted_true'] or float('nan'):.2f}  "
              f"reward rmse {s['reward_rmse']:.3f} bias {s['reward_bias']:+.3f}  latent err {s['latent_err']:.3f}")
    ref = summ["test_split"]
    print(f"  test split ({ref['tuples']} tuples)  reward rmse {ref['reward_rmse']:.3f} bias {ref['reward_bias']:+.3f}  "
          f"latent err {ref['latent_err']:.3f}")
    if args.out:
        args.out.write_text(json.dumps({"method": args.method, "masking": args.masking, "world_seed": args.world_seed,
                                        "iterations": args.iterations, "summary": summ, "steps": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
