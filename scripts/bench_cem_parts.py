#!/usr/bin/env python
"""Where one CEM iteration's time goes: sampling, scoring (per rollout variant), elite refit.

Each part runs ``--reps`` times inside one jit (a ``fori_loop`` whose carry threads a data
dependency through the part, so nothing is hoisted), and the per-call time is the loop's time
over ``--reps``; the whole iteration and a full plan with a traced and a static iteration count
are timed the same way, so the parts can be compared with their sum. Setting: the paper's
highway CEM (|Z| = 50, K = 10,000, H = 10, 10 iterations, dynamics (50, 50), reward (20, 10)).

    python scripts/bench_cem_parts.py --out parts.json [--variants kf,pallas]
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None)
    p.add_argument("--S", type=int, default=50)
    p.add_argument("--K", type=int, default=10_000)
    p.add_argument("--H", type=int, default=10)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--reps", type=int, default=100)
    p.add_argument("--variants", default="kf,pallas")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from mqvae_jax import planning as P
    from mqvae_jax import world_model as W

    cfg = P.CEMConfig(horizon=args.H, max_iterations=args.iters, num_candidates=args.K)
    wm = W.init_world_model(args.S, 2, W.WorldModelConfig.simulation(), jax.random.PRNGKey(0))
    s0 = jnp.asarray(np.random.default_rng(1).normal(size=args.S).astype(np.float32))
    state = P.init_state(cfg, 0)
    cand0 = P._sample_hak(cfg, state, jax.random.PRNGKey(2))
    scores0 = jnp.zeros((args.K,), jnp.float32)
    reps = args.reps

    def timed(fn, *xs):
        f = jax.jit(fn)
        jax.block_until_ready(f(*xs))
        t = time.perf_counter()
        jax.block_until_ready(f(*xs))
        return (time.perf_counter() - t) / reps

    out = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "args": vars(args), "us": {}}

    def sample_loop(st):
        def body(i, c):
            st, acc = c
            cand = P._sample_hak(cfg, st, jax.random.fold_in(st.key, i))
            return st.replace(mean=st.mean + 1e-9 * cand[:, :, 0]), acc + cand[0, 0, 0]
        return jax.lax.fori_loop(0, reps, body, (st, 0.0))

    def update_loop(st, cand, sc):
        def body(i, c):
            st, sc = c
            st2 = P._update_hak(cfg, st, cand, sc)
            return st2, sc + st2.mean[0, 0]
        return jax.lax.fori_loop(0, reps, body, (st, sc))

    out["us"]["sample"] = timed(sample_loop, state) * 1e6
    out["us"]["update_topk"] = timed(update_loop, state, cand0, scores0) * 1e6
    for v in [x for x in args.variants.split(",") if x]:
        kw = {"impl": "pallas"} if v.startswith("pallas") else {"layout": v, "chunk": 0}
        m = W.model_fn(wm, **kw)

        def score_loop(m, cand, m_=m):
            def body(i, c):
                cand, acc = c
                sc = m.score_hak(s0, cand)
                return cand + 1e-9 * sc[None, None, :], acc + sc[0]
            return jax.lax.fori_loop(0, reps, body, (cand, 0.0))

        def iterate_loop(m, st):
            return jax.lax.fori_loop(0, reps, lambda i, st: P._iterate(cfg, m, st, s0), st)

        out["us"][f"score_{v}"] = timed(score_loop, m, cand0) * 1e6
        out["us"][f"iterate_{v}"] = timed(iterate_loop, m, state) * 1e6
        plan_traced = jax.jit(lambda m, st: P._plan(cfg, m, st, s0, jnp.asarray(args.iters)))
        plan_static = jax.jit(lambda m, st: P._plan(cfg, m, st, s0, args.iters))
        for name, f in (("plan_traced_count", plan_traced), ("plan_static_count", plan_static)):
            jax.block_until_ready(f(m, state))
            ts = []
            for _ in range(20):
                t = time.perf_counter()
                jax.device_get(f(m, state).best_seq[0])
                ts.append(time.perf_counter() - t)
            out["us"][f"{name}_{v}"] = float(np.median(ts)) * 1e6
    for k, v in out["us"].items():
        print(f"{k:32s} {v:10.1f} us", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
