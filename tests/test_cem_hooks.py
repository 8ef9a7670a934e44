"""The planner on any dynamics: the README's point-mass example, the optional terminal value and
termination of the rollout (mqvae_jax.plan.hooks), and the key threading of sample / update."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax import world as W
from mqvae_jax.plan import cem as P
from mqvae_jax.plan.batched import BatchedCEM
from mqvae_jax.plan.hooks import HookedModelFn, with_hooks
from mqvae_jax.plan.realtime import RealtimeCEM

from _examples import example

ROOT = Path(__file__).resolve().parents[1]

# The README's planner example, as the README shows it.
POINT_MASS_EXAMPLE = example("planner")


def _run_example() -> dict:
    namespace: dict = {}
    exec(compile(POINT_MASS_EXAMPLE, "README.md (point mass)", "exec"), namespace)
    return namespace


def _final_state(ns, actions):
    s = ns["s0"]
    for a in actions:
        s, _ = ns["point_mass"](s, a)
    return np.asarray(s)


def test_point_mass_example_reaches_the_goal_with_plan_and_act_and_the_realtime_driver():
    ns = _run_example()
    goal = np.asarray(ns["GOAL"])
    assert ns["actions"].shape == (15, 2) and float(jnp.max(jnp.abs(ns["actions"]))) <= 1.0
    # 3 s of closed loop from 1.1 away: both controllers end near the goal
    assert np.linalg.norm(np.asarray(ns["s"][:2]) - goal) < 0.1
    assert np.linalg.norm(np.asarray(ns["s_rt"][:2]) - goal) < 0.1
    assert ns["info"]["iterations"] >= 1
    # the terminal value is part of the planned return: its plan ends slower than the plain one
    v_plain = np.linalg.norm(_final_state(ns, ns["actions"])[2:])
    v_rest = np.linalg.norm(_final_state(ns, P.solution(ns["config"], ns["at_rest"]))[2:])
    assert v_rest < 0.5 * v_plain, (v_rest, v_plain)


A_LQ = jnp.array([[1.0, 0.1], [0.0, 1.0]])
B_LQ = jnp.array([[0.0, 0.5], [0.5, 0.0]])
S0 = np.array([0.6, -0.4], np.float32)


def lq_step(s, a):
    return A_LQ @ s + B_LQ @ a, -(s @ s + 0.1 * a @ a)


def _raw(tree):
    """The leaves as numpy arrays (keys as their raw data)."""
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(tree)]


# P.plan(LQ_CFG, lq_step, S0, key=7) on XLA:CPU, the planner's recipe (candidates drawn with
# split(key)[1], top-k refit, key moved on to split(key)[0]): float32 bits as float.hex and the
# key's raw threefry data. Any change to the numbers of a plan without hooks fails here.
LQ_CFG = P.CEMConfig(horizon=4, max_iterations=5, num_candidates=256, elite_ratio=0.05)
LQ_PLAN = {
    "mean": ["0x1.2b6314p-1", "-0x1.6a7d0cp-1", "0x1.17d47p-3", "-0x1.0c2d72p-2", "0x1.91d0ccp-5", "-0x1.d05794p-4",
             "0x1.5a84bep-8", "-0x1.30d45ep-4"],
    "std": ["0x1.c59dd4p-4", "0x1.46e036p-4", "0x1.05d874p-3", "0x1.e45884p-4", "0x1.1b4fd8p-3", "0x1.05e652p-3",
            "0x1.a6b68cp-3", "0x1.9e9d28p-3"],
    "best_seq": ["0x1.544d84p-1", "-0x1.90135ap-1", "0x1.109decp-4", "-0x1.1f6afcp-2", "-0x1.1c21a4p-4",
                 "0x1.34f072p-5", "0x1.1c95a8p-3", "-0x1.69b10ap-4"],
    "best_score": ["-0x1.5b2216p-1"],
}
LQ_KEY = [1655368132, 475302476]


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the recorded bits are XLA:CPU's")
def test_without_hooks_the_plan_is_the_recorded_one_to_the_bit():
    for kw in ({}, {"terminal_fn": None, "termination_fn": None}):
        st = P.plan(LQ_CFG, lq_step, S0, key=7, **kw)
        for field, bits in LQ_PLAN.items():
            want = np.array([float.fromhex(b) for b in bits], np.float32).reshape(np.shape(getattr(st, field)))
            np.testing.assert_array_equal(np.asarray(getattr(st, field)), want, err_msg=field)
        assert _raw(st.key)[0].tolist() == LQ_KEY
    # no wrapper at all: the same model object, hence the same compiled program
    m = P.as_pytree(lq_step)
    assert with_hooks(m) is m and P.as_model(m, None, None) is m
    hlo = [P.lower_plan(LQ_CFG, lq_step, S0, key=7, **kw).as_text() for kw in ({}, {"terminal_fn": None})]
    assert hlo[0] == hlo[1]


def integrator(s, a):
    """1-D integrator ``s' = s + a`` with the reward ``-a^2``: without a terminal value, rest."""
    return s + a, -jnp.sum(jnp.square(a))


def test_terminal_value_moves_the_plan_to_its_analytic_optimum():
    """``max -sum_h a_h^2 - w (s_H - g)^2`` over H equal steps: ``a* = w (g - s0) / (1 + w H)``;
    without the terminal value the optimum is ``a = 0``."""
    H, w, g = 3, 10.0, 1.0
    cfg = P.CEMConfig(horizon=H, max_iterations=15, action_dim=1, num_candidates=500, elite_ratio=0.02)
    s0 = jnp.zeros(1)

    def pull_to(goal, s):
        return -w * jnp.sum(jnp.square(s - goal))

    pull = jax.tree_util.Partial(pull_to, jnp.asarray(g))
    with_goal = np.asarray(P.solution(cfg, P.plan(cfg, integrator, s0, key=1, terminal_fn=pull)))[:, 0]
    plain = np.asarray(P.solution(cfg, P.plan(cfg, integrator, s0, key=1)))[:, 0]
    a_star = w * g / (1 + w * H)
    np.testing.assert_allclose(with_goal, a_star, atol=0.03)
    np.testing.assert_allclose(plain, 0.0, atol=0.03)
    # the goal is a traced parameter: another goal reuses the compiled plan and moves the plan with it
    n = P._plan_jit._cache_size()
    away = P.solution(cfg, P.plan(cfg, integrator, s0, key=1,
                                  terminal_fn=jax.tree_util.Partial(pull_to, jnp.asarray(-g))))
    assert P._plan_jit._cache_size() == n
    np.testing.assert_allclose(np.asarray(away)[:, 0], -a_star, atol=0.03)


def walker(s, a):
    """``s' = s + a``; reward ``1 + s`` of the state the step starts from, NaN past 1.3 (a
    model that is meaningless after the terminating event)."""
    return s + a, jnp.where(s[0] > 1.3, jnp.nan, 1.0 + s[0])


def past_one(s, a, s_next):
    return s_next[0] > 1.0


def ten_times(s):
    return 10.0 * s[0]


def test_termination_masks_the_rewards_after_the_event_and_the_terminal_value():
    """Constant actions 0.4, -0.2, 0.6, 0.25 over H = 4 from 0 (rewards ``1 + s_h``):
    0.4 passes 1 on step 2 (s_3 = 1.2): 1 + 1.4 + 1.8 = 4.2, no terminal value;
    -0.2 never: 1 + .8 + .6 + .4 = 2.8, + 10 s_4 = -8;
    0.6 passes 1 on step 1: 1 + 1.6 = 2.6 (its NaN reward of step 3 masked);
    0.25 ends at exactly 1, not past it: 1 + 1.25 + 1.5 + 1.75 = 5.5, + 10."""
    cand = jnp.broadcast_to(jnp.array([0.4, -0.2, 0.6, 0.25], jnp.float32), (4, 1, 4))  # [H, A, K]
    s0 = jnp.zeros(1)
    both = with_hooks(P.as_pytree(walker), terminal_fn=ten_times, termination_fn=past_one)
    np.testing.assert_allclose(both.score_hak(s0, cand), [4.2, 2.8 - 8.0, 2.6, 5.5 + 10.0], rtol=1e-6)
    np.testing.assert_array_equal(both.score(s0, jnp.transpose(cand, (2, 0, 1))), both.score_hak(s0, cand))
    ended = with_hooks(walker, termination_fn=past_one)
    np.testing.assert_allclose(ended.score_hak(s0, cand), [4.2, 2.8, 2.6, 5.5], rtol=1e-6)
    # without termination every reward counts (and the NaN past 1.3 reaches the return)
    tv = np.asarray(with_hooks(walker, terminal_fn=ten_times).score_hak(s0, cand))
    np.testing.assert_allclose(tv[[0, 1, 3]], [6.4 + 16.0, 2.8 - 8.0, 5.5 + 10.0], rtol=1e-6)
    assert np.isnan(tv[2])
    # the planner follows: with termination it climbs to 1 and stays (return 1 + 2 + 2 + 2; the
    # last action is free, nothing is left to mask after it), without it climbs at full speed
    cfg = P.CEMConfig(horizon=4, max_iterations=10, action_dim=1, num_candidates=400, elite_ratio=0.02)
    plain = lambda s, a: (s + a, 1.0 + s[0])  # noqa: E731
    st = P.plan(cfg, plain, s0, key=3, termination_fn=past_one)
    seq = np.asarray(P.solution(cfg, st))[:, 0]
    assert np.cumsum(seq)[:-1].max() <= 1.0 and float(st.best_score) > 6.8
    assert np.asarray(P.solution(cfg, P.plan(cfg, plain, s0, key=3)))[:-1, 0].min() > 0.9


def test_hooked_plans_run_under_jit_in_a_scan_and_in_every_driver_with_the_same_numbers():
    cfg = P.CEMConfig(horizon=3, max_iterations=4, num_candidates=128, elite_ratio=0.05)
    hooks = dict(terminal_fn=lambda s: -3.0 * jnp.sum(s * s), termination_fn=lambda s, a, s2: jnp.abs(s2[0]) > 0.7)
    m = P.as_model(lq_step, **hooks)
    assert isinstance(m, HookedModelFn)
    ref = P.plan(cfg, m, S0, iterations=4, key=2)

    @jax.jit
    def scanned(model, st):
        return jax.lax.scan(lambda st, _: (P.iteration(cfg, model, st, jnp.asarray(S0)), None), st, None, length=4)[0]

    for x, y in zip(_raw(scanned(m, P.init_state(cfg, 2))), _raw(ref)):
        np.testing.assert_array_equal(x, y)
    first = np.asarray(P.solution(cfg, ref)[0])
    np.testing.assert_array_equal(P.plan_and_act(cfg, lq_step, S0, iterations=4, key=2, **hooks)[1], first)
    np.testing.assert_array_equal(RealtimeCEM(lq_step, cfg, 10.0, key=2, **hooks).act(S0, iterations=4)[0], first)
    np.testing.assert_array_equal(BatchedCEM(lq_step, cfg, 1, key=2, **hooks).act(S0[None], [4])[0][0], first)
    # and the hooks matter here: without them the plan differs
    assert not np.array_equal(np.asarray(P.solution(cfg, P.plan(cfg, lq_step, S0, iterations=4, key=2))[0]), first)


SPLIT = """
import json, jax, jax.numpy as jnp, numpy as np
from mqvae_jax.plan import cem as P
A, B = jnp.array([[1.0, 0.1], [0.0, 1.0]]), jnp.array([[0.0, 0.5], [0.5, 0.0]])
step = lambda s, a: (A @ s + B @ a, -(s @ s + 0.1 * a @ a))
hooks = dict(terminal_fn=lambda s: -3.0 * jnp.sum(s * s), termination_fn=lambda s, a, s2: jnp.abs(s2[0]) > 0.7)
cfg = P.CEMConfig(horizon=3, max_iterations=3, num_candidates=512, elite_ratio=0.05)
s0 = np.array([0.6, -0.4], np.float32)
one = P.plan(cfg, step, s0, key=4, **hooks)
two = P.plan(cfg, step, s0, key=4, devices=jax.devices(), **hooks)
plain = P.plan(cfg, step, s0, key=4, devices=jax.devices())
diff = max(float(jnp.max(jnp.abs(getattr(one, f) - getattr(two, f)))) for f in ("mean", "std", "best_seq"))
print(json.dumps({"n": jax.device_count(), "diff": diff,
                  "score": [float(one.best_score), float(two.best_score), float(plain.best_score)]}))
"""


def test_split_plan_applies_the_hooks_as_the_one_device_plan():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SPLIT], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["n"] == 2 and r["diff"] < 1e-5
    one, two, plain = r["score"]
    assert abs(one - two) < 1e-5 and abs(one - plain) > 1e-3  # the shards scored with the hooks


def test_models_with_their_own_rollout_refuse_the_hooks_naming_the_option():
    wm = W.init_world_model(3, 1, W.WorldModelConfig(dyn_hidden=(8,), rew_hidden=(8,)), jax.random.PRNGKey(0))
    for kw in (dict(), dict(layout="kf"), dict(layout="fk"), dict(impl="pallas")):
        with pytest.raises(ValueError, match=r"^terminal_fn: .*layout='generic'"):
            with_hooks(W.model_fn(wm, **kw), terminal_fn=ten_times)
    ens = W.stack_world_models([wm, wm])
    with pytest.raises(ValueError, match=r"^termination_fn: EnsembleModelFn"):
        P.plan(P.CEMConfig(horizon=2, action_dim=1), W.model_fn(ens), jnp.zeros(3), termination_fn=past_one)
    # the world model's generic rollout is the one the hooks extend: same returns plus the terminal value
    g = W.model_fn(wm, layout="generic")
    cand = jax.random.uniform(jax.random.PRNGKey(1), (4, 1, 16), minval=-1.0, maxval=1.0)
    s0 = jnp.array([0.1, -0.2, 0.3])
    final = jax.vmap(lambda c: W.open_loop(wm, s0, c)[0][-1])(jnp.moveaxis(cand, 2, 0))  # s_H [K, S]
    np.testing.assert_allclose(with_hooks(g, terminal_fn=ten_times).score_hak(s0, cand),
                               g.score_hak(s0, cand) + 10.0 * final[:, 0], rtol=1e-5, atol=1e-5)
    with pytest.raises(TypeError, match="terminal_fn: expected a callable"):
        with_hooks(lq_step, terminal_fn=1.0)
    with pytest.raises(ValueError, match="terminal_fn: must return a scalar per state"):
        P.plan(LQ_CFG, lq_step, S0, terminal_fn=lambda s: s)


def test_update_moves_the_key_on_so_a_hand_written_loop_draws_fresh_noise_and_is_the_plan():
    cfg = P.CEMConfig(horizon=3, max_iterations=3, num_candidates=64, elite_ratio=0.1, init_std=0.01)
    st = P.init_state(cfg, 5)
    keys, draws = [], []
    for _ in range(3):
        cand = P.sample(cfg, st)
        draws.append((np.asarray(cand) - np.asarray(st.mean)) / np.asarray(st.std))  # the noise: std 0.01 never clips
        keys.append(_raw(st.key)[0].tolist())
        st = P.update(cfg, st, cand, P.rollout_scores(lq_step, S0, cand))
    assert keys[0] != keys[1] != keys[2] != keys[0]
    assert max(float(np.mean(np.isclose(draws[i], draws[j]))) for i, j in ((0, 1), (1, 2), (0, 2))) < 0.01
    # sample then update is the planner's iteration: the same keys and the same refits
    ref = P.plan(cfg, lq_step, S0, key=5)
    assert _raw(st.key)[0].tolist() == _raw(ref.key)[0].tolist()
    for f in ("mean", "std", "best_seq", "best_score"):
        np.testing.assert_allclose(np.asarray(getattr(st, f)), np.asarray(getattr(ref, f)), rtol=1e-5, atol=1e-7)
    # a key given to sample is the caller's: used as given, whatever the state's key
    k = jax.random.key(9)
    np.testing.assert_array_equal(P.sample(cfg, st, k), P.sample(cfg, st.replace(key=jax.random.key(0)), k))
