"""Benchmark the stretch-reach env: control steps/s and rendered 64x64 frames/s at several batch sizes.

    python scripts/bench_env.py --out results.json [--batches 1 256 4096] [--steps 5] [--repeats 3]

For each batch B it times (after compilation, which is reported separately):
  env_step     jit(vmap(env.step)): 10 physics substeps + kinematics + one rendered frame per env
  physics      the same physics without rendering
  render       the renderer alone on the batch's poses
and, once, the references on this host's CPU: MuJoCo C physics (mj_step, one thread) for the same
control step, and ``mujoco.Renderer`` (OpenGL, if a context can be made: set MUJOCO_GL=egl) at 64x64.
Ratios printed: env_step frames/s over the CPU reference pipeline (C physics + mujoco.Renderer) and
render share of the env step. Goal on one H100: >= 100,000 rendered frames/s at B = 4096.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import wall_times  # noqa: E402


def _timeit(fn, *args, steps: int, repeats: int):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0

    def run_steps():
        out = None
        for _ in range(steps):
            out = fn(*args)
        return jax.block_until_ready(out)

    return min(wall_times(run_steps, repeats, warmup=0)) / steps, compile_s


def bench_batch(env, b: int, steps: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    keys = jax.random.split(jax.random.PRNGKey(0), b)
    state = jax.jit(jax.vmap(env.reset))(keys)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (b, 2), minval=-1.0, maxval=1.0)
    step = jax.jit(jax.vmap(env.step))
    t_step, c_step = _timeit(step, state, actions, steps=steps, repeats=repeats)

    n_sub = env.options["substeps"]

    def physics(d, a):
        d = d.replace(ctrl=a * jnp.asarray(env.options["v_max"]))
        d, _ = jax.lax.scan(lambda dd, _: (mjx.step(env.mjx_model, dd), None), d, None, length=n_sub)
        return mjx.kinematics(env.mjx_model, d)

    phys = jax.jit(jax.vmap(physics))
    t_phys, c_phys = _timeit(phys, state.pipeline_state, actions, steps=steps, repeats=repeats)
    rend = jax.jit(jax.vmap(env.renderer.render))
    d = state.pipeline_state
    t_rend, c_rend = _timeit(rend, d.geom_xpos, d.geom_xmat, steps=steps, repeats=repeats)
    return {
        "batch": b,
        "env_steps_per_s": b / t_step, "rendered_frames_per_s": b / t_step,
        "physics_steps_per_s": b / t_phys, "render_frames_per_s": b / t_rend,
        "render_share_of_step": t_rend / t_step,
        "compile_s": {"env_step": c_step, "physics": c_phys, "render": c_rend},
        "paper_dataset_seconds": 3153 / (b / t_step),
    }


def reference_cpu(env, repeats: int) -> dict:
    """MuJoCo C physics and mujoco.Renderer on this host (the non-JAX way to produce the same data)."""
    import mujoco
    import numpy as np

    m = env.mj_model
    d = mujoco.MjData(m)
    n = 200
    t0 = time.perf_counter()
    for i in range(n):
        d.ctrl[:] = 0.05 * np.sin(i)
        for _ in range(env.options["substeps"]):
            mujoco.mj_step(m, d)
    out = {"mujoco_c_control_steps_per_s": n / (time.perf_counter() - t0)}
    try:
        r = mujoco.Renderer(m, 64, 64)
        r.update_scene(d, camera="head_rgb")
        r.render()
        k = 100
        t0 = time.perf_counter()
        for _ in range(k):
            r.update_scene(d, camera="head_rgb")
            r.render()
        out["mujoco_renderer_frames_per_s"] = k / (time.perf_counter() - t0)
        r.close()
    except Exception as e:  # no OpenGL context on this host
        out["mujoco_renderer_frames_per_s"] = None
        out["mujoco_renderer_error"] = f"{type(e).__name__}: {e}"[:200]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="results JSON")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 256, 4096])
    p.add_argument("--steps", type=int, default=5, help="timed calls per repeat")
    p.add_argument("--repeats", type=int, default=3, help="best of this many repeats")
    p.add_argument("--substeps", type=int, default=10, help="physics substeps per 1 s control step")
    args = p.parse_args(argv)

    import jax

    from envs.stretch_reach import ENV_VERSION, StretchReach

    env = StretchReach(substeps=args.substeps)
    dev = jax.devices()[0]
    res = {
        "env_version": ENV_VERSION, "substeps": args.substeps, "image": [64, 64, 3],
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
        "host": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "batches": [],
    }
    res["reference_cpu"] = reference_cpu(env, args.repeats)
    ref = res["reference_cpu"]
    ref_pipeline = None
    if ref.get("mujoco_renderer_frames_per_s"):
        ref_pipeline = 1.0 / (1.0 / ref["mujoco_c_control_steps_per_s"] + 1.0 / ref["mujoco_renderer_frames_per_s"])
        ref["pipeline_frames_per_s"] = ref_pipeline
    print(f"device {res['device']}  reference (CPU): C physics {ref['mujoco_c_control_steps_per_s']:.0f} control steps/s, "
          f"mujoco.Renderer {ref.get('mujoco_renderer_frames_per_s') or float('nan'):.0f} frames/s")
    for b in args.batches:
        r = bench_batch(env, b, args.steps, args.repeats)
        if ref_pipeline:
            r["speedup_vs_cpu_reference_pipeline"] = r["env_steps_per_s"] / ref_pipeline
        res["batches"].append(r)
        print(f"B={b:5d}  env step+render {r['env_steps_per_s']:12.0f}/s  physics {r['physics_steps_per_s']:12.0f}/s  "
              f"render {r['render_frames_per_s']:12.0f}/s  render share {r['render_share_of_step']:.2f}  "
              f"x ref {r.get('speedup_vs_cpu_reference_pipeline', float('nan')):.1f}  "
              f"(compile {r['compile_s']['env_step']:.1f} s)")
        Path(args.out).write_text(json.dumps(res, indent=2))
    Path(args.out).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
