#!/usr/bin/env python
"""stretch-reach: the learned reward against the arm's height, for each object height.

For a pipeline run's VAE and world model (``RUN/train-vae/METHOD``, ``RUN/train-world/METHOD_MASKING``),
places the tip at rest at ``y = 0.935`` m and heights ``z`` in the workspace, with the object at
each of the evaluation's target heights, encodes each observation (encoder mean, the world
model's own mask) and prints the world model's one-step reward for the action 0 (stay) next to
the true reward ``-(e + 0.3 v)``. The planner climbs towards the predicted reward's maximum: when
that maximum does not move with the object, the latent (or the reward model) has not kept the
object height, whatever the probes say on average. This is how the quick preset's failures at
0.3 / 0.4 m were explained (docs/stretch_reach.md, "Why the quick preset misses the high targets").

    python scripts/reward_landscape.py runs/quick --method beta_vae --masking unmasked
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def landscape(root: Path, method: str, masking: str, world_seed: int = 0, heights=(0.2, 0.3, 0.4),
              arm_z=None) -> dict:
    """``{"arm_z": [...], "targets": {h: {"true": [...], "pred": [...], "best_true_z", "best_pred_z"}}}``."""
    import jax
    import jax.numpy as jnp

    from mqvae_jax.core.latent import mask_indices
    from mqvae_jax.experiment.evaluation import load_run_world_model
    from _posed import posed_encoder, rest_arm_heights
    from mqvae_jax.world import model_fn

    try:
        wm = load_run_world_model(root, method, masking, world_seed)
    except ValueError as e:
        raise SystemExit(f"reward_landscape: error: {e}")
    idx = None if wm.mask is None else jnp.asarray(mask_indices(np.asarray(wm.mask, bool).reshape(-1)))
    env, at_rest = posed_encoder(root, method)  # the camera the run was trained and evaluated with
    step = model_fn(wm)

    @jax.jit
    def predicted(yz, target_z):
        mean, st = at_rest(yz, target_z)
        s = mean if idx is None else jnp.take(mean, idx)
        _, r = step(s, jnp.zeros((wm.action_dim,), jnp.float32))
        return -st.metrics["distance"] - 0.3 * st.metrics["speed"], r

    zs = rest_arm_heights() if arm_z is None else np.asarray(arm_z)
    out = {"method": method, "masking": masking, "world_seed": world_seed, "arm_z": [float(z) for z in zs],
           "targets": {}}
    for h in heights:
        pairs = [jax.device_get(predicted(jnp.asarray([0.935, z], jnp.float32), jnp.float32(h))) for z in zs]
        true, pred = [float(a) for a, _ in pairs], [float(b) for _, b in pairs]
        out["targets"][f"{h:.2f}"] = {"true": true, "pred": pred, "best_true_z": float(zs[int(np.argmax(true))]),
                                      "best_pred_z": float(zs[int(np.argmax(pred))])}
    return out


def main(argv=None) -> int:
    from _policy_args import policy_parser  # scripts/ is on sys.path when this runs as a script

    p = policy_parser(__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=None, help="JSON results")
    args = p.parse_args(argv)
    if not (args.run / "train-world").is_dir():
        print(f"reward_landscape: error: run: {args.run} has no train-world stage", file=sys.stderr)
        return 2
    res = landscape(args.run, args.method, args.masking, args.world_seed)
    print("arm z [m]      " + " ".join(f"{z:6.2f}" for z in res["arm_z"]))
    for h, t in res["targets"].items():
        print(f"object {h} true " + " ".join(f"{v:6.3f}" for v in t["true"]) + f"   best z {t['best_true_z']:.2f}")
        print("            pred " + " ".join(f"{v:6.3f}" for v in t["pred"]) + f"   best z {t['best_pred_z']:.2f}")
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
