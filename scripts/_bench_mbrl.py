"""mbrl-lib's side of ``scripts/bench_cem.py``: its CEMOptimizer over the benchmark's world model.

:func:`run_mbrl` exports the world model's weights (:func:`export_weights`) and runs
:func:`torch_worker` in a separate process (``bench_cem.py --torch-worker``, with
``--torch-python``: the benchmark venv on the CPU), which plans with mbrl-lib's
``mbrl.planning.CEMOptimizer`` (PyTorch) over the same weights and scores the same check
candidates; without mbrl installed there the worker falls back to a verbatim copy of
CEMOptimizer's clipped-normal path (:func:`_inline_cem_optimizer`, reported as ``impl``).
Nothing here imports JAX at module level: the worker's venv need not have it.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path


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

    S, H, A = cfg["S"], cfg["H"], cfg["A"]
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
                       lower_bound=[[-1.0] * A] * H, upper_bound=[[1.0] * A] * H, alpha=0.4,
                       device=dev, clipped_normal=True)
    x0 = torch.zeros(H, A, device=dev)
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
    """mbrl-lib's ``CEMOptimizer`` (clipped-normal path), verbatim, for a venv without mbrl-lib."""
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


def export_weights(W, np, wm, path, s0, check):
    """The world model's layers, the start state and the check candidates as the worker's npz."""
    arrays = {"s0": np.asarray(s0), "check": np.asarray(check)}
    for prefix, params, n in (("dyn", wm.dyn_params, len(wm.dyn_hidden)), ("rew", wm.rew_params, len(wm.rew_hidden))):
        hidden, (wm_, bm) = W.mlp_layers(params, n)
        for i, (w, b, g, be) in enumerate(hidden):
            arrays.update({f"{prefix}{i}_w": w, f"{prefix}{i}_b": b, f"{prefix}{i}_g": g, f"{prefix}{i}_be": be})
        arrays.update({f"{prefix}m_w": wm_, f"{prefix}m_b": bm})
    np.savez(path, **{k: np.asarray(v, np.float32) for k, v in arrays.items()})


def run_mbrl(st, res: dict, best: str, args, script: Path) -> None:
    """mbrl-lib's plan time for setting ``st`` in a ``--torch-python`` process running ``script
    --torch-worker``, its scores of the check candidates against JAX's, and its ratio to the
    JAX variants; into ``res``."""
    import numpy as np

    from mqvae_jax import world as W

    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "weights.npz"
        export_weights(W, np, st.wm, npz, st.s0, st.check)
        wcfg = {"S": st.S, "H": st.H, "A": st.A, "iters": st.iters, "K": args.K, "dyn": st.st_cfg["dyn"],
                "rew": st.st_cfg["rew"], "repeats": args.repeats, "torch_device": args.torch_device,
                "torch_threads": args.torch_threads}
        proc = subprocess.run([args.torch_python, str(script), "--torch-worker", str(npz), json.dumps(wcfg)],
                              capture_output=True, text=True)
    name, flops = st.name, st.flops
    if proc.returncode != 0:
        res["mbrl"] = {"error": proc.stderr[-2000:]}
        print(f"  {name:6s} mbrl-lib FAILED: {proc.stderr[-500:]}", flush=True)
        return
    tr = json.loads(proc.stdout.strip().splitlines()[-1])
    med = statistics.median(tr["times"])
    err = float(np.max(np.abs(np.asarray(tr["check_scores"]) - st.ref_scores)))
    res["mbrl"] = {"impl": tr["impl"], "torch": tr["torch"], "device": tr["device"],
                   "threads": tr["threads"], "median_s": med,
                   "min_s": min(tr["times"]), "gflops": flops / med / 1e9,
                   "max_abs_score_err_vs_jax": err}
    jbest = res["jax"][best]["median_s"]
    res["ratio_mbrl_over_jax_best"] = med / jbest
    for v in ("base", "default"):
        if "median_s" in res["jax"].get(v, {}):
            res[f"ratio_mbrl_over_jax_{v}"] = med / res["jax"][v]["median_s"]
    split = ""
    if res.get("best_split_variant"):  # --devices: ours over all the split's devices (cores, on a CPU)
        res["ratio_mbrl_over_jax_best_split"] = med / res["jax"][res["best_split_variant"]]["median_s"]
        split = f", mbrl/jax-best-split {res['ratio_mbrl_over_jax_best_split']:.2f}x"
    print(f"  {name:6s} mbrl-lib ({tr['impl']}, {tr['device']}) plan {med * 1e3:8.2f} ms  "
          f"{flops / med / 1e9:7.1f} GFLOP/s  score err vs JAX {err:.1e}  "
          f"ratio mbrl/jax-best {med / jbest:.2f}x{split}", flush=True)
