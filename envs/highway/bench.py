"""Highway benchmarks: simulator step cost, expert planning cost, collection speed, model accuracy.

``python -m envs.highway.bench --out results.json [--candidates 500 2000 10000] [--iterations 5]``

Parts that need highway-env (env step, collection, validation) are skipped with a note when it
is not installed (the GPU host); the planning benchmark then runs on a recorded-shape dummy
state, which costs the same as a real one (the model has no data-dependent control flow).
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import numpy as np


def _have_highway() -> bool:
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return False
    return True


def bench_env(n_steps: int = 100, vehicles: int = 10) -> dict:
    from envs.highway.adapter import make_env, resize_frame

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
    from envs.highway import kinematics as K

    if _have_highway():
        from envs.highway.adapter import make_env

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
    from envs.highway import kinematics as K
    from mqvae_jax.plan import cem as P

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


def bench_collect(episodes: int = 3, num_candidates: int = 500, iterations: int = 5, noise_std: float = 1.0) -> dict:
    from envs.highway.adapter import episode_seed, make_env
    from envs.highway.collect import _collect_episode
    from envs.highway.expert import ExpertPolicy

    env = make_env()
    expert = ExpertPolicy(env, num_candidates=num_candidates, iterations=iterations, noise_std=noise_std)
    _collect_episode(env, expert, episode_seed(99, "train", 0), 0)  # compile
    t = time.perf_counter()
    n = sum(len(_collect_episode(env, expert, episode_seed(0, "train", i), i)["reward"]) for i in range(episodes))
    dt = time.perf_counter() - t
    env.close()
    return {"episodes": episodes, "tuples": n, "seconds": dt, "tuples_per_s": n / dt,
            "num_candidates": num_candidates, "iterations": iterations, "noise_std": noise_std}


def bench_validation(seeds=(0, 1, 2, 3, 4), steps: int = 60, horizon: int = 10) -> list:
    from envs.highway.adapter import make_env
    from envs.highway.kinematics import validate_against_env

    env = make_env()
    out = [validate_against_env(env, seed=s, steps=steps, horizon=horizon) for s in seeds]
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.highway.bench", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--candidates", type=int, nargs="+", default=[500, 1000, 2000])
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--collect-episodes", type=int, default=3)
    p.add_argument("--skip", nargs="*", default=[], choices=["env", "plan", "collect", "validation"])
    a = p.parse_args(argv)
    res = {"platform": platform.platform(), "python": platform.python_version(), "jax": jax.__version__,
           "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]}
    hw = _have_highway()
    if not hw:
        res["note"] = "highway-env not installed: env, collect and validation skipped; planning on a synthetic state"
    if "plan" not in a.skip:
        res["plan"] = bench_plan(a.candidates, a.iterations)
    if hw and "env" not in a.skip:
        res["env"] = [bench_env(vehicles=v) for v in (10, 20)]
    if hw and "collect" not in a.skip:
        res["collect"] = bench_collect(a.collect_episodes)
    if hw and "validation" not in a.skip:
        res["validation"] = bench_validation()
    with open(a.out, "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
