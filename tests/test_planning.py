"""CEM planner: optimum of a linear-quadratic problem, real-time budget, warm start, policy."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax.plan import cem as P

from mqvae_jax.experiment.presets import cem_config, world_config
from mqvae_jax.plan.realtime import RealtimeCEM

A_LQ = np.array([[1.0, 0.1], [0.0, 1.0]])
B_LQ = np.array([[0.0, 0.5], [0.5, 0.0]])
RHO = 0.1
S0 = np.array([0.6, -0.4])


def lq_step(s, a):
    """A non-learned pure model: x' = A x + B a, r = -(|x|^2 + rho |a|^2)."""
    return jnp.asarray(A_LQ, jnp.float32) @ s + jnp.asarray(B_LQ, jnp.float32) @ a, -(s @ s + RHO * a @ a)


def lq_optimum(H):
    """Exact minimiser of sum_h |s_h|^2 + rho |a_h|^2 over the stacked actions (least squares)."""
    S = [np.zeros((2, 2 * H)) for _ in range(H)]
    c = [S0.copy()] + [None] * (H - 1)
    for h in range(1, H):
        c[h] = A_LQ @ c[h - 1]
        S[h] = A_LQ @ S[h - 1]
        S[h][:, 2 * (h - 1):2 * h] += B_LQ
    M = sum(Sh.T @ Sh for Sh in S) + RHO * np.eye(2 * H)
    v = sum(Sh.T @ ch for Sh, ch in zip(S, c))
    a = np.linalg.solve(M, -v)
    return a.reshape(H, 2), float(sum(ch @ ch for ch in c) + v @ a)  # J* = sum c^T c + v^T a*


def test_cem_reaches_lq_optimum():
    H = 4
    a_opt, cost_opt = lq_optimum(H)
    assert np.all(np.abs(a_opt) < 1.0)  # interior optimum: clipping does not change it
    cfg = P.CEMConfig(horizon=H, max_iterations=25, num_candidates=1000, elite_ratio=0.02)
    state = P.plan(cfg, lq_step, S0, key=0)
    sol = np.asarray(P.solution(cfg, state))
    assert np.abs(sol - a_opt).max() < 0.02
    assert -float(state.best_score) == pytest.approx(cost_opt, abs=1e-3)
    # The proposal has concentrated around the optimum too.
    assert np.abs(np.asarray(state.mean) - a_opt).max() < 0.05
    assert float(jnp.max(state.std)) < 0.05


def test_candidates_respect_bounds_and_elite_count():
    cfg = P.CEMConfig(horizon=3, max_iterations=1, num_candidates=150, elite_ratio=0.01,
                      action_low=(-0.5, 0.0), action_high=(0.5, 2.0), init_std=5.0)
    assert cfg.num_elites == math.ceil(0.01 * 150) == 2
    st = P.init_state(cfg, 1)
    cand = P.sample(cfg, st, jax.random.PRNGKey(0))
    assert cand.shape == (150, 3, 2)
    assert float(cand[..., 0].min()) >= -0.5 and float(cand[..., 0].max()) <= 0.5
    assert float(cand[..., 1].min()) >= 0.0 and float(cand[..., 1].max()) <= 2.0
    scores = jnp.arange(150.0).at[3].set(jnp.nan).at[7].set(jnp.inf)
    new = P.update(cfg, st, cand, scores)
    elites = cand[jnp.array([149, 148])]
    np.testing.assert_allclose(new.mean, 0.4 * st.mean + 0.6 * elites.mean(0), rtol=1e-6)
    np.testing.assert_allclose(new.std, 0.4 * st.std + 0.6 * elites.std(0), rtol=1e-6)
    np.testing.assert_array_equal(new.best_seq, cand[149])
    assert float(new.best_score) == 149.0
    with pytest.raises(ValueError, match="elite_ratio"):
        P.CEMConfig(elite_ratio=0.0)
    with pytest.raises(ValueError, match="action_low"):
        P.CEMConfig(action_low=1.0, action_high=1.0)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's TopK custom call")
def test_refit_selects_elites_with_top_k_not_a_full_sort():
    # Slicing element 0 out of top_k's results made XLA turn the selection into a full sort
    # of all K scores (25x slower refit on the CPU); the refit must keep the top-k.
    cfg = P.CEMConfig(horizon=4, max_iterations=2, num_candidates=2000)
    st = P.init_state(cfg, 0)
    hlo = jax.jit(lambda s, c, x: P.update_hak(cfg, s, c, x)).lower(
        st, jnp.zeros((4, 2, 2000)), jnp.zeros((2000,))).compile().as_text()
    assert 'custom_call_target="TopK"' in hlo
    assert not [line for line in hlo.splitlines() if " sort(" in line]


def test_warm_start_shifts_solution_by_one_step():
    cfg = P.CEMConfig(horizon=3, max_iterations=1, num_candidates=8, elite_ratio=0.25, action_dim=1)
    st = P.init_state(cfg, 0).replace(mean=jnp.array([[0.1], [0.2], [0.3]]),
                                      best_seq=jnp.array([[0.5], [0.6], [0.7]]),
                                      best_score=jnp.asarray(1.0), std=jnp.full((3, 1), 0.01))
    w = P.warm_start(cfg, st)
    np.testing.assert_allclose(w.mean[:, 0], [0.2, 0.3, 0.0])
    np.testing.assert_allclose(w.best_seq[:, 0], [0.6, 0.7, 0.0])
    np.testing.assert_allclose(w.std, 0.5)  # back to init_std = range / 4
    assert float(w.best_score) == -np.inf


def test_realtime_driver_stays_within_budget_plus_one_iteration():
    cfg = P.CEMConfig(horizon=4, max_iterations=30, num_candidates=20_000, elite_ratio=0.01)
    rt = RealtimeCEM(lq_step, cfg, budget_s=1e-6)
    a, info = rt.act(S0)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1.0)
    assert info["iterations"] == 1 == len(info["iteration_s"])  # always at least one iteration
    assert info["compile_s"] > 0
    per_iter = float(np.median(info["iteration_s"]))
    for budget in (3.5 * per_iter, 8.0 * per_iter):
        rt = RealtimeCEM(lq_step, cfg, budget_s=budget)
        for _ in range(3):
            a, info = rt.act(S0)
            n = info["iterations"]
            assert 1 <= n <= cfg.max_iterations and n == len(info["iteration_s"])
            # Overrun is bounded by the last iteration (plus the final host copy it reports).
            assert info["elapsed_s"] <= budget + max(info["iteration_s"]) + info["copy_s"] + 2e-3
            if n < cfg.max_iterations:  # it stopped early only because the next one would not fit
                assert info["elapsed_s"] + 0.5 * min(info["iteration_s"]) > 0.5 * budget
    rt = RealtimeCEM(lq_step, cfg.__class__(**{**cfg.__dict__, "max_iterations": 3}), budget_s=60.0)
    _, info = rt.act(S0)
    assert info["iterations"] == 3 and info["compile_s"] > 0
    _, info = rt.act(S0)
    assert info["iterations"] == 3 and info["compile_s"] == 0.0


def test_pipelined_driver_and_plan_and_act_give_the_plain_iterations_numbers():
    """Pipelining and one-program plans change when work is dispatched, not the numbers:
    the driver's n iterations (warm-started on the second call) equal n plain ``iterate``
    calls, and ``plan_and_act`` equals ``plan`` + ``solution``."""
    cfg = P.CEMConfig(horizon=3, max_iterations=4, num_candidates=500)
    rt = RealtimeCEM(lq_step, cfg, budget_s=60.0, key=3)
    a1, info1 = rt.act(S0)
    a2, info2 = rt.act(S0)
    assert info1["iterations"] == info2["iterations"] == 4
    st = P.init_state(cfg, 3)
    for i in range(8):
        if i == 4:
            first = np.asarray(P.solution(cfg, st)[0])
            st = P.warm_start(cfg, st)
        st = P.iterate(cfg, lq_step, st, S0)
    np.testing.assert_array_equal(a1, first)
    np.testing.assert_array_equal(a2, np.asarray(P.solution(cfg, st)[0]))
    assert info2["best_score"] == float(st.best_score)

    st_p = P.plan(cfg, lq_step, S0, iterations=3, key=5)
    st_a, act = P.plan_and_act(cfg, lq_step, S0, iterations=3, key=5)
    np.testing.assert_array_equal(act, np.asarray(P.solution(cfg, st_p)[0]))
    np.testing.assert_array_equal(np.asarray(st_a.mean), np.asarray(st_p.mean))
    # the iteration count is put on the device once, not on every call
    assert P._count(3) is P._count(3)
    with pytest.raises(ValueError, match="iterations"):
        P.plan_and_act(cfg, lq_step, S0, iterations=-1)


@functools.lru_cache(maxsize=None)
def tiny_encoder():
    """A VAE of 6 latent dims and its encoder's parameters (initialised once per test process:
    compiling the init takes ~12 s on the 2-core CPU)."""
    from mqvae_jax.core.networks import VAE

    vae = VAE(latent_dim=6, vec_dim=2)
    # Only the encoder's parameters are needed (init of the full VAE compiles the decoder too).
    params = jax.jit(lambda k: vae.init(k, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 2)), method=vae.encode))(
        jax.random.PRNGKey(0))
    return vae, params


def test_latent_policy_plans_on_masked_encoder_mean():
    from mqvae_jax import world as W
    from mqvae_jax.plan.policy import LatentCEMPolicy

    vae, params = tiny_encoder()
    img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    vec = np.array([0.3, -0.1], np.float32)
    mask = np.array([True, False, True, False, False, True])
    wm = W.init_world_model(3, 2, world_config("stretch-reach"), jax.random.PRNGKey(2), mask=mask)
    cfg = cem_config("stretch-reach", num_candidates=64, max_iterations=2)
    pol = LatentCEMPolicy(vae, params, wm, cfg, budget_s=5.0, cpu_constrained=True)  # mask: the world model's
    s = pol.encode(img, vec)
    # Reference through the decoder-free path only; the policy must match its masked mean.
    full = jax.jit(lambda p, x, v: vae.apply(p, x, v, method=vae.encode)[0][0])(
        params, jnp.asarray(img, jnp.float32)[None] / 255.0, vec[None])
    np.testing.assert_allclose(s, full[mask], rtol=1e-5, atol=1e-6)
    a, info = pol(img, vec)
    assert a.shape == (2,) and info["iterations"] == 2 and "encode_s" in info
    unmasked_wrong_size = W.init_world_model(3, 2, world_config("stretch-reach"), jax.random.PRNGKey(2))
    with pytest.raises(ValueError, match="state_dim"):
        LatentCEMPolicy(vae, params, unmasked_wrong_size, cfg, budget_s=1.0)


def test_pallas_selection_takes_top_ks_elite_set_and_refit():
    """The sort-free elite mask (interpreted on CPU) is top_k's set, ties and NaN included,
    and the refit built on it matches the top_k refit."""
    from mqvae_jax.plan.pallas_select import elite_mask

    rng = np.random.default_rng(4)
    for K, n in ((1000, 10), (37, 5), (64, 64), (300, 1)):
        s = rng.normal(size=K).astype(np.float32)
        s[: K // 3] = np.round(s[: K // 3], 1)  # many ties
        s[rng.integers(0, K, 3)] = np.nan
        s[-1] = np.inf
        clean = jnp.where(jnp.isfinite(s), s, -jnp.inf)
        ref = np.zeros(K)
        ref[np.asarray(jax.lax.top_k(clean, n)[1])] = 1.0
        np.testing.assert_array_equal(np.asarray(elite_mask(jnp.asarray(s), n)), ref, err_msg=f"K={K} n={n}")
    with pytest.raises(ValueError, match="num_elites"):
        elite_mask(jnp.zeros(4), 5)
    cfg = P.CEMConfig(horizon=3, num_candidates=1000, elite_ratio=0.01)
    cfg_p = P.CEMConfig(horizon=3, num_candidates=1000, elite_ratio=0.01, selection="pallas")
    st = P.init_state(cfg, 0)
    cand = P.sample_hak(cfg, st, jax.random.key(1))
    sc = jnp.asarray(rng.normal(size=1000).astype(np.float32))
    a, b = P.update_hak(cfg, st, cand, sc), P.update_hak(cfg_p, st, cand, sc)
    for f in ("mean", "std", "best_seq", "best_score"):
        np.testing.assert_allclose(np.asarray(getattr(b, f)), np.asarray(getattr(a, f)), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="selection"):
        P.CEMConfig(selection="sort")


SHARDED = """
import json, jax, jax.numpy as jnp, numpy as np
from mqvae_jax import world as W
from mqvae_jax.plan import cem as P
wm = W.init_world_model(6, 2, W.WorldModelConfig(dyn_hidden=(10, 10), rew_hidden=(10, 10)), jax.random.PRNGKey(0))
m = W.model_fn(wm)
cfg = P.CEMConfig(horizon=5, max_iterations=3, num_candidates=4000)
s0 = np.random.default_rng(0).normal(size=6).astype(np.float32)
a = P.plan(cfg, m, s0, key=2)
b = P.plan(cfg, m, s0, key=2, devices=jax.devices())
_, act = P.plan_and_act(cfg, m, s0, key=2, devices=jax.devices())
hlo = P.lower_plan(cfg, m, s0, iterations=3, key=2, devices=jax.devices()).compile().as_text()
gathers = [l.split("=")[1].split()[0] for l in hlo.splitlines() if " all-gather(" in l]
mp = W.model_fn(wm, impl="pallas")  # the Pallas rollout per device (interpreted on CPU)
cfg_p = P.CEMConfig(horizon=5, max_iterations=2, num_candidates=512)
pa, pb = P.plan(cfg_p, mp, s0, key=2), P.plan(cfg_p, mp, s0, key=2, devices=jax.devices())
from mqvae_jax.plan.realtime import RealtimeCEM
one, split = RealtimeCEM(m, cfg, 10.0, key=2), RealtimeCEM(m, cfg, 10.0, key=2, devices=jax.devices())
rt = [(one.act(s0, iterations=n)[0], split.act(s0, iterations=n)[0]) for n in (3, 2)]  # fresh, then warm
rt_local = "f32[5,2,1000]" in split._compiled.as_text()
from mqvae_jax.world.ensemble import stack_world_models
ens = {e: stack_world_models([W.init_world_model(6, 2, W.WorldModelConfig(dyn_hidden=(10, 10), rew_hidden=(10, 10)),
                                                  jax.random.PRNGKey(i)) for i in range(e)]) for e in (5, 3)}
ts5 = W.model_fn(ens[5], propagation="ts_inf")  # shards of 1000: a multiple of 5, each candidate keeps its member
ens_diff = float(np.max(np.abs(RealtimeCEM(ts5, cfg, 10.0, key=2).act(s0, iterations=2)[0]
                               - RealtimeCEM(ts5, cfg, 10.0, key=2, devices=jax.devices()).act(s0, iterations=2)[0])))
try:  # shards of 1000 over 3 members would renumber them
    RealtimeCEM(W.model_fn(ens[3], propagation="ts_inf"), cfg, 10.0, devices=jax.devices())
except ValueError as e:
    ens_err = str(e)
errs = {}
for name, kw in (("odd", dict(num_candidates=4001)), ("pallas", dict(selection="pallas")),
                 ("few", dict(num_candidates=4000, elite_ratio=0.5))):
    try:
        P.plan(P.CEMConfig(horizon=5, max_iterations=1, **kw), m, s0, devices=jax.devices())
    except ValueError as e:
        errs[name] = str(e)
print(json.dumps({"n": jax.device_count(), "diff": {f: float(jnp.max(jnp.abs(getattr(a, f) - getattr(b, f))))
                  for f in ("mean", "std", "best_seq", "best_score")},
                  "pallas_diff": max(float(jnp.max(jnp.abs(getattr(pa, f) - getattr(pb, f))))
                                     for f in ("mean", "std", "best_seq", "best_score")),
                  "act": np.asarray(act).tolist(), "sol": np.asarray(P.solution(cfg, a)[0]).tolist(),
                  "local": "f32[5,2,1000]" in hlo, "gathers": gathers, "errs": errs,
                  "rt_diff": max(float(np.max(np.abs(x - y))) for x, y in rt), "rt_local": rt_local,
                  "ens_diff": ens_diff, "ens_err": ens_err}))
"""


def test_population_split_over_four_devices_matches_one_device_and_gathers_only_each_shards_elites():
    """Issue 8's code path on CPU: the K candidates sharded over 4 (virtual) devices give the
    one-device plan (XLA and Pallas rollouts); each device holds K/4 candidates, and the only
    collective of an iteration gathers each device's own top num_elites (sequences and scores
    packed in one array), from which the global elites are selected; a split whose shards hold
    fewer candidates than the elites is refused. The real-time driver's split
    (``RealtimeCEM(devices=...)``, what ``evaluate.plan_devices`` uses) acts as the one-device
    driver, fresh and warm-started, also for a TS-inf ensemble whose shards keep every
    candidate's member; a split that would not is refused."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["n"] == 4 and r["local"]
    assert max(r["diff"].values()) < 1e-5, r["diff"]
    assert r["pallas_diff"] < 1e-5
    np.testing.assert_allclose(r["act"], r["sol"], atol=1e-6)
    # one gather per iteration: [H * A + 1, 4 x 40] (each device's 40 elites and their scores),
    # never the [5, 2, 4000] candidates or the 4000 scores
    assert len(r["gathers"]) == 1 and r["gathers"][0].startswith("f32[11,160]"), r["gathers"]
    assert "multiple of the 4 devices" in r["errs"]["odd"] and "selection" in r["errs"]["pallas"]
    assert "fewer than the 2000 elites" in r["errs"]["few"], r["errs"]
    assert r["rt_diff"] < 1e-5 and r["rt_local"], (r["rt_diff"], r["rt_local"])
    assert r["ens_diff"] < 1e-5 and "3 ensemble members" in r["ens_err"], (r["ens_diff"], r["ens_err"])


def test_plan_devices_beyond_the_backend_fail_naming_the_flag():
    """One CPU device (this process): asking the policy for a 2-device split fails at once,
    naming plan_devices and the XLA flag that gives a CPU more devices; 1 means no split."""
    import jax
    from mqvae_jax.plan.policy import plan_devices_of

    assert plan_devices_of(1) is None
    n = len(jax.devices("cpu"))
    with pytest.raises(ValueError, match=r"plan_devices: .*xla_force_host_platform_device_count"):
        plan_devices_of(n + 1, cpu_constrained=True)
    with pytest.raises(ValueError, match="plan_devices: must be >= 1"):
        plan_devices_of(0)
