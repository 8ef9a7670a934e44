#!/usr/bin/env python
"""stretch-reach control with a *learned* world model on the *true* state: the pipeline minus the VAE.

The state is (y, z, vy, vz, object height), standardised with the training split's statistics, in
place of the VAE's latent. Everything else is the pipeline's: the collector
(``envs.stretch_reach.collect.make_rollout``), the world model (``train_world_model``, Table
net_world's experiment networks) and the real-time CEM (Table param_stretch, 0.56 s budget). If
this fails, the fault is in the data or the world model, not in the representation; this is how
the collector's ``explore_prob`` and the world-model training length were chosen
(docs/stretch_reach.md).

    python scripts/true_state_control.py --tuples 600 --explore-prob 0.3 --epochs 5000 --batch 512
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def gather(rollout, seed: int, n: int) -> dict:
    """``n`` valid tuples (state features, action, next features, reward) from batches of 64 episodes."""
    parts = {k: [] for k in ("vec", "action", "next_vec", "reward", "target_z")}
    have, chunk = 0, 0
    while have < n:
        traj = jax.device_get(rollout(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), chunk), 64)))
        chunk += 1
        valid = np.asarray(traj["valid"]).reshape(-1)
        for k in parts:
            v = np.asarray(traj[k])
            parts[k].append(v.reshape(valid.shape[0], -1)[valid])
        have += int(valid.sum())
    return {k: np.concatenate(v)[:n] for k, v in parts.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tuples", type=int, default=600, help="training tuples (validation: 1/10, >= 60)")
    p.add_argument("--explore-prob", type=float, default=0.3)
    p.add_argument("--epochs", type=int, default=5000)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--trials", type=int, default=2, help="episodes per object height (0.2, 0.3, 0.4 m)")
    p.add_argument("--budget", type=float, default=0.56)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON results")
    args = p.parse_args(argv)

    from envs.stretch_reach.collect import COLLECT_ENV_OPTIONS, NOISE_STD, make_rollout
    from envs.stretch_reach.env import StretchReach
    from mqvae_jax.experiment.presets import cem_config, world_config
    from mqvae_jax.plan.realtime import RealtimeCEM
    from mqvae_jax.world import model_fn, train_world_model

    rollout = make_rollout(StretchReach(**COLLECT_ENV_OPTIONS), NOISE_STD, args.explore_prob)
    train = gather(rollout, 2 * args.seed, args.tuples)
    val = gather(rollout, 2 * args.seed + 1, max(60, args.tuples // 10))
    feats = lambda vec, tz: np.concatenate([vec, tz.reshape(-1, 1)], 1)  # noqa: E731
    x = feats(train["vec"], train["target_z"])
    mu, sd = x.mean(0), x.std(0) + 1e-6
    norm = lambda vec, tz: ((feats(vec, tz) - mu) / sd).astype(np.float32)  # noqa: E731

    def split(d):
        return {"s": norm(d["vec"], d["target_z"]), "a": d["action"], "s_next": norm(d["next_vec"], d["target_z"]),
                "r": d["reward"].reshape(-1)}

    t0 = time.time()
    cfg = world_config("stretch-reach", epochs=args.epochs, batch_size=args.batch, seed=args.seed)
    wm, hist = train_world_model(split(train), split(val), cfg, progress=False)
    train_s = time.time() - t0
    planner = RealtimeCEM(model_fn(wm), cem_config("stretch-reach", init_std=0.5), budget_s=args.budget, key=args.seed)
    env = StretchReach()
    records = []
    for tz in (0.2, 0.3, 0.4):
        for trial in range(args.trials):
            state = env.jit_reset_with_target(jax.random.PRNGKey(100 + trial), tz)
            planner.reset()
            rewards = []
            while True:
                s = norm(np.asarray(state.obs["vec"])[None], np.asarray([tz]))[0]
                action, _ = planner.act(s)
                state = env.jit_step(state, jnp.asarray(action, jnp.float32))
                rewards.append(float(state.reward))
                if float(state.done) > 0:
                    break
            rec = {"target_z": tz, "trial": trial, "success": bool(float(state.info["success"]) > 0),
                   "steps": len(rewards), "final_reward": rewards[-1]}
            records.append(rec)
            print(json.dumps(rec), flush=True)
    out = {"args": vars(args), "mean_abs_action": np.abs(train["action"]).mean(0).tolist(),
           "world_model_seconds": train_s, "val_nll": {"dyn": hist["val_dyn"][-1], "rew": hist["val_rew"][-1]},
           "success_rate": float(np.mean([r["success"] for r in records])), "episodes": records}
    print(f"success {sum(r['success'] for r in records)}/{len(records)}; val NLL dyn {out['val_nll']['dyn']:.2f} "
          f"rew {out['val_nll']['rew']:.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
