#!/usr/bin/env python
"""stretch-reach control with a *learned* world model on the *true* state: the pipeline minus the VAE.

The state is (y, z, vy, vz, object height), standardised with the training split's statistics, in
place of the VAE's latent. Everything else is the pipeline's: the collector
(``envs.stretch_reach.collect.make_rollout``), the world model (``train_world_model``, Table
A2's experiment networks) and the real-time CEM (Table A5, 0.56 s budget). If
this fails, the fault is in the data or the world model, not in the representation; this is how
the collector's ``explore_prob`` and the world-model training length were chosen
(docs/stretch_reach.md).

    python scripts/true_state_control.py --tuples 600 --explore-prob 0.3 --epochs 5000 --batch 512

``--ensemble E`` plans over a bootstrapped ensemble of ``E`` world models instead of one
(``--propagation``, ``--kappa``: :mod:`mqvae_jax.world.ensemble`); ``--seeds N`` repeats the whole
experiment (collection, training, trials) for seeds ``seed .. seed + N - 1`` and reports the
success per seed and pooled with a Wilson 95 % interval:

    python scripts/true_state_control.py --tuples 600 --explore-prob 0 --ensemble 5 --propagation ts_inf --seeds 3
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def gather(rollout, seed: int, n: int) -> dict:
    """``n`` valid tuples (arm state, action, next arm state, reward, object height) from batches of
    64 episodes; the object height is the ``target_z`` column of the collector's true state."""
    tz_col = 4  # envs.stretch_reach.collect.state_names: y, z, vy, vz, target_z[, object_dx]
    parts = {k: [] for k in ("vec", "action", "next_vec", "reward", "target_z")}
    have, chunk = 0, 0
    while have < n:
        traj = jax.device_get(rollout(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), chunk), 64)))
        traj = {**traj, "target_z": np.asarray(traj["state"])[..., tz_col]}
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
    p.add_argument("--seeds", type=int, default=1, help="repeat for seeds seed .. seed + seeds - 1")
    p.add_argument("--ensemble", type=int, default=1, help="world-model ensemble size (1: one model, the paper)")
    p.add_argument("--propagation", default="expectation", choices=("expectation", "ts_inf"))
    p.add_argument("--kappa", type=float, default=0.0, help="disagreement penalty (ensembles only)")
    p.add_argument("--out", default=None, help="JSON results")
    args = p.parse_args(argv)
    if args.ensemble < 1 or args.seeds < 1:
        p.error("--ensemble and --seeds must be >= 1")
    if args.ensemble == 1 and (args.propagation != "expectation" or args.kappa != 0):
        p.error("--propagation / --kappa need --ensemble > 1")
    runs = [run_seed(args, seed) for seed in range(args.seed, args.seed + args.seeds)]
    from mqvae_jax.experiment.stats import wilson

    n_ok = sum(sum(r["success"] for r in run["episodes"]) for run in runs)
    n = sum(len(run["episodes"]) for run in runs)
    lo, hi = wilson(n_ok, n)
    out = {"args": vars(args), "seeds": runs, "successes": n_ok, "episodes": n, "success_rate": n_ok / n,
           "wilson95": [lo, hi], "success_per_seed": [run["success_rate"] for run in runs]}
    print(f"pooled success {n_ok}/{n} = {n_ok / n:.2f} [{lo:.2f}, {hi:.2f}]; per seed "
          + ", ".join(f"{r:.2f}" for r in out["success_per_seed"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def member_spread(ens, val: dict, seed: int) -> dict:
    """How much the ensemble's members disagree on the validation states, with the collector's
    actions and with uniform actions in [-1, 1] (what the planner tries): the mean over tuples of
    the members' std of the predicted reward and of the predicted next state (standardised units,
    mean over dims). Members that only agree on the data would disagree far more off it."""
    s, a = jnp.asarray(val["s"]), jnp.asarray(val["a"])
    off = jax.random.uniform(jax.random.PRNGKey(10_000 + seed), a.shape, minval=-1.0, maxval=1.0)
    out = {}
    for name, acts in (("data_actions", a), ("uniform_actions", off)):
        r = np.asarray(ens.reward(s, acts)[0])  # [E, N]
        nxt = np.asarray(ens.dynamics(s, acts)[0])  # [E, N, S]
        out[name] = {"reward_std": float(r.std(0).mean()), "next_state_std": float(nxt.std(0).mean())}
    out["mean_abs_action"] = {"data": float(np.abs(np.asarray(a)).mean()), "uniform": float(np.abs(np.asarray(off)).mean())}
    return out


def run_seed(args, seed: int) -> dict:
    """Collect, train the world model (or ensemble) and run the trials for one seed."""
    from envs.stretch_reach.collect import COLLECT_ENV_OPTIONS, NOISE_STD, make_rollout
    from envs.stretch_reach.env import StretchReach
    from mqvae_jax.experiment.presets import cem_config, world_config
    from mqvae_jax.plan.realtime import RealtimeCEM
    from mqvae_jax.world import model_fn
    from mqvae_jax.world.ensemble import train_world_ensembles

    rollout = make_rollout(StretchReach(**COLLECT_ENV_OPTIONS), NOISE_STD, args.explore_prob)
    train = gather(rollout, 2 * seed, args.tuples)
    val = gather(rollout, 2 * seed + 1, max(60, args.tuples // 10))
    feats = lambda vec, tz: np.concatenate([vec, tz.reshape(-1, 1)], 1)  # noqa: E731
    x = feats(train["vec"], train["target_z"])
    mu, sd = x.mean(0), x.std(0) + 1e-6
    norm = lambda vec, tz: ((feats(vec, tz) - mu) / sd).astype(np.float32)  # noqa: E731

    def split(d):
        return {"s": norm(d["vec"], d["target_z"]), "a": d["action"], "s_next": norm(d["next_vec"], d["target_z"]),
                "r": d["reward"].reshape(-1)}

    t0 = time.time()
    cfg = world_config("stretch-reach", epochs=args.epochs, batch_size=args.batch, seed=seed)
    val_split = split(val)
    (wm,), (hist,) = train_world_ensembles(split(train), val_split, cfg, [jax.random.PRNGKey(seed)], args.ensemble,
                                           progress=False)
    hists = hist if args.ensemble > 1 else [hist]
    train_s = time.time() - t0
    spread = member_spread(wm, val_split, seed) if args.ensemble > 1 else None
    fn = model_fn(wm, propagation=args.propagation, disagreement_penalty=args.kappa)
    planner = RealtimeCEM(fn, cem_config("stretch-reach", init_std=0.5), budget_s=args.budget, key=seed)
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
    out = {"seed": seed, "mean_abs_action": np.abs(train["action"]).mean(0).tolist(), "world_model_seconds": train_s,
           # the kept parameters are each member's best validation epoch (train_world_models), so
           # that epoch's NLL is the model's; the last epoch's shows how far a member overfit
           "val_nll": {"dyn": float(np.mean([h["val_dyn"][h["best_epoch_dyn"]] for h in hists])),
                       "rew": float(np.mean([h["val_rew"][h["best_epoch_rew"]] for h in hists]))},
           "val_nll_members": [{"dyn": h["val_dyn"][h["best_epoch_dyn"]], "rew": h["val_rew"][h["best_epoch_rew"]],
                                "best_epoch_dyn": h["best_epoch_dyn"], "best_epoch_rew": h["best_epoch_rew"],
                                "last_dyn": h["val_dyn"][-1], "last_rew": h["val_rew"][-1],
                                "train_rew_last": h["train_rew"][-1]} for h in hists],
           "member_spread": spread,
           "success_rate": float(np.mean([r["success"] for r in records])), "episodes": records}
    print(f"seed {seed}: success {sum(r['success'] for r in records)}/{len(records)}; val NLL dyn "
          f"{out['val_nll']['dyn']:.2f} rew {out['val_nll']['rew']:.2f} (member mean, best epochs)", flush=True)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
