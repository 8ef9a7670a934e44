#!/usr/bin/env python
"""Closed-loop highway evaluation throughput: episodes in flight together vs one at a time.

The paper evaluates each highway policy on 300 episodes of up to 200 steps. This benchmark runs
the same episodes twice with the same CEM iteration count every step, on the paper's highway
networks (|Z| = 50 encoder, a world model on ``--state-dim`` masked dims, Table A2;
K = 10,000, H = 10, Table A4; weights random, so the work is real and the outcomes
meaningless):

1. the reference, the pipeline's serial path (``envs.highway.evaluate`` with a fixed count per
   step: :class:`mqvae_jax.experiment.evaluation.StepIterations` over
   :class:`mqvae_jax.plan.policy.LatentCEMPolicy`);
2. ``envs.highway.evaluate_parallel`` with ``--parallel`` episodes in flight and one batched
   plan per step (:class:`mqvae_jax.plan.batched.BatchedLatentPolicy`), simulators stepped in
   ``--workers`` processes (0: in this process).

It prints control steps per second of each and their ratio, and checks the two ran the same
episodes (same steps survived; rewards equal up to float rounding)::

    python scripts/bench_eval.py --episodes 8 --parallel 8 --max-steps 40 --out bench_eval.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time


def build(latent_dim: int, state_dim: int, seed: int = 0):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mqvae_jax import world as W
    from mqvae_jax.core.networks import VAE
    from mqvae_jax.experiment.presets import world_config

    vae = VAE(latent_dim=latent_dim, vec_dim=2)
    params = jax.jit(lambda k: vae.init(k, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 2)), method=vae.encode))(
        jax.random.PRNGKey(seed))
    mask = np.zeros(latent_dim, bool)
    mask[np.random.default_rng(seed).choice(latent_dim, state_dim, replace=False)] = True
    wm = W.init_world_model(state_dim, 2, world_config("highway"), jax.random.PRNGKey(seed + 1), mask=mask)
    return vae, params, wm


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--parallel", type=int, default=8, help="episodes in flight in the batched run")
    p.add_argument("--workers", type=int, default=0, help="simulator processes of the batched run (0: in-process)")
    p.add_argument("--iterations", type=int, default=4, help="CEM iterations every step (paper: about 4 masked)")
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--state-dim", type=int, default=8, help="masked latent dims (paper: q-VAE 8 of 50)")
    p.add_argument("--cpu-constrained", action="store_true", help="plan on the CPU even with an accelerator")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    for name in ("episodes", "parallel", "iterations", "max_steps", "state_dim"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    import jax

    from envs.highway import evaluate, evaluate_parallel
    from mqvae_jax.experiment.evaluation import StepIterations
    from mqvae_jax.experiment.presets import cem_config
    from mqvae_jax.plan.batched import BatchedLatentPolicy
    from mqvae_jax.plan.policy import LatentCEMPolicy

    vae, params, wm = build(50, a.state_dim)
    cfg = cem_config("highway")
    counts = lambda ep, t: a.iterations  # noqa: E731
    results = {}
    serial = StepIterations(LatentCEMPolicy(vae, params, wm, cfg, budget_s=1.0, cpu_constrained=a.cpu_constrained),
                            counts)
    evaluate(serial, 1, seed=10_000, max_steps=2, progress=False)  # compile outside the timing
    serial.episode = -1
    t = time.perf_counter()
    ref = evaluate(serial, a.episodes, seed=0, max_steps=a.max_steps, progress=False)
    results["serial"] = {"wall_s": time.perf_counter() - t, "steps": sum(r["steps"] for r in ref)}
    batched = BatchedLatentPolicy(vae, params, wm, cfg, batch=a.parallel, cpu_constrained=a.cpu_constrained)
    evaluate_parallel(batched, a.parallel, counts, seed=10_000, max_steps=2, workers=a.workers, progress=False)
    t = time.perf_counter()
    par = evaluate_parallel(batched, a.episodes, counts, seed=0, max_steps=a.max_steps, workers=a.workers,
                            progress=False)
    results["parallel"] = {"wall_s": time.perf_counter() - t, "steps": sum(r["steps"] for r in par)}
    same_steps = [r["steps"] for r in ref] == [r["steps"] for r in par]
    reward_diff = float(max(abs(r["reward"] - q["reward"]) for r, q in zip(ref, par)))
    for k in results:
        results[k]["steps_per_s"] = results[k]["steps"] / results[k]["wall_s"]
    ratio = results["parallel"]["steps_per_s"] / results["serial"]["steps_per_s"]
    dev = jax.devices("cpu" if a.cpu_constrained else None)[0]
    out = {"args": vars(a), "device": dev.device_kind, "backend": dev.platform, "cpu": platform.processor(),
           "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"), "results": results,
           "ratio_parallel_over_serial": ratio, "same_episode_lengths": same_steps,
           "max_reward_difference": reward_diff}
    print(f"{dev.device_kind}: serial {results['serial']['steps_per_s']:.1f} steps/s, "
          f"{a.parallel} in flight {results['parallel']['steps_per_s']:.1f} steps/s: {ratio:.2f}x "
          f"(same episode lengths: {same_steps}, max reward difference {reward_diff:.2e})")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)
    return 0 if same_steps else 1


if __name__ == "__main__":
    raise SystemExit(main())
