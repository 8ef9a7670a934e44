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
of CEMOptimizer's clipped-normal path (reported as ``impl`` in the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from _bench import best_time_s, wall_times  # noqa: F401  (scripts/ is on sys.path when this runs as a script)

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


# Masked / unmasked pairs of the paper: the same networks, |Z| before and after masking.
PAIRS = {"highway nets": ("sim50", "sim8"), "stretch-reach nets": ("exp30", "exp6")}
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


def summary(results):
    """Masked vs unmasked per network size: plan times, ratios, iterations per budget, mbrl-lib."""
    out = {}
    for label, (un, ma) in PAIRS.items():
        if un not in results["settings"] or ma not in results["settings"]:
            continue
        ru, rm = results["settings"][un], results["settings"][ma]
        row = {"unmasked": un, "masked": ma, "ideal_ratio_nominal_flops": ru["nominal_gflop"] / rm["nominal_gflop"]}
        if "computed_gflop" in ru and "computed_gflop" in rm:
            row["ideal_ratio_computed_flops"] = ru["computed_gflop"] / rm["computed_gflop"]
        for key in ("default", "best"):
            vu = "default" if key == "default" else ru["best_variant"]
            vm = "default" if key == "default" else rm["best_variant"]
            if "median_s" in ru["jax"].get(vu, {}) and "median_s" in rm["jax"].get(vm, {}):
                tu, tm = ru["jax"][vu]["median_s"], rm["jax"][vm]["median_s"]
                row[key] = {"variants": [vu, vm], "unmasked_s": tu, "masked_s": tm, "ratio": tu / tm}
        row["iterations"] = {s: r.get("realtime_iterations", {}) for s, r in ((un, ru), (ma, rm))}
        if "median_s" in ru.get("mbrl", {}) and "median_s" in rm.get("mbrl", {}):
            row["mbrl"] = {"unmasked_s": ru["mbrl"]["median_s"], "masked_s": rm["mbrl"]["median_s"],
                           "ratio": ru["mbrl"]["median_s"] / rm["mbrl"]["median_s"], "threads": ru["mbrl"]["threads"],
                           "mbrl_over_ours_best": [ru["ratio_mbrl_over_jax_best"], rm["ratio_mbrl_over_jax_best"]]}
        out[label] = row
    return out


def print_summary(summ):
    for label, row in summ.items():
        print(f"{label}: |Z| {row['unmasked']} vs {row['masked']}  ideal ratio {row['ideal_ratio_nominal_flops']:.2f} "
              f"(nominal FLOPs) / {row.get('ideal_ratio_computed_flops', float('nan')):.2f} (FLOPs computed)")
        for key in ("default", "best"):
            if key in row:
                r = row[key]
                print(f"  {key:7s} ({r['variants'][0]} / {r['variants'][1]}): unmasked {r['unmasked_s'] * 1e3:.1f} ms, "
                      f"masked {r['masked_s'] * 1e3:.1f} ms, unmasked / masked {r['ratio']:.2f}")
        for s, it in row["iterations"].items():
            print("  " + s + " iterations (" + str(it.get("variant")) + f", budgets x {it.get('budget_scale', 1.0)}): " +
                  ", ".join(f"{b} s: {v['iterations']}" for b, v in it.items() if isinstance(v, dict)))
        if "mbrl" in row:
            m = row["mbrl"]
            print(f"  mbrl-lib ({m['threads']} torch threads): unmasked {m['unmasked_s'] * 1e3:.1f} ms, "
                  f"masked {m['masked_s'] * 1e3:.1f} ms, unmasked / masked {m['ratio']:.2f}; mbrl-lib / ours (best) "
                  f"{m['mbrl_over_ours_best'][0]:.2f}x, {m['mbrl_over_ours_best'][1]:.2f}x")


# ----------------------------------------------------------------------------- torch worker


def torch_worker(npz_path, cfg_json):
    """Runs in the benchmark venv: mbrl-lib CEMOptimizer over the world model in the npz."""
    import numpy as np
    import torch
    import torch.nn.functional as Fn

    cfg = json.loads(cfg_json)
    torch.set_num_threads(cfg["torch_threads"] or os.cpu_count())
    dev = torch.device(cfg["torch_device"])
    data = np.load(npz_path)

    def net(prefix, n_hidden):
        layers = [tuple(torch.tensor(data[f"{prefix}{i}_{k}"], device=dev) for k in ("w", "b", "g", "be"))
                  for i in range(n_hidden)]
        return layers, (torch.tensor(data[f"{prefix}m_w"], device=dev), torch.tensor(data[f"{prefix}m_b"], device=dev))

    dyn, rew = net("dyn", len(cfg["dyn"])), net("rew", len(cfg["rew"]))

    def mlp(x, n):
        for w, b, g, be in n[0]:
            x = torch.tanh(Fn.layer_norm(x @ w + b, (w.shape[1],), g, be, eps=1e-6))
        return x @ n[1][0] + n[1][1]

    S, H = cfg["S"], cfg["H"]
    s0 = torch.tensor(data["s0"], device=dev)

    def obj(pop):  # [K, H, A] -> [K]
        s = s0.expand(pop.shape[0], S)
        total = torch.zeros(pop.shape[0], device=dev)
        for h in range(H):
            x = torch.cat([s, pop[:, h]], dim=1)
            total = total + mlp(x, rew)[:, 0]
            s = mlp(x, dyn)
        return total

    try:
        from mbrl.planning import CEMOptimizer
        impl = "mbrl-lib " + __import__("mbrl").__version__
    except Exception as e:  # noqa: BLE001 - any import failure means: use the copy
        CEMOptimizer = _inline_cem_optimizer(torch, np)
        impl = f"inline copy of mbrl-lib CEMOptimizer, clipped normal ({type(e).__name__})"
    opt = CEMOptimizer(num_iterations=cfg["iters"], elite_ratio=0.01, population_size=cfg["K"],
                       lower_bound=[[-1.0] * A_DIM] * H, upper_bound=[[1.0] * A_DIM] * H, alpha=0.4,
                       device=dev, clipped_normal=True)
    x0 = torch.zeros(H, A_DIM, device=dev)
    times = []
    with torch.no_grad():
        for i in range(cfg["repeats"] + 2):
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            sol = opt.optimize(obj, x0)
            first = sol[0].cpu().numpy()
            dt = time.perf_counter() - t
            if i >= 2:  # two warm-up plans (allocator, cuBLAS handles)
                times.append(dt)
        check = obj(torch.tensor(data["check"], device=dev)).cpu().numpy().tolist()
    print(json.dumps({"impl": impl, "torch": torch.__version__, "device": str(dev), "times": times,
                      "threads": torch.get_num_threads(),
                      "first_action": first.tolist(), "check_scores": check}))


def _inline_cem_optimizer(torch, np):
    class CEMOptimizer:  # mbrl-lib 0.2.0 mbrl/planning/trajectory_opt.py, clipped_normal=True path
        def __init__(self, num_iterations, elite_ratio, population_size, lower_bound, upper_bound, alpha,
                     device, return_mean_elites=False, clipped_normal=True):
            self.num_iterations, self.population_size, self.alpha = num_iterations, population_size, alpha
            self.elite_num = np.ceil(population_size * elite_ratio).astype(np.int32)
            self.lower_bound = torch.tensor(lower_bound, device=device, dtype=torch.float32)
            self.upper_bound = torch.tensor(upper_bound, device=device, dtype=torch.float32)
            self.device, self.return_mean_elites = device, return_mean_elites

        def optimize(self, obj_fun, x0):
            mu, dispersion = x0.clone(), torch.ones_like(x0)
            best_solution, best_value = torch.empty_like(mu), -np.inf
            population = torch.zeros((self.population_size,) + x0.shape).to(device=self.device)
            for _ in range(self.num_iterations):
                pop = mu + dispersion * torch.randn_like(population)
                pop = torch.where(pop > self.lower_bound, pop, self.lower_bound)
                population = torch.where(pop < self.upper_bound, pop, self.upper_bound)
                values = obj_fun(population)
                values[values.isnan()] = -1e-10
                best_values, elite_idx = values.topk(self.elite_num)
                elite = population[elite_idx]
                mu = self.alpha * mu + (1 - self.alpha) * torch.mean(elite, dim=0)
                dispersion = self.alpha * dispersion + (1 - self.alpha) * torch.std(elite, dim=0)
                if best_values[0] > best_value:
                    best_value = best_values[0]
                    best_solution = population[elite_idx[0]].clone()
            return mu if self.return_mean_elites else best_solution

    return CEMOptimizer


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


def export_weights(W, np, wm, path, s0, check):
    arrays = {"s0": np.asarray(s0), "check": np.asarray(check)}
    for prefix, params, n in (("dyn", wm.dyn_params, len(wm.dyn_hidden)), ("rew", wm.rew_params, len(wm.rew_hidden))):
        hidden, (wm_, bm) = W.mlp_layers(params, n)
        for i, (w, b, g, be) in enumerate(hidden):
            arrays.update({f"{prefix}{i}_w": w, f"{prefix}{i}_b": b, f"{prefix}{i}_g": g, f"{prefix}{i}_be": be})
        arrays.update({f"{prefix}m_w": wm_, f"{prefix}m_b": bm})
    np.savez(path, **{k: np.asarray(v, np.float32) for k, v in arrays.items()})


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


def main(argv=None):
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
                    help="also plan with the K candidates split over this many devices (issue: multi-GPU)")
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
    args = ap.parse_args(argv)
    if not args.budget_scale > 0:
        ap.error(f"--budget-scale: must be > 0, got {args.budget_scale}")
    if args.torch_worker:
        return torch_worker(*args.torch_worker)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from mqvae_jax.plan import cem as P

    from mqvae_jax.plan.realtime import RealtimeCEM
    from mqvae_jax import world as W

    if args.ensemble:
        try:
            sizes = sorted({int(e) for e in args.ensemble.split(",") if e})
        except ValueError:
            ap.error(f"--ensemble: a comma list of ensemble sizes, got {args.ensemble!r}")
        if not sizes or sizes[0] != 1:
            ap.error(f"--ensemble: needs 1 (the baseline) and sizes >= 1, got {args.ensemble!r}")
        dev = jax.devices()[0]
        results = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__, "cpu_count": os.cpu_count(),
                   "K": args.K, "repeats": args.repeats, "ensemble_sizes": sizes}
        print(f"device {results['device']}  jax {jax.__version__}  ensemble sizes {sizes}", flush=True)
        results["ensemble"] = ensemble_bench(args, sizes, jax, jnp, np, P, W)
        Path(args.out).write_text(json.dumps(results, indent=2))
        print(f"wrote {args.out}")
        return 0
    if args.variants is None:
        args.variants = DEFAULT_VARIANTS if jax.default_backend() == "cpu" else GPU_VARIANTS
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            raise SystemExit(f"--variants: unknown variant {v!r} (choose from {sorted(VARIANTS)})")
    dev = jax.devices()[0]
    n_roof = args.roofline_n or (2048 if jax.default_backend() == "cpu" else 8192)
    roof = roofline(jax, jnp, n_roof)
    results = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__, "cpu_count": os.cpu_count(),
               "roofline_gflops": roof, "roofline_n": n_roof, "K": args.K, "repeats": args.repeats, "settings": {}}
    print(f"device {results['device']}  jax {jax.__version__}  matmul roofline {roof} GFLOP/s (n={n_roof})", flush=True)

    for name in [s for s in args.settings.split(",") if s]:
        st_cfg = SETTINGS[name]
        S, H, iters = st_cfg["S"], st_cfg["H"], st_cfg["iters"]
        cfg = P.CEMConfig(horizon=H, max_iterations=iters, num_candidates=args.K, elite_ratio=0.01, smoothing=0.4,
                          selection=args.selection)
        wm = perturbed_world_model(W, jax, np, S, st_cfg["dyn"], st_cfg["rew"], args.seed)
        s0 = jnp.asarray(np.random.default_rng(args.seed + 1).normal(size=S).astype(np.float32))
        check = jax.random.uniform(jax.random.PRNGKey(7), (256, H, A_DIM), minval=-1, maxval=1)
        flops = nominal_flops(S, st_cfg["dyn"], st_cfg["rew"], args.K, H, iters)
        res = {"config": {**st_cfg, "K": args.K}, "nominal_gflop": flops / 1e9, "jax": {}}
        base_model = jax.tree_util.Partial(lambda m, s, a: (m.dynamics(s, a)[0], m.reward(s, a)[0]), wm)
        score = jax.jit(lambda m, c: P.scores_hak(m, s0, jnp.transpose(c, (1, 2, 0))))
        ref_scores = np.asarray(score(base_model, check))
        devs = jax.devices()[: args.devices] if args.devices > 1 else None
        if devs is not None and len(devs) < args.devices:
            raise SystemExit(f"--devices {args.devices}: only {len(devs)} devices present")
        # Elite-set agreement: one population of K candidates from the initial proposal,
        # scored by the float32 reference; a variant must rank the same elites and score them
        # alike (bfloat16 operands are the case this guards).
        pop = P.sample_hak(cfg, P.init_state(cfg, 0), jax.random.PRNGKey(11))
        score_pop = jax.jit(lambda m, c: P.scores_hak(m, s0, c))
        ref_pop = np.asarray(score_pop(base_model, pop))
        n_el = cfg.num_elites
        ref_elites = np.argsort(-ref_pop, kind="stable")[:n_el]
        fused = W.model_fn(wm).use_fused()
        res["computed_gflop"] = computed_flops(S, st_cfg["dyn"], st_cfg["rew"], args.K, H, iters, fused) / 1e9
        res["default_layout"] = dict(zip(("layout", "chunk"), W.default_rollout_layout(wm, jax.default_backend())),
                                     fused=fused)
        runs = []  # (label, variant, placement, model)
        for v, placement in [(v, p) for v in variants for p in ([None] + ([devs] if devs else []))]:
            model = base_model if VARIANTS[v] is None else W.model_fn(wm, **VARIANTS[v])
            state = P.init_state(cfg, 0)
            label = v if placement is None else f"{v}@{len(placement)}dev"
            try:  # a variant that does not compile on this backend is reported, not fatal
                err = float(np.max(np.abs(np.asarray(score(model, check)) - ref_scores)))
                sc = np.asarray(score_pop(model, pop))
                t = time.perf_counter()
                P.plan_and_act(cfg, model, s0, state, iters, devices=placement)
                compile_s = time.perf_counter() - t
            except Exception as e:  # noqa: BLE001
                res["jax"][label] = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
                print(f"  {name:6s} {label:11s} FAILED: {res['jax'][label]['error']}", flush=True)
                continue
            elites = np.argsort(-sc, kind="stable")[:n_el]
            res["jax"][label] = {"max_abs_score_err_vs_base": err, "first_call_s": compile_s, "times_s": [],
                                 "elite_overlap": len(set(elites.tolist()) & set(ref_elites.tolist())) / n_el,
                                 "max_abs_elite_score_err": float(np.max(np.abs(sc[ref_elites] - ref_pop[ref_elites])))}
            runs.append((label, v, placement, model, state))
        # Interleaved: round r times every variant once, so load from other jobs on the
        # machine falls on all variants alike rather than on whichever ran during it.
        for _ in range(args.repeats):
            for label, v, placement, model, state in runs:
                t = time.perf_counter()
                P.plan_and_act(cfg, model, s0, state, iters, devices=placement)
                res["jax"][label]["times_s"].append(time.perf_counter() - t)
        for label, v, placement, model, state in runs:
            r = res["jax"][label]
            ts = r["times_s"]
            med = statistics.median(ts)
            r.update(median_s=med, min_s=min(ts), gflops=flops / med / 1e9)
            extra = ""
            if placement is not None and "median_s" in res["jax"].get(v, {}):
                r["speedup_vs_1_device"] = res["jax"][v]["median_s"] / med
                extra = f"  {res['jax'][v]['median_s'] / med:.2f}x one device"
            print(f"  {name:6s} {label:11s} plan {med * 1e3:8.2f} ms (min {min(ts) * 1e3:.2f})  "
                  f"{flops / med / 1e9:7.1f} GFLOP/s  score err {r['max_abs_score_err_vs_base']:.1e}  "
                  f"elites {r['elite_overlap']:.2f} (err {r['max_abs_elite_score_err']:.1e}){extra}", flush=True)
        best = min((v for v in res["jax"] if "median_s" in res["jax"][v] and "@" not in v),
                   key=lambda v: res["jax"][v]["median_s"])
        res["best_variant"] = best
        res["default_check"] = default_check(res, args.default_tolerance)
        if res["default_check"] is not None:
            dc = res["default_check"]
            print(f"  {name:6s} default / base {dc['default_over_base']:.3f} -> {'ok' if dc['ok'] else 'SLOWER'}"
                  f" (fastest measured: {best})", flush=True)
        # Iterations in the paper's budgets with the planner a user gets (the default rollout,
        # when measured), else the fastest variant.
        rt_v = "default" if "median_s" in res["jax"].get("default", {}) else best
        model = base_model if VARIANTS[rt_v] is None else W.model_fn(wm, **VARIANTS[rt_v])
        res["realtime_iterations"] = {"variant": rt_v, "budget_scale": args.budget_scale}
        for budget in BUDGETS:
            rt = RealtimeCEM(model, P.CEMConfig(horizon=H, max_iterations=10_000, num_candidates=args.K,
                                                  selection=args.selection), budget * args.budget_scale)
            counts, elapsed = [], []
            for _ in range(5):
                _, info = rt.act(s0)
                counts.append(info["iterations"])
                elapsed.append(info["elapsed_s"])
            res["realtime_iterations"][str(budget)] = {"iterations": counts, "elapsed_s": elapsed}
        print(f"  {name:6s} {rt_v}: iterations in 0.1 s {res['realtime_iterations']['0.1']['iterations']}, "
              f"in 0.56 s {res['realtime_iterations']['0.56']['iterations']}", flush=True)

        if not args.device_only:
            with tempfile.TemporaryDirectory() as tmp:
                npz = Path(tmp) / "weights.npz"
                export_weights(W, np, wm, npz, s0, check)
                wcfg = {"S": S, "H": H, "iters": iters, "K": args.K, "dyn": st_cfg["dyn"], "rew": st_cfg["rew"],
                        "repeats": args.repeats, "torch_device": args.torch_device,
                        "torch_threads": args.torch_threads}
                proc = subprocess.run([args.torch_python, str(Path(__file__).resolve()), "--torch-worker", str(npz),
                                       json.dumps(wcfg)], capture_output=True, text=True)
            if proc.returncode != 0:
                res["mbrl"] = {"error": proc.stderr[-2000:]}
                print(f"  {name:6s} mbrl-lib FAILED: {proc.stderr[-500:]}", flush=True)
            else:
                tr = json.loads(proc.stdout.strip().splitlines()[-1])
                med = statistics.median(tr["times"])
                err = float(np.max(np.abs(np.asarray(tr["check_scores"]) - ref_scores)))
                res["mbrl"] = {"impl": tr["impl"], "torch": tr["torch"], "device": tr["device"],
                               "threads": tr["threads"], "median_s": med,
                               "min_s": min(tr["times"]), "gflops": flops / med / 1e9,
                               "max_abs_score_err_vs_jax": err}
                jbest = res["jax"][best]["median_s"]
                res["ratio_mbrl_over_jax_best"] = med / jbest
                for v in ("base", "default"):
                    if "median_s" in res["jax"].get(v, {}):
                        res[f"ratio_mbrl_over_jax_{v}"] = med / res["jax"][v]["median_s"]
                print(f"  {name:6s} mbrl-lib ({tr['impl']}, {tr['device']}) plan {med * 1e3:8.2f} ms  "
                      f"{flops / med / 1e9:7.1f} GFLOP/s  score err vs JAX {err:.1e}  "
                      f"ratio mbrl/jax-best {med / jbest:.2f}x", flush=True)
        results["settings"][name] = res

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
