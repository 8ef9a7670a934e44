#!/usr/bin/env python
"""stretch-reach: what a VAE's latent holds when the arm and the object move independently.

In the collected data the feedback controller parks the tip on the object for most of each
episode, so the arm's height predicts the object's height, and a probe of ``target_z`` on the
dataset's own test split can score well from a latent that holds only the arm. This script
renders a grid the data never shows: the tip at rest at ``y = 0.935`` m and ten heights, each
with the object at seven heights over the training range, encodes every frame (encoder mean),
and scores probes fit on the run's training latents (linear and MLP, from all dims and from the
run's active dims, ``RUN/analyze/METHOD/analysis.json``) on that grid. It also prints how far the
active dims move when only the object moves, against when only the arm moves (mean variance
summed over the active dims). This is how docs/stretch_reach.md shows that the quick preset's
VAEs do not hold the object height.

    python scripts/latent_grid_probe.py runs/quick --method qvae
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

FACTORS = ("y", "z", "target_z")


def grid_states(y: float, arm_z, heights) -> np.ndarray:
    """``[len(arm_z) * len(heights), 3]`` true ``(y, z, target_z)`` of the grid, row ``i * H + j``
    being arm height ``i`` with object height ``j`` (the order :func:`grid_probe` encodes in)."""
    zs, hs = np.asarray(arm_z, float), np.asarray(heights, float)
    return np.stack(np.broadcast_arrays(y, zs[:, None], hs[None, :]), -1).reshape(-1, 3)


def grid_probe(root: Path, method: str, arm_z=None, heights=None, mlp_steps: int = 1500) -> dict:
    """``{"probe": {"<dims>_<kind>": {"test": {f: R^2}, "grid": {f: R^2}}}, "variance": {...}, ...}``."""
    import jax
    import jax.numpy as jnp

    from envs.stretch_reach.env import TARGET_Z_RANGE
    from mqvae_jax.core.data import load_dataset, state_names
    from mqvae_jax.core.latent import probe_r2
    from mqvae_jax.experiment.layout import dataset_dir
    from _posed import posed_encoder, rest_arm_heights
    from mqvae_jax.experiment.stages import load_analysis

    analysis, lat = load_analysis(root, method)  # the mask and the splits' encoder means analyze wrote
    mask = np.asarray(analysis["mask"], bool)
    env, at_rest = posed_encoder(root, method)  # the camera the run was trained with
    splits, meta = load_dataset(dataset_dir(root))
    names = state_names(meta)
    cols = [names.index(f) for f in FACTORS]

    zs = rest_arm_heights() if arm_z is None else np.asarray(arm_z, float)
    hs = np.linspace(*TARGET_Z_RANGE, 7) if heights is None else np.asarray(heights, float)
    y = float(env.options["target_y"])
    grid = np.array([[jax.device_get(at_rest(jnp.asarray([y, z], jnp.float32), jnp.float32(h))[0]) for h in hs]
                     for z in zs])  # [arm z, object h, |Z|]
    g_state = grid_states(y, zs, hs)
    g_z = grid.reshape(-1, grid.shape[-1])
    z_tr, z_te = lat["train_z_mean"], lat["test_z_mean"]
    s_tr, s_te = splits["train"]["state"][:, cols], splits["test"]["state"][:, cols]
    probe = {}
    for dims_name, dims in (("all", None), ("active", mask)):
        for kind in ("linear", "mlp"):
            kw = {"steps": mlp_steps} if kind == "mlp" else {}
            r_te = probe_r2(z_tr, s_tr, z_te, s_te, dims=dims, kind=kind, **kw)
            # y is constant on the grid: its R^2 is undefined there, so only z and target_z are scored
            r_g = probe_r2(z_tr, s_tr[:, 1:], g_z, g_state[:, 1:], dims=dims, kind=kind, **kw)
            probe[f"{dims_name}_{kind}"] = {"test": dict(zip(FACTORS, map(float, r_te))),
                                            "grid": dict(zip(FACTORS[1:], map(float, r_g)))}
    act = grid[..., mask]
    variance = {"object": float(np.mean(np.var(act, axis=1).sum(-1))),  # object moves, arm fixed
                "arm": float(np.mean(np.var(act, axis=0).sum(-1)))}  # arm moves, object fixed
    variance["object_over_arm"] = variance["object"] / variance["arm"] if variance["arm"] > 0 else float("nan")
    return {"method": method, "active_dims": int(mask.sum()), "arm_z": [float(z) for z in zs],
            "object_heights": [float(h) for h in hs], "probe": probe, "variance": variance}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="stretch-reach pipeline run folder (after analyze)")
    p.add_argument("--method", default="qvae")
    p.add_argument("--mlp-steps", type=int, default=1500, help="Adam steps of the MLP probe")
    p.add_argument("--out", type=Path, default=None, help="JSON results")
    args = p.parse_args(argv)
    if not (args.run / "analyze" / args.method / "analysis.json").is_file():
        print(f"latent_grid_probe: error: run: {args.run} has no analyze stage for method {args.method!r}",
              file=sys.stderr)
        return 2
    res = grid_probe(args.run, args.method, mlp_steps=args.mlp_steps)
    print(f"{res['method']}: {res['active_dims']} active dims")
    print(f"{'probe':16s} {'test y':>7s} {'test z':>7s} {'test tz':>8s} {'grid z':>7s} {'grid tz':>8s}")
    for k, v in res["probe"].items():
        t, g = v["test"], v["grid"]
        print(f"{k:16s} {t['y']:7.3f} {t['z']:7.3f} {t['target_z']:8.3f} {g['z']:7.3f} {g['target_z']:8.3f}")
    var = res["variance"]
    print(f"active-dim variance: object moves {var['object']:.4g}, arm moves {var['arm']:.4g} "
          f"(ratio {var['object_over_arm']:.3g})")
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
