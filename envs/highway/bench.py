"""Highway benchmarks: simulator step cost, expert planning cost, collection speed, model accuracy.

``python -m envs.highway.bench --out results.json [--candidates 500 2000 10000] [--iterations 5]``

``python -m envs.highway.bench collect --workers 1 0 --planners workers batched --tuples 300 --out c.json``:
collection throughput only, serial against parallel in one run, with the ratio.

Parts that need highway-env (env step, collection, validation) are skipped with a note when it
is not installed (the GPU host); the planning benchmark then runs on a recorded-shape dummy
state, which costs the same as a real one (the model has no data-dependent control flow).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time

import jax
import numpy as np

from envs.highway import expert as X
from envs.highway import kinematics as K
from envs.highway.adapter import make_env, resize_frame
from envs.highway.collect import collect, resolve_parallel
from envs.highway.kinematics import validate_against_env
from envs.highway.vector import default_workers
from mqvae_jax.plan import cem as P


def _have_highway() -> bool:
    try:
        import highway_env  # noqa: F401 - a probe only: highway-env is optional (the GPU host lacks it)
    except ImportError:
        return False
    return True


def bench_env(n_steps: int = 100, vehicles: int = 10) -> dict:
    env = make_env(seed=0, vehicles_count=vehicles)
    t_step = t_render = t_resize = 0.0
    steps = 0
    seed = 0
    while steps < n_steps:
        a = time.perf_counter()
        _, _, term, trunc, _ = env.env.step(np.array([0.0, 0.0]))
        b = time.perf_counter()
        frame = env.render_frame()
        c = time.perf_counter()
        resize_frame(frame)
        d = time.perf_counter()
        t_step, t_render, t_resize = t_step + b - a, t_render + c - b, t_resize + d - c
        steps += 1
        if term or trunc:
            seed += 1
            env.reset(seed)
    env.close()
    return {"vehicles": vehicles, "step_ms": 1e3 * t_step / steps, "render_ms": 1e3 * t_render / steps,
            "resize_ms": 1e3 * t_resize / steps}


def _state(vehicles: int):
    if _have_highway():
        env = make_env(seed=0, vehicles_count=vehicles)
        s = K.to_vector(env.true_state())
        cfg = K.ModelConfig.from_env_config(env.config)
        env.close()
        return s, cfg
    rng = np.random.default_rng(0)
    st = K.from_vector(np.zeros(K.state_size(vehicles), np.float32)).replace(
        ego_x=np.float32(100.0), ego_y=np.float32(4.0), ego_speed=np.float32(25.0),
        x=(100 + 20 * np.arange(1, vehicles + 1)).astype(np.float32),
        y=(4.0 * rng.integers(0, 4, vehicles)).astype(np.float32),
        speed=rng.uniform(21, 24, vehicles).astype(np.float32), delta=np.full(vehicles, 4.0, np.float32),
        valid=np.ones(vehicles, bool))
    st = st.replace(target_y=st.y, target_speed=st.speed)
    return K.to_vector(st), K.ModelConfig()


def bench_plan(candidates=(500,), iterations: int = 5, horizon: int = 10, vehicles: int = 10, reps: int = 10) -> list:
    s0, cfg = _state(vehicles)
    model = K.make_model_fn(cfg)
    out = []
    for k in candidates:
        c = P.CEMConfig(num_candidates=int(k), horizon=horizon, max_iterations=iterations,
                                elite_ratio=max(0.01, 10.0 / k), init_std=0.5)
        jax.block_until_ready(P.plan(c, model, s0, iterations=iterations))
        w, cpu = time.perf_counter(), time.process_time()
        for _ in range(reps):
            jax.block_until_ready(P.plan(c, model, s0, iterations=iterations))
        wall = (time.perf_counter() - w) / reps
        out.append({"num_candidates": int(k), "iterations": iterations, "horizon": horizon, "vehicles": vehicles,
                    "plan_ms": 1e3 * wall, "plan_cpu_ms": 1e3 * (time.process_time() - cpu) / reps,
                    "model_steps_per_s": k * horizon * iterations / wall})
    return out


def bench_plan_batch(batches=(1, 16), num_candidates: int = 500, iterations: int = 5, vehicles: int = 10,
                     reps: int = 3) -> list:
    """The expert's plan for ``B`` envs in one call (:func:`envs.highway.expert._plan_batch`, the
    batched planner of parallel collection) against ``B`` serial plans: ms per env."""
    s0, cfg = _state(vehicles)
    cem = X.cem_config(num_candidates, 10, iterations)
    model = X.kinematics.make_model_fn(cfg)
    n = P._count(iterations)
    one = P.init_state(cem, 0)
    jax.block_until_ready(P.plan(cem, model, s0, state=one, iterations=iterations))
    t = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(P.plan(cem, model, s0, state=one, iterations=iterations))
    serial = (time.perf_counter() - t) / reps
    out = []
    for b in batches:
        states = jax.tree.map(lambda a: jax.numpy.stack([a] * b), one)
        kd = np.zeros((b,) + jax.random.key_data(one.key).shape, np.uint32)
        args = (cem, model, states, np.tile(np.asarray(s0), (b, 1)), np.zeros(b, bool), kd, n)
        jax.block_until_ready(X._plan_batch_jit(*args))
        t = time.perf_counter()
        for _ in range(reps):
            jax.block_until_ready(X._plan_batch_jit(*args))
        dt = (time.perf_counter() - t) / reps
        out.append({"batch": b, "num_candidates": num_candidates, "iterations": iterations, "call_ms": 1e3 * dt,
                    "ms_per_env": 1e3 * dt / b, "serial_plan_ms": 1e3 * serial})
    return out


def bench_collect(workers=(1, 0), planners=("auto",), tuples: int = 300, reps: int = 1, vehicles: int = 10,
                  num_candidates: int = 500, iterations: int = 5, noise_std: float = 1.0, progress: bool = False) -> dict:
    """Collection throughput of :func:`envs.highway.collect` with the paper preset's expert
    (K = 500, 5 iterations, H = 10, 10 cars, N(0, I) noise) for each setting in ``workers``
    (0: the core count; 1: the serial path) x ``planners`` (parallel settings only), run in
    turn ``reps`` times (interleaved, so a change of machine load hits every setting alike).

    Each run collects ``tuples`` training tuples (plus one val and one test episode) into a
    fresh folder with one episode per chunk. ``tuples_per_s`` is the new tuples over the
    collection time after start-up; ``startup_s`` (worker processes, compilation) is
    reported beside it, and ``wall_tuples_per_s`` includes it. The ratio is against the
    serial run of the same repetition.
    """
    settings = []
    for w in workers:
        w_res, _ = resolve_parallel(w, "auto")
        for pl in (["auto"] if w_res == 1 else planners):
            settings.append((w, pl))
    runs = []
    for rep in range(reps):
        for w, pl in settings:
            with tempfile.TemporaryDirectory(prefix="bench_collect_") as d:
                t = time.perf_counter()
                meta = collect(d, preset="paper", seed=rep, progress=progress, workers=w, planner=pl,
                               sizes={"train": tuples, "val": 1, "test": 1}, chunk_episodes=1,
                               vehicles_count=vehicles, num_candidates=num_candidates, iterations=iterations,
                               noise_std=noise_std)
                wall = time.perf_counter() - t
            c = meta["collection"]
            runs.append({"rep": rep, "workers": c["workers"], "planner": c["planner"], "tuples": c["new_tuples"],
                         "seconds": c["seconds"], "startup_s": c["startup_s"], "tuples_per_s": c["tuples_per_s"],
                         "cpu_ms_per_tuple": c["cpu_ms_per_tuple"],
                         "wall_s": round(wall, 2), "wall_tuples_per_s": round(c["new_tuples"] / wall, 3)})
            print(json.dumps(runs[-1]), flush=True)
    for r in runs:
        base = next(b for b in runs if b["rep"] == r["rep"] and b["workers"] == 1)
        r["ratio_vs_serial"] = round(r["tuples_per_s"] / base["tuples_per_s"], 3)
        r["wall_ratio_vs_serial"] = round(r["wall_tuples_per_s"] / base["wall_tuples_per_s"], 3)
    summary, cpu = {}, {}
    for r in runs:
        key = "serial" if r["workers"] == 1 else f"{r['planner']} x{r['workers']}"
        summary.setdefault(key, []).append(r["tuples_per_s"])
        cpu.setdefault(key, []).append(r["cpu_ms_per_tuple"])
    return {"settings": {"tuples": tuples, "reps": reps, "vehicles": vehicles, "num_candidates": num_candidates,
                         "iterations": iterations, "noise_std": noise_std, "cpus": _cpus()},
            "runs": runs,
            "mean_tuples_per_s": {k: round(float(np.mean(v)), 3) for k, v in summary.items()},
            "mean_ratio_vs_serial": {k: round(float(np.mean(v)) / float(np.mean(summary["serial"])), 3)
                                     for k, v in summary.items()},
            "mean_cpu_ms_per_tuple": {k: round(float(np.mean(v)), 2) for k, v in cpu.items()}}


def _cpus() -> int:
    return default_workers()


def bench_validation(seeds=(0, 1, 2, 3, 4), steps: int = 60, horizon: int = 10) -> list:
    env = make_env()
    out = [validate_against_env(env, seed=s, steps=steps, horizon=horizon) for s in seeds]
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.highway.bench", description=__doc__.splitlines()[0])
    p.add_argument("mode", nargs="?", choices=["all", "collect"], default="all",
                   help="all: every part below; collect: only the collection throughput, serial vs parallel")
    p.add_argument("--out", required=True)
    p.add_argument("--candidates", type=int, nargs="+", default=[500, 1000, 2000])
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 0],
                   help="collect: worker counts to compare (1: serial, 0: the core count)")
    p.add_argument("--planners", nargs="+", default=["auto"], choices=["auto", "batched", "workers"],
                   help="collect: planners of the parallel settings")
    p.add_argument("--tuples", type=int, default=300, help="collect: training tuples per run")
    p.add_argument("--reps", type=int, default=1, help="collect: interleaved repetitions of every setting")
    p.add_argument("--plan-batches", type=int, nargs="*", default=[1, 16],
                   help="batch sizes of the batched expert plan (K = 500) against serial plans")
    p.add_argument("--skip", nargs="*", default=[], choices=["env", "plan", "plan_batch", "collect", "validation"])
    a = p.parse_args(argv)
    res = {"platform": platform.platform(), "python": platform.python_version(), "jax": jax.__version__,
           "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
           "command": "python -m envs.highway.bench " + " ".join(argv if argv is not None else sys.argv[1:])}
    hw = _have_highway()
    if not hw:
        res["note"] = "highway-env not installed: env, collect and validation skipped; planning on a synthetic state"
    if a.mode == "collect":
        if not hw:
            raise SystemExit("python -m envs.highway.bench collect: highway-env is not installed")
        res["collect"] = bench_collect(a.workers, a.planners, a.tuples, a.reps, iterations=a.iterations)
        for k, v in res["collect"]["mean_tuples_per_s"].items():
            print(f"{k:>16}: {v:8.2f} tuples/s  ({res['collect']['mean_ratio_vs_serial'][k]:.2f}x serial), "
                  f"{res['collect']['mean_cpu_ms_per_tuple'][k]:.1f} CPU ms/tuple")
    else:
        if "plan" not in a.skip:
            res["plan"] = bench_plan(a.candidates, a.iterations)
        if "plan_batch" not in a.skip and a.plan_batches:
            res["plan_batch"] = bench_plan_batch(a.plan_batches, iterations=a.iterations)
        if hw and "env" not in a.skip:
            res["env"] = [bench_env(vehicles=v) for v in (10, 20)]
        if hw and "collect" not in a.skip:
            res["collect"] = bench_collect(a.workers, a.planners, a.tuples, a.reps, iterations=a.iterations)
        if hw and "validation" not in a.skip:
            res["validation"] = bench_validation()
    with open(a.out, "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
