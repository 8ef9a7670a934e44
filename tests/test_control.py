"""Closed-loop control on stretch-reach with the real-time CEM over a *true-state* model.

This checks planner + env + action convention independently of any learning: if the CEM over
an exact model of the arm (state (y, z, vy, vz) plus the known target) cannot reach the target,
the fault is in planning / the env, not in the VAE or the world model.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco")

from envs.stretch_reach.env import SUCCESS_REWARD, VELOCITY_WEIGHT, Y_RANGE, Z_RANGE, StretchReach  # noqa: E402
from mqvae_jax.experiment.presets import cem_config  # noqa: E402
from mqvae_jax.plan.realtime import RealtimeCEM  # noqa: E402


@pytest.fixture(scope="module")
def env():
    return StretchReach()


def _velocity_decay(env) -> np.ndarray:
    """Velocity left after one control step per unit initial velocity under zero command (y, z)."""
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[env._arm_q], d.qpos[env._lift_q] = 0.93, 0.25
    d.qvel[env._arm_v], d.qvel[env._lift_v] = 1.0, 1.0
    for _ in range(env.options["substeps"]):
        mujoco.mj_step(m, d)
    return np.array([d.qvel[env._arm_v], d.qvel[env._lift_v]], np.float32)


def true_state_model(env):
    """``(x [6] = (y, z, vy, vz, ty, tz), a [2]) -> (x', r(x'))``: the env's linear servo model with
    its software workspace limit, and its reward of the state after the step."""
    c = jnp.asarray(env._carry)
    decay = jnp.asarray(_velocity_decay(env))
    v_max = jnp.asarray(env.options["v_max"], jnp.float32)
    dt = env.options["control_dt"]
    lo = jnp.asarray([Y_RANGE[0], Z_RANGE[0]], jnp.float32)
    hi = jnp.asarray([Y_RANGE[1], Z_RANGE[1]], jnp.float32)

    def step(x, a):
        p, v, target = x[:2], x[2:4], x[4:]
        v_cmd = jnp.clip(a, -1.0, 1.0) * v_max
        v_lo = ((lo - p) / dt - c * v) / (1.0 - c)
        v_hi = ((hi - p) / dt - c * v) / (1.0 - c)
        v_cmd = jnp.clip(v_cmd, jnp.minimum(v_lo, v_hi), jnp.maximum(v_lo, v_hi))
        p2 = p + dt * ((1.0 - c) * v_cmd + c * v)
        v2 = v_cmd + (v - v_cmd) * decay
        r = -(jnp.linalg.norm(p2 - target) + VELOCITY_WEIGHT * jnp.linalg.norm(v2))
        return jnp.concatenate([p2, v2, target]), r

    return step


def test_true_state_model_matches_the_env_step(env):
    step = true_state_model(env)
    state = env.jit_reset_with_target(jax.random.PRNGKey(0), 0.3)
    target = np.asarray(state.info["target"])
    for a in ([1.0, 1.0], [-1.0, -1.0], [0.3, -0.5], [-1.0, 1.0]):  # includes commands clipped at home
        x = np.concatenate([np.asarray(state.obs["vec"]), target])
        x2, r = step(jnp.asarray(x), jnp.asarray(a, jnp.float32))
        state = env.jit_step(state, jnp.asarray(a, jnp.float32))
        np.testing.assert_allclose(np.asarray(x2[:4]), np.asarray(state.obs["vec"]), atol=2e-3)
        np.testing.assert_allclose(float(r), float(state.reward), atol=3e-3)


@pytest.mark.parametrize("target_z", [0.2, 0.4])
def test_realtime_cem_on_the_true_state_reaches_the_target_from_home(env, target_z):
    """Paper settings but K = 1,000 (CPU test): H = 5, 20 iterations, nu = 0.01, eta = 0.4."""
    cfg = cem_config("stretch-reach", num_candidates=1000, init_std=0.5)
    planner = RealtimeCEM(true_state_model(env), cfg, budget_s=30.0, key=0)
    state = env.jit_reset_with_target(jax.random.PRNGKey(1), target_z)
    target = np.asarray(state.info["target"])
    rewards = []
    for _ in range(env.options["max_steps"]):
        x = np.concatenate([np.asarray(state.obs["vec"]), target]).astype(np.float32)
        action, info = planner.act(x)
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        state = env.jit_step(state, jnp.asarray(action, jnp.float32))
        rewards.append(float(state.reward))
        if float(state.done) > 0:
            break
    assert float(state.info["success"]) > 0, f"no success in {len(rewards)} steps; rewards {np.round(rewards, 3)}"
    assert rewards[-1] >= SUCCESS_REWARD
