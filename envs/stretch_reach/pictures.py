"""Pictures of the stretch-reach scene, rendered by the env's own in-jit renderer.

    python -m envs.stretch_reach.pictures --out docs/images/stretch_scene.png [--reference]

Left: side view (the MJCF's ``side`` camera, for pictures only). Right: the head camera at 256x256
and, below, the 64x64 observations the policy sees for object heights 0.2 / 0.3 / 0.4 m with the tip
on its way and at the target. ``--reference`` appends ``mujoco.Renderer`` (OpenGL) views of the same
states for comparison (needs an OpenGL context, e.g. MUJOCO_GL=egl).
"""

from __future__ import annotations

import argparse

import jax
import mujoco
import numpy as np
from mujoco import mjx  # silent: the package's env module imported MJX first, inside quiet_imports
from PIL import Image

from .env import TARGET_OFFSET, StretchReach
from .render import Renderer


def _states(env):
    """(object height, tip (y, z)) pairs shown in the picture."""
    ty = env.options["target_y"]
    return [(0.2, (0.90, 0.08)), (0.3, (0.92, 0.20)), (0.4, (ty, 0.4 + TARGET_OFFSET))]


def scene_picture(env: StretchReach | None = None, reference: bool = False) -> np.ndarray:
    """uint8 image [H, W, 3]: side view, head view, and the 64x64 observations."""
    env = env or StretchReach(x_jitter=0.0)
    side = Renderer(env.mj_model, "side", 360, 360, background_rgb=(0.86, 0.89, 0.93))
    head = Renderer(env.mj_model, "head_rgb", 256, 256)
    frames_side, frames_head, obs = [], [], []
    mj_frames = []
    for h, (y, z) in _states(env):
        s = env.jit_reset_with_target(jax.random.PRNGKey(0), h)
        d = s.pipeline_state
        qpos = d.qpos.at[env._arm_q].set(y).at[env._lift_q].set(z)
        d = mjx.kinematics(env.mjx_model, d.replace(qpos=qpos))
        frames_side.append(np.asarray(side.render(d.geom_xpos, d.geom_xmat)))
        frames_head.append(np.asarray(head.render(d.geom_xpos, d.geom_xmat)))
        obs.append(np.asarray(env.renderer.render(d.geom_xpos, d.geom_xmat)))
        if reference:
            mj_frames.append(_mujoco_views(env, np.asarray(d.qpos), np.asarray(d.mocap_pos)))
    big_obs = [np.kron(o, np.ones((2, 2, 1), np.uint8)) for o in obs]  # 128x128, nearest neighbour
    rows = []
    for i in range(len(obs)):
        right = np.concatenate([frames_head[i], np.full((256, 8, 3), 255, np.uint8)], 1)
        obs_col = np.full((256, 136, 3), 255, np.uint8)
        obs_col[64:192, 4:132] = big_obs[i]
        row = np.concatenate([frames_side[i][52:308], np.full((256, 8, 3), 255, np.uint8), right, obs_col], 1)
        if reference:
            row = np.concatenate([row, np.full((256, 8, 3), 255, np.uint8), mj_frames[i]], 1)
        rows.append(row)
        rows.append(np.full((8, row.shape[1], 3), 255, np.uint8))
    return np.concatenate(rows[:-1], 0)


def _mujoco_views(env, qpos, mocap_pos):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.mocap_pos[:] = mocap_pos
    mujoco.mj_forward(m, d)
    r = mujoco.Renderer(m, 256, 256)
    r.update_scene(d, camera="head_rgb")
    img = r.render().copy()
    r.close()
    return img


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--reference", action="store_true", help="append mujoco.Renderer head views")
    args = p.parse_args(argv)
    Image.fromarray(scene_picture(reference=args.reference)).save(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
