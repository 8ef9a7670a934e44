#!/usr/bin/env python
"""Full-plan latency of the JAX CEM planner vs mbrl-lib's CEMOptimizer on the same network.

For each of the paper's settings (|Z| = 50 / 8: K = 10,000, H = 10, 10 iterations, dynamics
(50, 50), reward (20, 10); |Z| = 30 / 6: H = 5, 20 iterations, (10, 10) / (10, 10)) this

1. builds one world model with fixed random weights (LayerNorm affines perturbed so nothing
   passes by symmetry) and times a full plan (all iterations, one dispatch, plus the
   device-to-host copy of the first action) for several JAX rollout variants;
2. checks every variant's candidate scores against the straightforward version;
3. runs the real-time driver with budgets 0.1 s and 0.56 s (no iteration cap) and reports how
   many iterations fit;
4. runs mbrl-lib's ``mbrl.planning.CEMOptimizer`` (PyTorch) over the *same* weights, in a
   separate process started with ``--torch-python`` (the benchmark venv on CPU), and checks
   its scores of the same candidates against JAX's;
5. measures a large-matmul roofline of the device and reports GFLOP/s of each variant
   (nominal FLOPs of the unfused model, so fused variants can exceed the FLOPs they do).

Usage::

    python scripts/bench_cem.py --out results.json                       # CPU, with mbrl-lib
    python scripts/bench_cem.py --out results.json --device-only         # JAX only
    python scripts/bench_cem.py --out gpu.json --torch-device cuda --torch-python python3

Ensembles (``--ensemble 1,5``): instead of the above, the full-plan time of the default rollout
for each ensemble size ``E`` (members with their own random weights), with expectation
propagation, TS-inf, and TS-inf with the disagreement penalty, and each one's ratio to ``E = 1``,
all in one run (rounds interleaved)::

    python scripts/bench_cem.py --out ens.json --ensemble 1,5 --settings exp30,exp6,sim50,sim8 --repeats 3

Without mbrl installed for ``--torch-python`` the torch worker falls back to a verbatim copy
of CEMOptimizer's clipped-normal path (reported as ``impl`` in the JSON). mbrl-lib's side (the
weights export, the worker, its fallback copy) is ``scripts/_bench_mbrl.py``; the masked vs
unmasked summary printed at the end is ``scripts/_bench_cem_summary.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from types import SimpleNamespace

from _bench import best_time_s, host_devices, wall_times  # noqa: F401  (scripts/ is on sys.path when this runs as a script)
from _bench_cem_summary import PAIRS, print_summary, summary  # noqa: F401 - PAIRS: importable from here as before

SETTINGS = {
    "sim50": dict(S=50, dyn=(50, 50), rew=(20, 10), H=10, iters=10, budget=0.1),
    "sim8": dict(S=8, dyn=(50, 50), rew=(20, 10), H=10, iters=10, budget=0.1),
    "exp30": dict(S=30, dyn=(10, 10), rew=(10, 10), H=5, iters=20, budget=0.56),
    "exp6": dict(S=6, dyn=(10, 10), rew=(10, 10), H=5, iters=20, budget=0.56),
}
A_DIM = 2
# name -> kwargs of mqvae_jax.world.model_fn (None: the straightforward version)
VARIANTS = {
    "base": None,  # vmap(flax apply of dynamics / reward means) scanned over the horizon
    "default": dict(),  # world_model.model_fn defaults on this backend
    "generic": dict(layout="generic"),  # base through model_fn (the hand-written __call__)
    "kf": dict(layout="kf", chunk=0),
    "fk": dict(layout="fk", chunk=0),
    "kf_c1000": dict(layout="kf", chunk=1000),
    "kf_c500": dict(layout="kf", chunk=500),
    "kf_c2500": dict(layout="kf", chunk=2500),
    "fk_c1000": dict(layout="fk", chunk=1000),
    "kf_c1000_nofuse": dict(layout="kf", chunk=1000, fuse="no"),
    "kf_c1000_xlatanh": dict(layout="kf", chunk=1000, tanh="xla"),
    "kf_xlatanh": dict(layout="kf", chunk=0, tanh="xla"),
    "kf_c2500_xlatanh": dict(layout="kf", chunk=2500, tanh="xla"),
    "fk_c2500_xlatanh": dict(layout="fk", chunk=2500, tanh="xla"),
    "fk_xlatanh": dict(layout="fk", chunk=0, tanh="xla"),
    "fk_c2500": dict(layout="fk", chunk=2500),
    "kf_c2500_nocenter": dict(layout="kf", chunk=2500, center=False),  # LayerNorm's mean reduced in the loop
    "fk_nocenter": dict(layout="fk", chunk=0, center=False),
    "kf_c2500_bf16": dict(layout="kf", chunk=2500, dtype="bfloat16"),
    "kf_bf16": dict(layout="kf", chunk=0, dtype="bfloat16"),
    "fk_bf16": dict(layout="fk", chunk=0, dtype="bfloat16"),
    # one Pallas kernel per iteration for the whole horizon (mqvae_jax/pallas_rollout.py)
    "pallas": dict(impl="pallas"),  # 64 candidates / program, 4 warps, rational tanh
    "pallas_b32": dict(impl="pallas", block_k=32),
    "pallas_b32_w2": dict(impl="pallas", block_k=32, num_warps=2),
    "pallas_b16_w1": dict(impl="pallas", block_k=16, num_warps=1),
    "pallas_b128": dict(impl="pallas", block_k=128),
    "pallas_b128_w8": dict(impl="pallas", block_k=128, num_warps=8),
    "pallas_xlatanh": dict(impl="pallas", tanh="xla"),
    "pallas_approx": dict(impl="pallas", tanh="approx"),  # PTX tanh.approx.f32 (GPU only)
    "pallas_bf16": dict(impl="pallas", dtype="bfloat16"),
    "pallas_nofuse": dict(impl="pallas", fuse="no"),
}
DEFAULT_VARIANTS = ("base,default,generic,kf,fk,kf_c1000,kf_c2500,fk_c2500,kf_c2500_nocenter,fk_nocenter,"
                    "kf_c2500_bf16,fk_bf16")
GPU_VARIANTS = ("base,kf,fk,kf_xlatanh,fk_xlatanh,kf_bf16,fk_bf16,kf_c2500,pallas,pallas_b32,pallas_b32_w2,"
                "pallas_b16_w1,pallas_b128,pallas_b128_w8,pallas_xlatanh,pallas_approx,pallas_bf16,pallas_nofuse")


def nominal_flops(S, dyn, rew, K, H, iters):
    """2 * MACs of the plain (unfused, means-only) model over a full plan."""
    def macs(hidden, out):
        sizes = [S + A_DIM, *hidden, out]
        return sum(sizes[i] * sizes[i + 1] for i in range(len(sizes) - 1))
    return 2.0 * (macs(dyn, S) + macs(rew, 1)) * K * H * iters


def computed_flops(S, dyn, rew, K, H, iters, fused):
    """2 * MACs the hand-written rollout (``WorldModelFn.score_hak``) does over a full plan:
    the action part of the shared first layer as ``A`` FMAs per unit, the state part as
    ``S x F`` (or, ``fused``, the mean head folded into it: one ``h_L x F`` matmul instead of
    ``h_L x S + S x F``), and no dynamics on the last step. The FLOP-proportional ideal of
    the masked / unmasked ratio is the ratio of these, not of the nominal FLOPs."""
    F = dyn[0] + rew[0]

    def chain(hidden):
        return sum(hidden[i] * hidden[i + 1] for i in range(len(hidden) - 1))

    rew_tail = chain(rew) + rew[-1]
    dyn_tail = chain(dyn) + (dyn[-1] * F if fused else dyn[-1] * S)
    first = A_DIM * F + (0 if fused else S * F)
    last = A_DIM * rew[0] + (0 if fused else S * rew[0]) + rew_tail  # reward only
    return 2.0 * ((H - 1) * (first + dyn_tail + rew_tail) + last) * K * iters


BUDGETS = (0.1, 0.56)  # the paper's control periods (highway 10 Hz; stretch-reach after encoding)


def default_check(res, tolerance):
    """The rule the defaults are held to: on every setting the ``default`` variant is within
    ``tolerance`` of ``base`` or faster. The ratio is the median over rounds of
    ``default / base`` timed in the same round (the rounds interleave the variants), so load
    that comes and goes on a shared machine falls on both sides of each ratio. ``None`` if
    either variant is missing."""
    j = res["jax"]
    if "median_s" not in j.get("default", {}) or "median_s" not in j.get("base", {}):
        return None
    ratio = statistics.median(d / b for d, b in zip(j["default"]["times_s"], j["base"]["times_s"]))
    return {"default_over_base": ratio, "ok": ratio <= 1.0 + tolerance, "tolerance": tolerance,
            "fastest": res["best_variant"]}


# ----------------------------------------------------------------------------- JAX side


def roofline(jax, jnp, n):
    """GFLOP/s of an n x n float32 (and bfloat16 off-CPU) matmul on the default device."""
    out = {}
    dtypes = ["float32"] + (["bfloat16"] if jax.default_backend() != "cpu" else [])
    for dt in dtypes:
        a = jax.random.normal(jax.random.PRNGKey(0), (n, n)).astype(dt)
        out[dt] = 2 * n ** 3 / best_time_s(jax.jit(lambda x: x @ x), a) / 1e9
    return out


def perturbed_world_model(W, jax, np, S, dyn, rew, seed):
    cfg = W.WorldModelConfig(dyn_hidden=dyn, rew_hidden=rew)
    wm = W.init_world_model(S, A_DIM, cfg, jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    leaves, tdef = jax.tree.flatten(wm)
    return jax.tree.unflatten(tdef, [x + 0.1 * rng.normal(size=x.shape).astype(np.float32) for x in leaves])


# (label, propagation, disagreement_penalty) timed for every ensemble size E > 1
ENSEMBLE_MODES = (("expectation", "expectation", 0.0), ("ts_inf", "ts_inf", 0.0), ("ts_inf_kappa1", "ts_inf", 1.0))


def ensemble_bench(args, sizes, jax, jnp, np, P, W):
    """Full-plan time of the default rollout for each ensemble size in ``sizes`` (1 first), every
    propagation mode, and the ratio to one model; rounds interleave the variants."""
    out = {}
    for name in [s for s in args.settings.split(",") if s]:
        st_cfg = SETTINGS[name]
        S, H, iters = st_cfg["S"], st_cfg["H"], st_cfg["iters"]
        cfg = P.CEMConfig(horizon=H, max_iterations=iters, num_candidates=args.K, elite_ratio=0.01, smoothing=0.4,
                          selection=args.selection)
        s0 = jnp.asarray(np.random.default_rng(args.seed + 1).normal(size=S).astype(np.float32))
        members = [perturbed_world_model(W, jax, np, S, st_cfg["dyn"], st_cfg["rew"], args.seed + e)
                   for e in range(max(sizes))]
        runs = []
        for E in sizes:
            modes = [("single", "expectation", 0.0)] if E == 1 else ENSEMBLE_MODES
            wm = members[0] if E == 1 else W.stack_world_models(members[:E])
            for mode, prop, kappa in modes:
                model = W.model_fn(wm, propagation=prop, disagreement_penalty=kappa)
                state = P.init_state(cfg, 0)
                runs.append((f"E{E}_{mode}", lambda m=model, st=state: P.plan_and_act(cfg, m, s0, st, iters)))
        res = {"config": {**st_cfg, "K": args.K}, "plans": {}}
        for label, call in runs:
            res["plans"][label] = {"first_call_s": wall_times(call, 1, warmup=0)[0], "times_s": []}
        for _ in range(args.repeats):
            for label, call in runs:
                res["plans"][label]["times_s"] += wall_times(call, 1, warmup=0)
        base = statistics.median(res["plans"]["E1_single"]["times_s"])
        for label, r in res["plans"].items():
            r["median_s"] = statistics.median(r["times_s"])
            r["over_E1"] = r["median_s"] / base
            print(f"  {name:6s} {label:18s} plan {r['median_s'] * 1e3:9.2f} ms (min {min(r['times_s']) * 1e3:.2f})  "
                  f"x{r['over_E1']:.2f} of E=1", flush=True)
        out[name] = res
    return out


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's command line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="bench_cem.json")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--variants", default=None,
                    help=f"comma list of {sorted(VARIANTS)} (default: a CPU or a GPU set by backend)")
    ap.add_argument("--K", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--device-only", action="store_true", help="skip the mbrl-lib / torch part")
    ap.add_argument("--torch-device", default="cpu")
    ap.add_argument("--torch-threads", type=int, default=0,
                    help="torch intra-op threads (0: all cores; 1 avoids OpenMP spin on a loaded machine)")
    ap.add_argument("--torch-python", default=str(Path(__file__).resolve().parents[1] / ".bench_venv/bin/python"))
    ap.add_argument("--roofline-n", type=int, default=0, help="matmul size (0: 2048 on CPU, 8192 otherwise)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", type=int, default=1,
                    help="also plan with the K candidates split over this many devices: GPUs, or on a CPU that many "
                         "host devices, one core each (sets XLA_FLAGS=--xla_force_host_platform_device_count=N "
                         "unless XLA_FLAGS names a count)")
    ap.add_argument("--selection", default="top_k", choices=["top_k", "pallas"],
                    help="CEM elite selection (CEMConfig.selection) of the JAX planner")
    ap.add_argument("--budget-scale", type=float, default=1.0,
                    help="real-time budgets are the paper's 0.1 / 0.56 s times this (evaluate.budget_scale: "
                         "below 1 emulates a slower controller)")
    ap.add_argument("--default-tolerance", type=float, default=0.05,
                    help="the default variant may be this fraction slower than base before the check fails")
    ap.add_argument("--check-default", action="store_true",
                    help="exit 1 if on some setting the default variant is slower than base (beyond the tolerance)")
    ap.add_argument("--ensemble", default="",
                    help="comma list of ensemble sizes (e.g. 1,5): time the plan for each instead of the variants")
    ap.add_argument("--torch-worker", nargs=2, metavar=("NPZ", "CFG_JSON"), help=argparse.SUPPRESS)
    return ap


def run_ensembles(args, ap) -> int:
    """``--ensemble``: the ensemble sizes' plan times (:func:`ensemble_bench`) into ``--out``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mqvae_jax.plan import cem as P
    from mqvae_jax import world as W

    try:
        sizes = sorted({int(e) for e in args.ensemble.split(",") if e})
    except ValueError:
        ap.error(f"--ensemble: a comma list of ensemble sizes, got {args.ensemble!r}")
    if not sizes or sizes[0] != 1:
        ap.error(f"--ensemble: needs 1 (the baseline) and sizes >= 1, got {args.ensemble!r}")
    dev = jax.devices()[0]
    results = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__, "cpu_count": os.cpu_count(),
               "devices": len(jax.devices()), "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "K": args.K, "repeats": args.repeats, "ensemble_sizes": sizes}
    print(f"device {results['device']}  jax {jax.__version__}  ensemble sizes {sizes}", flush=True)
    results["ensemble"] = ensemble_bench(args, sizes, jax, jnp, np, P, W)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return 0


def variant_list(args) -> list[str]:
    """The variants to time (``--variants``, or the CPU / GPU default set); unknown names refused."""
    import jax

    if args.variants is None:
        args.variants = DEFAULT_VARIANTS if jax.default_backend() == "cpu" else GPU_VARIANTS
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            raise SystemExit(f"--variants: unknown variant {v!r} (choose from {sorted(VARIANTS)})")
    return variants


def device_results(args) -> dict:
    """The results' header: the device, its matmul roofline, K and repeats (``settings`` still empty)."""
    import jax
    import jax.numpy as jnp

    dev = jax.devices()[0]
    n_roof = args.roofline_n or (2048 if jax.default_backend() == "cpu" else 8192)
    roof = roofline(jax, jnp, n_roof)
    results = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__, "cpu_count": os.cpu_count(),
               "devices": len(jax.devices()), "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "roofline_gflops": roof, "roofline_n": n_roof, "K": args.K, "repeats": args.repeats, "settings": {}}
    print(f"device {results['device']}  jax {jax.__version__}  matmul roofline {roof} GFLOP/s (n={n_roof})", flush=True)
    return results


def prepare_setting(name: str, args) -> SimpleNamespace:
    """What every measurement of setting ``name`` shares: the CEM config, the perturbed world
    model, the start state, the straightforward model's scores of the check candidates and of
    one population (its elite set), the devices to split the candidates over."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mqvae_jax.plan import cem as P
    from mqvae_jax import world as W

    st_cfg = SETTINGS[name]
    S, H, iters = st_cfg["S"], st_cfg["H"], st_cfg["iters"]
    cfg = P.CEMConfig(horizon=H, max_iterations=iters, num_candidates=args.K, elite_ratio=0.01, smoothing=0.4,
                      selection=args.selection)
    wm = perturbed_world_model(W, jax, np, S, st_cfg["dyn"], st_cfg["rew"], args.seed)
    s0 = jnp.asarray(np.random.default_rng(args.seed + 1).normal(size=S).astype(np.float32))
    check = jax.random.uniform(jax.random.PRNGKey(7), (256, H, A_DIM), minval=-1, maxval=1)
    flops = nominal_flops(S, st_cfg["dyn"], st_cfg["rew"], args.K, H, iters)
    base_model = jax.tree_util.Partial(lambda m, s, a: (m.dynamics(s, a)[0], m.reward(s, a)[0]), wm)
    score = jax.jit(lambda m, c: P.scores_hak(m, s0, jnp.transpose(c, (1, 2, 0))))
    ref_scores = np.asarray(score(base_model, check))
    devs = jax.devices()[: args.devices] if args.devices > 1 else None
    if devs is not None and len(devs) < args.devices:
        raise SystemExit(f"--devices {args.devices}: only {len(devs)} devices present (XLA_FLAGS sets another count?)")
    # Elite-set agreement: one population of K candidates from the initial proposal,
    # scored by the float32 reference; a variant must rank the same elites and score them
    # alike (bfloat16 operands are the case this guards).
    pop = P.sample_hak(cfg, P.init_state(cfg, 0), jax.random.PRNGKey(11))
    score_pop = jax.jit(lambda m, c: P.scores_hak(m, s0, c))
    ref_pop = np.asarray(score_pop(base_model, pop))
    n_el = cfg.num_elites
    ref_elites = np.argsort(-ref_pop, kind="stable")[:n_el]
    return SimpleNamespace(name=name, st_cfg=st_cfg, S=S, H=H, A=A_DIM, iters=iters, cfg=cfg, wm=wm, s0=s0,
                           check=check, flops=flops, base_model=base_model, score=score, ref_scores=ref_scores,
                           devs=devs, pop=pop, score_pop=score_pop, ref_pop=ref_pop, n_el=n_el, ref_elites=ref_elites)


def checked_runs(st: SimpleNamespace, variants, res: dict) -> list:
    """Every variant (and, with ``--devices``, its split placement) compiled once and checked
    against the reference scores and elites; ``[(label, variant, placement, model, state)]``
    of those that compiled (a failure is recorded in ``res``, not fatal)."""
    import numpy as np

    from mqvae_jax.plan import cem as P
    from mqvae_jax import world as W

    runs = []  # (label, variant, placement, model)
    for v, placement in [(v, p) for v in variants for p in ([None] + ([st.devs] if st.devs else []))]:
        model = st.base_model if VARIANTS[v] is None else W.model_fn(st.wm, **VARIANTS[v])
        if v == "default" and placement is not None:  # what a split plan runs (evaluate.plan_devices)
            model = W.model_fn(st.wm, split=len(placement))
        state = P.init_state(st.cfg, 0)
        label = v if placement is None else f"{v}@{len(placement)}dev"
        try:  # a variant that does not compile on this backend is reported, not fatal
            err = float(np.max(np.abs(np.asarray(st.score(model, st.check)) - st.ref_scores)))
            sc = np.asarray(st.score_pop(model, st.pop))
            t = time.perf_counter()
            P.plan_and_act(st.cfg, model, st.s0, state, st.iters, devices=placement)
            compile_s = time.perf_counter() - t
        except Exception as e:  # noqa: BLE001
            res["jax"][label] = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
            print(f"  {st.name:6s} {label:11s} FAILED: {res['jax'][label]['error']}", flush=True)
            continue
        elites = np.argsort(-sc, kind="stable")[:st.n_el]
        ref_elites, ref_pop = st.ref_elites, st.ref_pop
        res["jax"][label] = {"max_abs_score_err_vs_base": err, "first_call_s": compile_s, "times_s": [],
                             "elite_overlap": len(set(elites.tolist()) & set(ref_elites.tolist())) / st.n_el,
                             "max_abs_elite_score_err": float(np.max(np.abs(sc[ref_elites] - ref_pop[ref_elites])))}
        runs.append((label, v, placement, model, state))
    return runs


def time_rounds(st: SimpleNamespace, runs, res: dict, repeats: int) -> None:
    """``repeats`` full plans of every run, interleaved: round r times every variant once, so load
    from other jobs on the machine falls on all variants alike rather than on whichever ran
    during it. Then each run's median, minimum and GFLOP/s."""
    from mqvae_jax.plan import cem as P

    for _ in range(repeats):
        for label, v, placement, model, state in runs:
            t = time.perf_counter()
            P.plan_and_act(st.cfg, model, st.s0, state, st.iters, devices=placement)
            res["jax"][label]["times_s"].append(time.perf_counter() - t)
    flops = st.flops
    for label, v, placement, model, state in runs:
        r = res["jax"][label]
        ts = r["times_s"]
        med = statistics.median(ts)
        r.update(median_s=med, min_s=min(ts), gflops=flops / med / 1e9)
        extra = ""
        if placement is not None and "median_s" in res["jax"].get(v, {}):
            r["speedup_vs_1_device"] = res["jax"][v]["median_s"] / med
            extra = f"  {res['jax'][v]['median_s'] / med:.2f}x one device"
        print(f"  {st.name:6s} {label:11s} plan {med * 1e3:8.2f} ms (min {min(ts) * 1e3:.2f})  "
              f"{flops / med / 1e9:7.1f} GFLOP/s  score err {r['max_abs_score_err_vs_base']:.1e}  "
              f"elites {r['elite_overlap']:.2f} (err {r['max_abs_elite_score_err']:.1e}){extra}", flush=True)


def realtime_iterations(st: SimpleNamespace, res: dict, best: str, args, devices=None) -> dict:
    """Iterations in the paper's budgets with the planner a user gets (the default rollout,
    when measured), else the fastest variant; five control steps per budget. ``devices``: each
    iteration's candidates split over them (``RealtimeCEM(devices=...)``)."""
    from mqvae_jax.plan import cem as P
    from mqvae_jax.plan.realtime import RealtimeCEM
    from mqvae_jax import world as W

    rt_v = "default" if "median_s" in res["jax"].get("default", {}) else best
    model = st.base_model if VARIANTS[rt_v] is None else W.model_fn(st.wm, **VARIANTS[rt_v])
    if devices is not None and rt_v == "default":
        model = W.model_fn(st.wm, split=len(devices))
    out = {"variant": rt_v if devices is None else f"{rt_v}@{len(devices)}dev", "budget_scale": args.budget_scale}
    for budget in BUDGETS:
        rt = RealtimeCEM(model, P.CEMConfig(horizon=st.H, max_iterations=10_000, num_candidates=args.K,
                                            selection=args.selection), budget * args.budget_scale, devices=devices)
        counts, elapsed = [], []
        for _ in range(5):
            _, info = rt.act(st.s0)
            counts.append(info["iterations"])
            elapsed.append(info["elapsed_s"])
        out[str(budget)] = {"iterations": counts, "elapsed_s": elapsed}
    print(f"  {st.name:6s} {out['variant']}: iterations in 0.1 s {out['0.1']['iterations']}, "
          f"in 0.56 s {out['0.56']['iterations']}", flush=True)
    return out


def bench_setting(name: str, args, variants) -> dict:
    """One setting: every variant checked and timed, the default check, the iterations in the
    real-time budgets and (unless ``--device-only``) mbrl-lib on the same weights."""
    import jax

    from mqvae_jax import world as W

    st = prepare_setting(name, args)
    res = {"config": {**st.st_cfg, "K": args.K}, "nominal_gflop": st.flops / 1e9, "jax": {}}
    fused = W.model_fn(st.wm).use_fused()
    res["computed_gflop"] = computed_flops(st.S, st.st_cfg["dyn"], st.st_cfg["rew"], args.K, st.H, st.iters,
                                           fused) / 1e9
    res["default_layout"] = dict(zip(("layout", "chunk"), W.default_rollout_layout(st.wm, jax.default_backend())),
                                 fused=fused)
    if st.devs:
        res["default_layout_split"] = dict(zip(("layout", "chunk"), W.default_rollout_layout(
            st.wm, jax.default_backend(), split=len(st.devs))), devices=len(st.devs))
    runs = checked_runs(st, variants, res)
    time_rounds(st, runs, res, args.repeats)
    best = min((v for v in res["jax"] if "median_s" in res["jax"][v] and "@" not in v),
               key=lambda v: res["jax"][v]["median_s"])
    res["best_variant"] = best
    split = [v for v in res["jax"] if "median_s" in res["jax"][v] and "@" in v]
    res["best_split_variant"] = min(split, key=lambda v: res["jax"][v]["median_s"]) if split else None
    res["default_check"] = default_check(res, args.default_tolerance)
    if res["default_check"] is not None:
        dc = res["default_check"]
        print(f"  {name:6s} default / base {dc['default_over_base']:.3f} -> {'ok' if dc['ok'] else 'SLOWER'}"
              f" (fastest measured: {best})", flush=True)
    res["realtime_iterations"] = realtime_iterations(st, res, best, args)
    if st.devs:  # the same driver with each iteration split over the devices (evaluate.plan_devices)
        res["realtime_iterations_split"] = realtime_iterations(st, res, best, args, devices=st.devs)
    if not args.device_only:
        from _bench_mbrl import run_mbrl

        run_mbrl(st, res, best, args, Path(__file__).resolve())
    return res


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.budget_scale > 0:
        ap.error(f"--budget-scale: must be > 0, got {args.budget_scale}")
    if args.torch_worker:
        from _bench_mbrl import torch_worker

        return torch_worker(*args.torch_worker)
    if args.ensemble:
        return run_ensembles(args, ap)
    if args.devices > 1:
        host_devices(args.devices)
    variants = variant_list(args)
    results = device_results(args)
    for name in [s for s in args.settings.split(",") if s]:
        results["settings"][name] = bench_setting(name, args, variants)
    results["summary"] = summary(results)
    print_summary(results["summary"])
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    failed = [n for n, r in results["settings"].items() if r.get("default_check") and not r["default_check"]["ok"]]
    if failed:
        print(f"default check: the default rollout is slower than base on {failed}")
        if args.check_default:
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
