"""Ensemble world models: bootstrap training as one program, one-file persistence, expectation and
TS-inf propagation in the CEM rollout, the disagreement penalty, and the config that selects them."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax import world as W
from mqvae_jax.experiment import config as C, presets as PR
from mqvae_jax.plan import cem as P
from test_world_model import _linear_system  # tests/ is on sys.path (pytest prepend import mode)


CFG = W.WorldModelConfig(dyn_hidden=(8,), rew_hidden=(8,), epochs=3, batch_size=64)


def _leaves(wm):
    return [np.asarray(x) for x in jax.tree.leaves((wm.dyn_params, wm.rew_params))]


def _random_members(E, S=3, A=2, seed=0, mask=None, predict_delta=False):
    """``E`` distinguishable models: random weights of the model's shapes (LayerNorm affines
    around 1 and 0, so no unit passes by symmetry). Built from the shapes alone, nothing compiles."""
    cfg = W.WorldModelConfig(dyn_hidden=(8, 8), rew_hidden=(6,), predict_delta=predict_delta)
    tmpl = jax.eval_shape(lambda: W.init_world_model(S, A, cfg, jax.random.PRNGKey(0), mask=mask))
    out = []
    for e in range(E):
        rng = np.random.default_rng(seed + e)

        def draw(path, x):
            base = 1.0 if "scale" in jax.tree_util.keystr(path) else 0.0
            return jnp.asarray(base + 0.5 * rng.normal(size=x.shape), jnp.float32)

        out.append(tmpl.replace(dyn_params=jax.tree_util.tree_map_with_path(draw, tmpl.dyn_params),
                                rew_params=jax.tree_util.tree_map_with_path(draw, tmpl.rew_params)))
    return out


# The rollouts under test, compiled (op-by-op dispatch of a scan costs more than its compile).
_score = jax.jit(lambda fn, s0, cand: fn.score_hak(s0, cand))
_returns = jax.jit(lambda fn, s0, cand: fn.member_returns_hak(s0, cand))


def test_members_differ_and_each_equals_a_model_trained_alone_on_its_own_resample():
    train, val = _linear_system(300, s_dim=3, seed=0), _linear_system(60, s_dim=3, seed=1)
    key = jax.random.PRNGKey(7)
    (ens,), (hists,) = W.train_world_ensembles(train, val, CFG, [key], 2, progress=False)
    assert isinstance(ens, W.WorldEnsemble) and ens.size == 2 and len(hists) == 2
    members = ens.members()
    assert not np.allclose(np.concatenate([x.ravel() for x in _leaves(members[0])]),
                           np.concatenate([x.ravel() for x in _leaves(members[1])]))
    n = train["s"].shape[0]
    rows_seen = []
    for e, k_e in enumerate(W.member_keys(key, 2)):
        rows = np.asarray(W.bootstrap_rows(k_e, n))
        assert len(np.unique(rows)) < n  # drawn with replacement: not the split itself
        rows_seen.append(rows)
        # the same member trained alone, without resampling, on the rows of its resample
        alone, h_alone = W.train_world_model({k: v[rows] for k, v in train.items()}, val, CFG, key=k_e, progress=False)
        for x, y in zip(_leaves(members[e]), _leaves(alone)):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(hists[e]["val_dyn"], h_alone["val_dyn"], rtol=1e-5)
    assert not np.array_equal(rows_seen[0], rows_seen[1])  # each member its own resample


def test_one_member_reproduces_the_single_model_training_and_plan_bit_for_bit():
    train, val = _linear_system(300, s_dim=3, seed=0), _linear_system(60, s_dim=3, seed=1)
    keys = [jax.random.PRNGKey(3)]
    single, h_single = W.train_world_models(train, val, CFG, keys, progress=False)
    got, h_got = W.train_world_ensembles(train, val, CFG, keys, 1, progress=False)
    for a, b, ha, hb in zip(single, got, h_single, h_got):
        assert isinstance(b, W.WorldModel)  # one model per seed, no resample: the paper's
        for x, y in zip(_leaves(a), _leaves(b)):
            np.testing.assert_array_equal(x, y)
        assert ha == hb
    wm = single[0]
    ref = W.model_fn(wm)
    # an ensemble of one, and the ensemble options on one model, plan with the single model's rollout
    for fn in (W.model_fn(W.stack_world_models([wm])), W.model_fn(wm, propagation="ts_inf", disagreement_penalty=2.0)):
        assert isinstance(fn, W.WorldModelFn)
        cfg = P.CEMConfig(horizon=4, max_iterations=3, num_candidates=64, elite_ratio=0.1)
        s0 = jnp.asarray(train["s"][0])
        a, b = P.plan(cfg, ref, s0, key=1), P.plan(cfg, fn, s0, key=1)
        np.testing.assert_array_equal(np.asarray(a.best_seq), np.asarray(b.best_seq))
        np.testing.assert_array_equal(np.asarray(a.best_score), np.asarray(b.best_score))


@jax.jit
def _rollout(wm, s, cand):
    """Reference: ``wm`` alone from start states ``s [K, S]`` under ``cand [H, A, K]``: the states
    ``[H+1, K, S]`` and the rewards ``[H, K]`` it visits and predicts."""
    f = W.WorldModelFn(wm)

    def body(s, a):
        return f.next_state(s, a.T), (s, f.reward(s, a.T))

    last, (states, rewards) = jax.lax.scan(body, s, cand)
    return jnp.concatenate([states, last[None]]), rewards


@jax.jit
def _reward_sums(wm, states, cand):
    """``[K]`` sums of ``wm``'s rewards at ``states[:-1]`` (``[H+1, K, S]``) under ``cand``."""
    return jnp.sum(W.WorldModelFn(wm).reward(states[:-1], jnp.swapaxes(cand, 1, 2)), axis=0)


def test_ts_inf_assigns_each_candidate_one_member_for_the_whole_horizon():
    E, H, K = 3, 4, 7  # K not a multiple of E: the last group is padded
    members = _random_members(E)
    ens = W.stack_world_models(members)
    s0 = jnp.asarray([0.3, -0.2, 0.5], jnp.float32)
    start = jnp.broadcast_to(s0, (K, 3))
    cand = jax.random.uniform(jax.random.PRNGKey(1), (H, 2, K), minval=-1, maxval=1)
    got = np.asarray(_score(W.model_fn(ens, propagation="ts_inf"), s0, cand))
    runs = [_rollout(m, start, cand) for m in members]
    alone = np.stack([np.asarray(r.sum(0)) for _, r in runs])  # [E, K]: each member alone on every candidate
    own = np.arange(K) % E
    np.testing.assert_allclose(got, alone[own, np.arange(K)], rtol=1e-4, atol=1e-4)
    # the members are told apart: any other member scores otherwise ...
    for k in range(K):
        assert min(abs(alone[own[k], k] - alone[o, k]) for o in range(E) if o != own[k]) > 1e-2
    # ... and so does a switch to the next member after the first step
    switched = np.array([float(runs[own[k]][1][0, k]) + float(_rollout(members[(own[k] + 1) % E],
                                                                       runs[own[k]][0][1], cand[1:])[1].sum(0)[k])
                         for k in range(K)])
    assert np.all(np.abs(switched - got) > 1e-2)
    # with a penalty: the own member's return less kappa * std of every member's reward sum along
    # that member's trajectory
    kappa = 0.7
    fn = W.model_fn(ens, propagation="ts_inf", disagreement_penalty=kappa)
    own_ret, per_member = (np.asarray(x) for x in _returns(fn, s0, cand))
    np.testing.assert_allclose(own_ret, got, rtol=1e-4, atol=1e-4)
    ref = np.stack([np.stack([np.asarray(_reward_sums(m, runs[e][0], cand)) for m in members]) for e in range(E)])
    np.testing.assert_allclose(per_member, ref[own, :, np.arange(K)].T, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(_score(fn, s0, cand)), own_ret - kappa * per_member.std(axis=0),
                               rtol=1e-4, atol=1e-4)
    # the other hidden-state layout computes the same
    kf = W.model_fn(ens, propagation="ts_inf", disagreement_penalty=kappa, layout="kf" if fn.members.layout == "fk" else "fk")
    np.testing.assert_allclose(np.asarray(_returns(kf, s0, cand)[1]), per_member, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("layout, chunk, delta", [("fk", 0, False), ("kf", 0, True), ("kf", 2, False)])  # chunk 2 of K = 5: blocks, padded
def test_expectation_propagates_the_members_mean_state_and_averages_their_rewards(layout, chunk, delta):
    E, H, K = 3, 4, 5
    members = _random_members(E, seed=10, predict_delta=delta)
    ens = W.stack_world_models(members)
    s0 = jnp.asarray([0.1, 0.4, -0.3], jnp.float32)
    cand = jax.random.uniform(jax.random.PRNGKey(2), (H, 2, K), minval=-1, maxval=1)
    kappa = 0.5
    fn = W.model_fn(ens, propagation="expectation", disagreement_penalty=kappa, layout=layout, chunk=chunk)
    got = np.asarray(_score(fn, s0, cand))

    @jax.jit
    def reference(members, cand):  # step by step: every member from the mean state, then their mean
        fns = [W.WorldModelFn(m) for m in members]
        s, R = jnp.broadcast_to(s0, (K, 3)), jnp.zeros((E, K))
        for h in range(H):
            a = cand[h].T
            R = R + jnp.stack([f.reward(s, a) for f in fns])
            s = sum(f.next_state(s, a) for f in fns) / E
        return R

    R = np.asarray(reference(members, cand))
    np.testing.assert_allclose(got, R.mean(0) - kappa * R.std(0), rtol=1e-4, atol=1e-4)


def _sign_member(c, b):
    """S = A = 1; the state never moves (delta head of zeros) and the reward is ``b + c`` for a
    positive action, ``b - c`` for a negative one (a two-unit LayerNorm saturates to the sign)."""
    cfg = W.WorldModelConfig(dyn_hidden=(2,), rew_hidden=(2,), predict_delta=True)
    wm = jax.eval_shape(lambda: W.init_world_model(1, 1, cfg, jax.random.PRNGKey(0)))
    dyn = jax.tree.map(lambda x: np.zeros(x.shape, np.float32), wm.dyn_params)
    rew = jax.tree.map(lambda x: np.zeros(x.shape, np.float32), wm.rew_params)
    blk = rew["params"]["_DenseBlock_0"]
    blk["Dense_0"]["kernel"] = np.array([[0.0, 0.0], [10.0, -10.0]], np.float32)
    blk["LayerNorm_0"]["scale"] = np.full((2,), 20.0, np.float32)
    rew["params"]["mean"]["kernel"] = np.array([[c], [0.0]], np.float32)
    rew["params"]["mean"]["bias"] = np.array([b], np.float32)
    return wm.replace(dyn_params=jax.tree.map(jnp.asarray, dyn), rew_params=jax.tree.map(jnp.asarray, rew))


def test_disagreement_penalty_ranks_a_disagreeing_candidate_below_an_agreeing_one_with_equal_mean():
    # member 0: r(+) = 1, r(-) = 0; member 1: r(+) = 1, r(-) = 2. Over H = 3 steps candidate
    # "+" has returns (3, 3), candidate "-" (0, 6): the same mean 3, std 0 and 3.
    ens = W.stack_world_models([_sign_member(0.5, 0.5), _sign_member(-0.5, 1.5)])
    cand = jnp.asarray(np.stack([np.full((3, 1), 0.5), np.full((3, 1), -0.5)], axis=-1), jnp.float32)  # [H, A, 2]
    s0 = jnp.zeros((1,), jnp.float32)
    plain = np.asarray(_score(W.model_fn(ens), s0, cand))
    np.testing.assert_allclose(plain, [3.0, 3.0], atol=1e-4)  # equal mean return: a tie without the penalty
    _, per_member = _returns(W.model_fn(ens), s0, cand)
    np.testing.assert_allclose(np.asarray(per_member), [[3.0, 0.0], [3.0, 6.0]], atol=1e-4)
    pen = np.asarray(_score(W.model_fn(ens, disagreement_penalty=0.5), s0, cand))
    np.testing.assert_allclose(pen, [3.0, 3.0 - 0.5 * 3.0], atol=1e-4)
    # the planner's elite selection follows: with one elite the agreeing candidate is kept
    cfg = P.CEMConfig(horizon=3, action_dim=1, num_candidates=2, elite_ratio=0.5, smoothing=0.0)
    st = jax.jit(P.update_hak, static_argnums=0)(cfg, P.init_state(cfg, 0), cand, jnp.asarray(pen))
    np.testing.assert_allclose(np.asarray(st.best_seq), np.full((3, 1), 0.5))


def test_ensemble_artifact_round_trips_as_one_file_and_single_files_load_as_before(tmp_path):
    mask = np.array([True, False, True, True])
    ens = W.stack_world_models(_random_members(3, mask=mask))
    W.save_world_model(tmp_path / "ens.npz", ens)
    back = W.load_world_model(tmp_path / "ens.npz", expect_state_dim=3, expect_action_dim=2)
    assert isinstance(back, W.WorldEnsemble) and back.size == 3 and back.mask == ens.mask
    for x, y in zip(_leaves(ens.stacked), _leaves(back.stacked)):
        np.testing.assert_array_equal(x, y)
    with np.load(tmp_path / "ens.npz") as f:
        meta = json.loads(bytes(f["__meta__"]).decode())
        arrays = {k: f[k] for k in f.files}
    assert meta["format_version"] == W.ENSEMBLE_FORMAT_VERSION and meta["ensemble_size"] == 3
    # one model's file is what it always was, and loads as one model
    one = ens.member(1)
    W.save_world_model(tmp_path / "one.npz", one)
    with np.load(tmp_path / "one.npz") as f:
        assert "ensemble_size" not in json.loads(bytes(f["__meta__"]).decode())
    got = W.load_world_model(tmp_path / "one.npz")
    assert isinstance(got, W.WorldModel)
    for x, y in zip(_leaves(one), _leaves(got)):
        np.testing.assert_array_equal(x, y)
    # an ensemble file that claims the single-model version, or has a member too few, is refused
    for change, match in ((dict(format_version=W.FORMAT_VERSION), "format_version"), (dict(ensemble_size=2), "shape")):
        bad = {**arrays, "__meta__": np.frombuffer(json.dumps({**meta, **change}).encode(), np.uint8)}
        np.savez(tmp_path / "bad.npz", **bad)
        with pytest.raises(W.WorldModelError, match=match):
            W.load_world_model(tmp_path / "bad.npz")


def test_pallas_rollout_refuses_an_ensemble_and_bad_options_are_named():
    ens = W.stack_world_models(_random_members(2))
    with pytest.raises(ValueError, match="impl: 'pallas' rolls out one world model"):
        W.model_fn(ens, impl="pallas")
    with pytest.raises(ValueError, match="propagation"):
        W.model_fn(ens, propagation="ts1")
    with pytest.raises(ValueError, match="disagreement_penalty"):
        W.model_fn(ens, disagreement_penalty=-1.0)


def test_config_ensemble_fields_are_validated_in_one_line_and_stay_out_of_old_hashes():
    base = PR.make_config("stretch-reach", "tiny")
    for item, key in (("world.ensemble_size=0", "world.ensemble_size"),
                      ("evaluate.propagation=ts1", "evaluate.propagation"),
                      ("evaluate.disagreement_penalty=0.5", "evaluate.disagreement_penalty"),  # one model
                      ("evaluate.propagation=ts_inf", "evaluate.propagation")):
        with pytest.raises(C.ConfigError) as e:
            C.validate(C.apply_overrides(base, [item]))
        assert e.value.key == key and "\n" not in str(e.value) and str(e.value).startswith(key + ": ")
    ok = C.validate(C.apply_overrides(base, ["world.ensemble_size=5", "evaluate.propagation=ts_inf",
                                             "evaluate.disagreement_penalty=0.5"]))
    assert ok.world.ensemble_size == 5
    # at their defaults the new fields are in no stage's hash (runs made before them keep theirs)
    assert "ensemble_size" not in C.stage_config(base, "train-world")["world"]
    assert not {"propagation", "disagreement_penalty"} & set(C.stage_config(base, "evaluate")["evaluate"])
    report = C.stage_config(base, "report")["all"]
    assert "ensemble_size" not in report["world"] and "propagation" not in report["evaluate"]
    h0 = {s: C.stage_hash(base, s) for s in C.STAGES}
    for items, changed in ((["world.ensemble_size=5"], {"train-world", "report"}),
                           (["world.ensemble_size=5", "evaluate.propagation=ts_inf"],
                            {"train-world", "evaluate", "report"})):
        cfg = C.apply_overrides(base, items)
        assert {s for s in C.STAGES if C.stage_hash(cfg, s) != h0[s]} == changed, items


def test_latent_policy_plans_over_the_ensemble():
    from mqvae_jax.core.networks import VAE
    from mqvae_jax.plan.policy import LatentCEMPolicy

    vae = VAE(latent_dim=4, vec_dim=2)
    # the encoder's parameter shapes only (nothing is encoded here: the planning is what is checked)
    shapes = jax.eval_shape(lambda k: vae.init(k, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 2)), method=vae.encode),
                            jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    mask = np.array([True, False, True, True])
    ens = W.stack_world_models(_random_members(3, mask=mask))
    cfg = P.CEMConfig(horizon=3, max_iterations=2, num_candidates=30, elite_ratio=0.1)
    pol = LatentCEMPolicy(vae, params, ens, cfg, budget_s=5.0, cpu_constrained=True, propagation="ts_inf",
                          disagreement_penalty=0.3)
    fn = pol.planner.model_fn
    assert isinstance(fn, W.EnsembleModelFn) and fn.size == 3
    assert (fn.propagation, fn.disagreement_penalty) == ("ts_inf", 0.3)
    a, info = pol.planner.act(jnp.asarray([0.2, -0.1, 0.4]), iterations=2)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1) and info["iterations"] == 2
