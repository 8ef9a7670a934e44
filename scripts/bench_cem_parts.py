#!/usr/bin/env python
"""Where one CEM iteration's time goes: sampling, scoring (per rollout variant), elite refit.

Each part runs ``--reps`` times inside one jit (a ``fori_loop`` whose carry threads a data
dependency through the part, so nothing is hoisted), and the per-call time is the loop's time
over ``--reps``; the whole iteration and a full plan with a traced and a static iteration count
are timed the same way, so the parts can be compared with their sum. Setting: the paper's
highway CEM (|Z| = 50, K = 10,000, H = 10, 10 iterations, dynamics (50, 50), reward (20, 10));
`--net experiment --S 30 --H 5 --iters 20` gives the stretch-reach one.

    python scripts/bench_cem_parts.py --out parts.json [--variants kf,pallas]

Levers measured beside the parts (each in the same run, against the default):

* ``--key-impls``: sampling with each PRNG implementation (``CEMConfig.key_impl``);
* elite selection: ``lax.top_k`` alone, a full sort, and the refit by threshold (the k-th
  largest score from a sort, then masked sums: no gather);
* ``--pallas-configs``: the Pallas rollout at other ``block_k`` x ``num_warps``;
* ``--plan-iters``: full plans of 0, 1, 2, ... iterations (traced count, one dispatch plus
  the copy of the first action), fitted as ``fixed + n * per_iteration`` -- the fixed cost is
  what a plan pays beyond its iterations (dispatch, argument handling, copies) -- beside a
  trivial jit with the copy of its result and a 0-iteration plan without the copy.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time

from _bench import wall_times  # scripts/ is on sys.path when this runs as a script


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None)
    p.add_argument("--S", type=int, default=50)
    p.add_argument("--K", type=int, default=10_000)
    p.add_argument("--H", type=int, default=10)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--reps", type=int, default=100)
    p.add_argument("--net", default="simulation", choices=["simulation", "experiment"],
                   help="Table A2 sizes: dynamics (50, 50) / reward (20, 10), or (10, 10) / (10, 10)")
    p.add_argument("--variants", default="kf,pallas")
    p.add_argument("--key-impls", default="threefry2x32,rbg,unsafe_rbg")
    p.add_argument("--pallas-configs", default="", help="comma list of BLOCKxWARPS, e.g. 32x2,128x8")
    p.add_argument("--plan-iters", default="0,1,2,5,10", help="iteration counts of the plan-cost fit")
    p.add_argument("--pallas-select", default="auto", choices=["auto", "on"],
                   help="time the Pallas elite selection: auto = off the CPU only (its interpreter is slow)")
    p.add_argument("--plan-variant", default="pallas", help="rollout variant of the plan-cost fit")
    return p


class _Live(dict):
    """``out["us"]``: prints each part as it is measured and rewrites ``--out`` (``path``) with
    the whole ``record``, so a run cut short by a time limit keeps what it measured."""

    def __init__(self, path):
        super().__init__()
        self.path, self.record = path, None

    def __setitem__(self, k, v):
        super().__setitem__(k, v)
        print(f"{k:32s} {v:10.1f} us", flush=True)
        if self.path:
            with open(self.path, "w") as f:
                json.dump(self.record, f, indent=1)


class _Parts:
    """The setting every part is timed on (world model, start state, one population and its
    scores), the loops that run a part ``reps`` times in one jit, and the record ``out``."""

    def __init__(self, args):
        import jax
        import jax.numpy as jnp
        import numpy as np

        from mqvae_jax.experiment.presets import world_config
        from mqvae_jax.plan import cem as P
        from mqvae_jax import world as W

        self.args = args
        self.cfg = P.CEMConfig(horizon=args.H, max_iterations=args.iters, num_candidates=args.K)
        net_task = {"simulation": "highway", "experiment": "stretch-reach"}[args.net]
        self.wm = W.init_world_model(args.S, 2, world_config(net_task), jax.random.PRNGKey(0))
        self.s0 = jnp.asarray(np.random.default_rng(1).normal(size=args.S).astype(np.float32))
        self.state = P.init_state(self.cfg, 0)
        self.cand0 = P.sample_hak(self.cfg, self.state, jax.random.PRNGKey(2))
        # distinct scores, as a rollout gives: all-equal scores (ties everywhere) made XLA:CPU's
        # top_k ~40x slower and are not what the planner sees
        self.scores0 = jax.random.normal(jax.random.PRNGKey(3), (args.K,), jnp.float32)
        self.reps = args.reps
        self.ne = self.cfg.num_elites
        self.us = _Live(args.out)
        self.out = {"device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "args": vars(args),
                    "us": self.us}
        self.us.record = self.out
        # the sort-free Pallas elite selection (GPU only: the interpreter is slow on a CPU)
        self.cfg_p = dataclasses.replace(self.cfg, selection="pallas")
        self.gpu = jax.default_backend() != "cpu" or args.pallas_select == "on"

    def timed(self, fn, *xs):
        """Seconds per repetition of ``fn`` (a loop of ``reps``), jitted, after one warm-up call."""
        import jax

        f = jax.jit(fn)
        jax.block_until_ready(f(*xs))
        t = time.perf_counter()
        jax.block_until_ready(f(*xs))
        return (time.perf_counter() - t) / self.reps

    def median_us(self, f, n=20):
        """Wall time of a host-level call (dispatch and copies included), median of ``n``, in us."""
        import numpy as np

        return float(np.median(wall_times(f, n))) * 1e6

    def refit_loop(self, update):
        """``update(state, cand, scores) -> state``, ``reps`` times in one jit."""
        import jax

        reps = self.reps

        def loop(st, cand, sc):
            def body(i, c):
                st, sc = c
                st2 = update(st, cand, sc)
                return st2, sc + st2.mean[0, 0]
            return jax.lax.fori_loop(0, reps, body, (st, sc))
        return loop

    def score_loop(self, score):
        """``score(model, cand) -> [K]``, ``reps`` times in one jit (the model traced)."""
        import jax

        reps = self.reps

        def loop(model, cand):
            def body(i, c):
                cand, acc = c
                sc = score(model, cand)
                return cand + 1e-9 * sc[None, None, :], acc + sc[0]
            return jax.lax.fori_loop(0, reps, body, (cand, 0.0))
        return loop

    def variant_model(self, v):
        """The world model's rollout of variant ``v`` (``pallas*``, or an XLA layout in one block)."""
        from mqvae_jax import world as W

        return W.model_fn(self.wm, **({"impl": "pallas"} if v.startswith("pallas") else {"layout": v, "chunk": 0}))

    def attempt(self, name, f):
        """``us[name] = f()``; a kernel Triton rejects is reported, not fatal."""
        try:
            self.us[name] = f()
        except Exception as e:  # noqa: BLE001
            self.out.setdefault("failed", {})[name] = f"{type(e).__name__}: {str(e)[:300]}"
            print(f"{name} FAILED: {self.out['failed'][name]}", flush=True)


def time_sampling(b: _Parts) -> None:
    """Sampling a population, and with each ``--key-impls`` PRNG implementation (key split included)."""
    import jax

    from mqvae_jax.plan import cem as P

    cfg, reps, args = b.cfg, b.reps, b.args

    def sample_loop(st):
        def body(i, c):
            st, acc = c
            cand = P.sample_hak(cfg, st, jax.random.fold_in(st.key, i))
            return st.replace(mean=st.mean + 1e-9 * cand[:, :, 0]), acc + cand[0, 0, 0]
        return jax.lax.fori_loop(0, reps, body, (st, 0.0))

    b.us["sample"] = b.timed(sample_loop, b.state) * 1e6
    for impl in [x for x in args.key_impls.split(",") if x]:
        cfg_i = P.CEMConfig(horizon=args.H, max_iterations=args.iters, num_candidates=args.K, key_impl=impl)
        st_i = P.init_state(cfg_i, 0)

        def sample_impl(st, cfg_i=cfg_i):
            def body(i, c):
                st, acc = c
                key, sub = jax.random.split(st.key)
                cand = P.sample_hak(cfg_i, st, sub)
                return st.replace(key=key, mean=st.mean + 1e-9 * cand[:, :, 0]), acc + cand[0, 0, 0]
            return jax.lax.fori_loop(0, reps, body, (st, 0.0))

        b.us[f"sample_split_{impl}"] = b.timed(sample_impl, st_i) * 1e6


def _update_slice0(cfg, st, cand, sc):
    """2026-12-13's refit: best = top[0] / elites[..., 0]."""
    import jax
    import jax.numpy as jnp

    top, idx = jax.lax.top_k(sc, cfg.num_elites)
    el = jnp.take(cand, idx, axis=2)
    eta = cfg.smoothing
    better = top[0] > st.best_score
    return st.replace(mean=eta * st.mean + (1 - eta) * jnp.mean(el, axis=2),
                      std=eta * st.std + (1 - eta) * jnp.std(el, axis=2),
                      best_seq=jnp.where(better, el[:, :, 0], st.best_seq),
                      best_score=jnp.where(better, top[0], st.best_score))


def _update_threshold(cfg, ne, st, cand, sc):
    """The refit by threshold: the k-th largest score from a sort; elites by mask (ties at the
    threshold all count), no gather."""
    import jax.numpy as jnp

    sc = jnp.where(jnp.isfinite(sc), sc, -jnp.inf)
    kth = jnp.sort(sc)[-ne]
    w = (sc >= kth).astype(cand.dtype)
    n = jnp.sum(w)
    mean_e = jnp.sum(cand * w, axis=2) / n
    var_e = jnp.sum(jnp.square(cand - mean_e[..., None]) * w, axis=2) / n
    b = jnp.argmax(sc)
    eta = cfg.smoothing
    better = sc[b] > st.best_score
    return st.replace(mean=eta * st.mean + (1 - eta) * mean_e,
                      std=eta * st.std + (1 - eta) * jnp.sqrt(var_e),
                      best_seq=jnp.where(better, cand[:, :, b], st.best_seq),
                      best_score=jnp.where(better, sc[b], st.best_score))


def time_refits(b: _Parts) -> None:
    """The elite refit (``lax.top_k``), its earlier form, ``top_k`` and a full sort alone, the
    refit by threshold, and how far the threshold refit is from the ``top_k`` one."""
    import jax
    import jax.numpy as jnp

    from mqvae_jax.plan import cem as P

    cfg, reps, ne, state, cand0, scores0 = b.cfg, b.reps, b.ne, b.state, b.cand0, b.scores0
    b.us["update_topk"] = b.timed(b.refit_loop(lambda st, c, sc: P.update_hak(cfg, st, c, sc)),
                                  state, cand0, scores0) * 1e6
    b.us["update_topk_slice0"] = b.timed(b.refit_loop(functools.partial(_update_slice0, cfg)), state, cand0,
                                         scores0) * 1e6

    def topk_loop(sc):
        def body(i, c):
            sc, acc = c
            top, idx = jax.lax.top_k(sc, ne)
            return sc + 1e-9 * top[0], acc + idx[0]
        return jax.lax.fori_loop(0, reps, body, (sc, 0))

    def sort_loop(sc):
        def body(i, c):
            sc, acc = c
            srt = jnp.sort(sc)
            return sc + 1e-9 * srt[-1], acc + srt[-ne]
        return jax.lax.fori_loop(0, reps, body, (sc, 0.0))

    update_threshold = functools.partial(_update_threshold, cfg, ne)
    b.us["topk_only"] = b.timed(topk_loop, scores0) * 1e6
    b.us["sort_only"] = b.timed(sort_loop, scores0) * 1e6
    b.us["update_threshold"] = b.timed(b.refit_loop(update_threshold), state, cand0, scores0) * 1e6
    a_thr = update_threshold(state, cand0, scores0)
    a_top = P.update_hak(cfg, state, cand0, scores0)
    b.out["max_abs_diff_threshold_vs_topk_mean_std"] = float(max(
        jnp.max(jnp.abs(a_thr.mean - a_top.mean)), jnp.max(jnp.abs(a_thr.std - a_top.std))))


def time_pallas_selection(b: _Parts) -> None:
    """The sort-free Pallas elite selection alone and inside the refit."""
    import jax

    from mqvae_jax.plan import cem as P
    from mqvae_jax.plan.pallas_select import elite_mask

    reps, ne, cfg_p = b.reps, b.ne, b.cfg_p

    def select_loop(sc):
        def body(i, c):
            sc, acc = c
            w = elite_mask(sc, ne)
            return sc + 1e-9 * w, acc + w[0]
        return jax.lax.fori_loop(0, reps, body, (sc, 0.0))

    b.attempt("select_pallas_only", lambda: b.timed(select_loop, b.scores0) * 1e6)
    b.attempt("update_pallas_select",
              lambda: b.timed(b.refit_loop(lambda st, c, sc: P.update_hak(cfg_p, st, c, sc)), b.state, b.cand0,
                              b.scores0) * 1e6)


def time_variants(b: _Parts) -> None:
    """Per ``--variants`` rollout: scoring, a whole iteration (with the Pallas selection off the
    CPU), and full plans with a traced and a static iteration count."""
    import jax
    import jax.numpy as jnp

    from mqvae_jax.plan import cem as P

    cfg, reps, s0, state, args = b.cfg, b.reps, b.s0, b.state, b.args
    for v in [x for x in args.variants.split(",") if x]:
        m = b.variant_model(v)

        def iterate_loop(m, st, cfg=cfg):
            return jax.lax.fori_loop(0, reps, lambda i, st: P.iteration(cfg, m, st, s0), st)

        b.us[f"score_{v}"] = b.timed(b.score_loop(lambda m, c: m.score_hak(s0, c)), m, b.cand0) * 1e6
        b.us[f"iterate_{v}"] = b.timed(iterate_loop, m, state) * 1e6
        if b.gpu:
            b.attempt(f"iterate_{v}_pallas_select",
                      lambda m=m: b.timed(functools.partial(iterate_loop, cfg=b.cfg_p), m, state) * 1e6)
        plan_traced = jax.jit(lambda m, st: P._plan(cfg, m, st, s0, jnp.asarray(args.iters)))
        plan_static = jax.jit(lambda m, st: P._plan(cfg, m, st, s0, args.iters))
        for name, f in (("plan_traced_count", plan_traced), ("plan_static_count", plan_static)):
            b.us[f"{name}_{v}"] = b.median_us(lambda f=f, m=m: jax.device_get(f(m, state).best_seq[0]))


def time_plan_fit(b: _Parts) -> None:
    """Full plans of ``--plan-iters`` iterations fitted as ``fixed + n * per_iteration``, beside
    the floor under any plan (a trivial jit with the copy of its result, a 0-iteration plan
    without the copy); again with the Pallas selection off the CPU."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mqvae_jax.plan import cem as P

    cfg, s0, state, args = b.cfg, b.s0, b.state, b.args
    pv = args.plan_variant
    if not (pv and [x for x in args.plan_iters.split(",") if x]):
        return
    m = b.variant_model(pv)
    ns, ts_n = [], []
    for n in [int(x) for x in args.plan_iters.split(",") if x]:
        ns.append(n)
        ts_n.append(b.median_us(lambda n=n: P.plan_and_act(cfg, m, s0, state, n)))
        b.us[f"plan_{n}_iters_{pv}"] = ts_n[-1]
    # the floor under any plan on this machine: a trivial jit and the copy of its result
    triv = jax.jit(lambda x: x + 1)
    it0 = jnp.asarray(0, jnp.int32)
    plan0 = P.lower_plan(cfg, m, s0, state, 0).compile()
    mp = P.as_pytree(m)
    for name, f in (("trivial_jit_and_device_get", lambda: jax.device_get(triv(s0))),
                    ("plan_0_iters_no_copy", lambda: jax.block_until_ready(plan0(mp, state, s0, it0)))):
        b.us[name] = b.median_us(f, 30)
    slope, icpt = np.polyfit(ns, ts_n, 1)
    b.out["plan_fit_us"] = {"variant": pv, "fixed": float(icpt), "per_iteration": float(slope)}
    print(f"plan fit ({pv}): {icpt:.1f} us fixed + {slope:.1f} us per iteration", flush=True)
    if b.gpu:
        try:
            ts_p = []
            for n in ns:
                ts_p.append(b.median_us(lambda n=n: P.plan_and_act(b.cfg_p, m, s0, state, n)))
                b.us[f"plan_{n}_iters_{pv}_pallas_select"] = ts_p[-1]
            slope, icpt = np.polyfit(ns, ts_p, 1)
            b.out["plan_fit_us_pallas_select"] = {"variant": pv, "fixed": float(icpt), "per_iteration": float(slope)}
            print(f"plan fit ({pv}, pallas select): {icpt:.1f} us fixed + {slope:.1f} us per iteration",
                  flush=True)
        except Exception as e:  # noqa: BLE001
            b.out.setdefault("failed", {})["plan_pallas_select"] = f"{type(e).__name__}: {str(e)[:300]}"


def time_pallas_configs(b: _Parts) -> None:
    """The Pallas rollout at each ``--pallas-configs`` ``block_k`` x ``num_warps``, and its action
    prefetch on and off."""
    from mqvae_jax import world as W

    configs = [x for x in b.args.pallas_configs.split(",") if x]
    s0 = b.s0
    for pc in configs:
        bk, nw = (int(x) for x in pc.split("x"))
        b.attempt(f"score_pallas_b{bk}_w{nw}",
                  lambda bk=bk, nw=nw: b.timed(b.score_loop(lambda m, c: m.score_hak(s0, c)),
                                               W.model_fn(b.wm, impl="pallas", block_k=bk, num_warps=nw),
                                               b.cand0) * 1e6)
    if configs:  # the action prefetch, on and off
        from mqvae_jax.world.pallas_rollout import score_hak_pallas

        for pf in (True, False):
            b.us[f"score_pallas_prefetch_{pf}"] = b.timed(
                b.score_loop(lambda w, c, pf=pf: score_hak_pallas(w, s0, c, prefetch=pf)), b.wm, b.cand0) * 1e6


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    b = _Parts(args)
    time_sampling(b)
    time_refits(b)
    if b.gpu:
        time_pallas_selection(b)
    time_variants(b)
    time_plan_fit(b)
    time_pallas_configs(b)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(b.out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
