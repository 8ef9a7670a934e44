"""World model: NLL training, masking, fused rollout, persistence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax.plan import cem as planning
from mqvae_jax import world as W
from mqvae_jax.experiment.presets import world_config
from mqvae_jax.world import layers as L


def _linear_system(n, s_dim=4, a_dim=2, seed=0, noise=0.05):
    rng = np.random.default_rng(seed)
    A = 0.9 * np.eye(s_dim) + 0.05 * rng.normal(size=(s_dim, s_dim))
    B = 0.3 * rng.normal(size=(a_dim, s_dim))
    s = rng.normal(size=(n, s_dim))
    a = rng.uniform(-1, 1, (n, a_dim))
    s_next = s @ A + a @ B + noise * rng.normal(size=(n, s_dim))
    r = -(s ** 2).sum(1) - 0.1 * (a ** 2).sum(1) + noise * rng.normal(size=n)
    return W.latent_transitions(s, s_next, a, r)


def test_nll_falls_on_synthetic_linear_system():
    train, val = _linear_system(2048, seed=0), _linear_system(512, seed=1)
    cfg = W.WorldModelConfig(dyn_hidden=(16, 16), rew_hidden=(16, 8), epochs=12, batch_size=128, seed=0)
    before = W.nll(W.init_world_model(4, 2, cfg, jax.random.PRNGKey(cfg.seed)), val)
    wm, hist = W.train_world_model(train, val, cfg, progress=False)
    after = W.nll(wm, val)
    assert len(hist["val_dyn"]) == cfg.epochs and len(hist["train_rew"]) == cfg.epochs
    # The dynamics NLL (4 dims, noise std 0.05) must fall by a wide margin, not by noise.
    assert float(after["dyn"].mean()) < float(before["dyn"].mean()) - 3.0
    assert float(after["rew"].mean()) < float(before["rew"].mean()) - 1.0
    assert hist["val_dyn"][-1] < hist["val_dyn"][0]
    # Same seed -> same numbers.
    wm2, hist2 = W.train_world_model(train, val, cfg, progress=False)
    np.testing.assert_allclose(hist2["val_dyn"], hist["val_dyn"], rtol=1e-6)


def test_vmapped_members_equal_models_trained_alone_and_bootstrap_members_differ():
    train, val = _linear_system(600, seed=0), _linear_system(100, seed=1)
    cfg = W.WorldModelConfig(dyn_hidden=(8,), rew_hidden=(8,), epochs=6, batch_size=64)
    keys = [jax.random.PRNGKey(s) for s in (3, 4, 5)]
    wms, hists = W.train_world_models(train, val, cfg, keys, progress=False)
    for k, wm, h in zip(keys, wms, hists):
        alone, h_alone = W.train_world_model(train, val, cfg, key=k, progress=False)
        for x, y in zip(jax.tree.leaves((wm.dyn_params, wm.rew_params)),
                        jax.tree.leaves((alone.dyn_params, alone.rew_params))):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(h["val_dyn"], h_alone["val_dyn"], rtol=1e-5)
        assert h["diverged_epoch"] is None
    leaves = [np.concatenate([np.ravel(x) for x in jax.tree.leaves(m.dyn_params)]) for m in wms]
    assert not np.allclose(leaves[0], leaves[1])  # members start from their own initialisation
    # Bootstrap: each member sees its own resample, so even one key's curve changes.
    boot, bh = W.train_world_models(train, val, cfg, keys[:1], progress=False, bootstrap=True)
    assert not np.allclose(bh[0]["train_dyn"], hists[0]["train_dyn"])


def test_divergence_guard_freezes_a_member_at_its_last_finite_parameters():
    train, val = _linear_system(256, seed=0), _linear_system(64, seed=1)
    cfg = W.WorldModelConfig(dyn_hidden=(8,), rew_hidden=(8,), epochs=4, batch_size=64, dyn_lr=1e30, rew_lr=1e30)
    wm, hist = W.train_world_model(train, val, cfg, key=jax.random.PRNGKey(0), progress=False)
    assert hist["diverged_epoch"] is not None
    for x in jax.tree.leaves((wm.dyn_params, wm.rew_params)):
        assert np.all(np.isfinite(np.asarray(x)))


def _expected_params(in_dim, hidden, out_dim):
    sizes = [in_dim, *hidden]
    n = sum(sizes[i] * sizes[i + 1] + 3 * sizes[i + 1] for i in range(len(hidden)))  # W, b, LN scale+bias
    return n + 2 * (hidden[-1] * out_dim + out_dim)  # mean and log-std heads


def test_masking_shrinks_model_inputs_and_outputs():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(64, 50)).astype(np.float32)
    mask = np.zeros(50, bool)
    mask[[1, 4, 9, 16, 25, 36, 41, 49]] = True
    full = W.latent_transitions(z, z, rng.normal(size=(64, 2)), rng.normal(size=64))
    masked = W.latent_transitions(z, z, rng.normal(size=(64, 2)), rng.normal(size=64), mask=mask)
    assert full["s"].shape == (64, 50) and masked["s"].shape == (64, 8)
    np.testing.assert_array_equal(masked["s"], z[:, mask])
    cfg = world_config("highway")
    wm_full = W.init_world_model(50, 2, cfg, jax.random.PRNGKey(0))
    wm_mask = W.init_world_model(8, 2, cfg, jax.random.PRNGKey(0), mask=mask)
    pf, pm = W.param_count(wm_full), W.param_count(wm_mask)
    assert pf["dynamics"] == _expected_params(52, (50, 50), 50)
    assert pm["dynamics"] == _expected_params(10, (50, 50), 8)
    assert pm["reward"] == _expected_params(10, (20, 10), 1)
    assert pm["total"] < pf["total"] and pm["reward"] < pf["reward"]
    lf, lm = W.layer_sizes(wm_full), W.layer_sizes(wm_mask)
    assert lf["dynamics"]["layers"][0] == (52, 50) and lm["dynamics"]["layers"][0] == (10, 50)
    assert lf["dynamics"]["layers"][-1] == (50, 100) and lm["dynamics"]["layers"][-1] == (50, 16)
    assert lm["total_io"] < lf["total_io"]
    with pytest.raises(ValueError, match="mask"):
        W.latent_transitions(z, z, rng.normal(size=(64, 2)), rng.normal(size=64), mask=np.ones(49, bool))


@pytest.mark.parametrize("predict_delta", [False, True])
def test_fused_score_equals_step_by_step_rollout(predict_delta):
    cfg = W.WorldModelConfig(dyn_hidden=(12, 9), rew_hidden=(7, 5), predict_delta=predict_delta)
    wm = W.init_world_model(6, 2, cfg, jax.random.PRNGKey(3))
    # Random LayerNorm affine parameters so the check does not pass by symmetry.
    leaves, tdef = jax.tree.flatten(wm)
    rng = np.random.default_rng(4)
    wm = jax.tree.unflatten(tdef, [x + 0.3 * rng.normal(size=x.shape).astype(np.float32) for x in leaves])
    s0 = jax.random.normal(jax.random.PRNGKey(5), (6,))
    acts = jax.random.uniform(jax.random.PRNGKey(6), (9, 4, 2), minval=-1, maxval=1)
    f = W.model_fn(wm, fuse="no")
    ref = jnp.stack([W.open_loop(wm, s0, a)[1].sum() for a in acts])
    generic = jax.jit(planning.rollout_scores)(jax.tree_util.Partial(lambda s, a: f(s, a)), s0, acts)
    for fuse in ("yes", "no"):
        score = jax.jit(lambda m, s, a: m.score(s, a))(W.model_fn(wm, fuse=fuse), s0, acts)
        np.testing.assert_allclose(score, ref, rtol=1e-4, atol=1e-4)
    # The planner's layout ([H, A, K]) in both hidden layouts, in blocks that need padding.
    hak = jnp.transpose(acts, (1, 2, 0))
    for kw in (dict(layout="kf", chunk=4, fuse="yes"), dict(layout="fk", chunk=0, fuse="no"),
               dict(layout="kf", chunk=4, fuse="yes", center=False), dict(layout="fk", fuse="no", center=False),
               dict(layout="generic")):
        score = jax.jit(lambda m, s, a: m.score_hak(s, a))(W.model_fn(wm, **kw), s0, hak)
        np.testing.assert_allclose(score, ref, rtol=1e-4, atol=1e-4, err_msg=str(kw))
    np.testing.assert_allclose(generic, ref, rtol=1e-4, atol=1e-4)
    # The hand-written forward used for planning equals the flax module's means.
    s, a = jax.random.normal(jax.random.PRNGKey(7), (3, 6)), acts[0, :3]
    mine = jax.jit(lambda m, s, a: m(s, a))(f, s, a)
    flax_means = jax.jit(lambda m, s, a: (m.dynamics(s, a)[0], m.reward(s, a)[0]))(wm, s, a)
    np.testing.assert_allclose(mine[0], flax_means[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(mine[1], flax_means[1], rtol=1e-5, atol=1e-5)
    states, rewards = W.open_loop(wm, s0, acts[0])
    assert states.shape == (5, 6) and rewards.shape == (4,)
    np.testing.assert_allclose(states[0], s0)


def test_new_weights_do_not_recompile_the_planner():
    cfg = W.WorldModelConfig(dyn_hidden=(5,), rew_hidden=(4,))
    ccfg = planning.CEMConfig(horizon=2, max_iterations=2, num_candidates=16, elite_ratio=0.25)
    st = planning.init_state(ccfg, 0)
    planning.iterate(ccfg, W.model_fn(W.init_world_model(3, 2, cfg, jax.random.PRNGKey(0))), st, jnp.zeros(3))
    n = planning._iterate_jit._cache_size()
    planning.iterate(ccfg, W.model_fn(W.init_world_model(3, 2, cfg, jax.random.PRNGKey(1))), st, jnp.ones(3))
    assert planning._iterate_jit._cache_size() == n


def test_save_load_roundtrip_and_clear_errors(tmp_path):
    mask = np.array([True, False, True, True, False])
    wm = W.init_world_model(3, 2, world_config("stretch-reach"), jax.random.PRNGKey(0), mask=mask)
    path = tmp_path / "wm.npz"
    W.save_world_model(path, wm)
    back = W.load_world_model(path)
    assert back.mask == wm.mask and back.dyn_hidden == (10, 10) and back.latent_dim == 5
    for x, y in zip(jax.tree.leaves(wm), jax.tree.leaves(back)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(W.WorldModelError, match="state_dim"):
        W.load_world_model(path, expect_state_dim=4)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(W.WorldModelError, match="corrupt"):
        W.load_world_model(bad)
    with pytest.raises(W.WorldModelError, match="no such"):
        W.load_world_model(tmp_path / "missing.npz")


def test_unmask_latent_fills_dropped_dims():
    mask = np.array([False, True, False, True])
    s = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(W.unmask_latent(s, mask), [[0, 1, 0, 2], [0, 3, 0, 4]])
    np.testing.assert_array_equal(W.unmask_latent(s, mask, fill=jnp.full(4, 9.0)), [[9, 1, 9, 2], [9, 3, 9, 4]])
    with pytest.raises(ValueError, match="mask keeps"):
        W.unmask_latent(jnp.ones((2, 3)), mask)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="dyn_lr"):
        W.WorldModelConfig(dyn_lr=0.0)
    with pytest.raises(ValueError, match="rew_hidden"):
        W.WorldModelConfig(rew_hidden=())
    assert world_config("stretch-reach").dyn_hidden == (10, 10)


def _perturbed(S, cfg, seed=0, scale=0.1):
    wm = W.init_world_model(S, 2, cfg, jax.random.PRNGKey(seed))
    leaves, tdef = jax.tree.flatten(wm)
    rng = np.random.default_rng(seed)
    return jax.tree.unflatten(tdef, [x + scale * rng.normal(size=x.shape).astype(np.float32) for x in leaves])


@pytest.mark.parametrize("S", [8, 50])
def test_faster_rollouts_score_the_float32_elite_set_like_the_reference(S):
    """Every rollout variant the planner can be given ranks and scores the float32 reference's
    elites (flax means, step by step) alike: float32 variants (centred or not, folded or not,
    either layout, in blocks) to float rounding, bfloat16 operands within a few percent of the
    elites' score spread."""
    wm = _perturbed(S, world_config("highway"))
    ccfg = planning.CEMConfig(horizon=4, num_candidates=2000, elite_ratio=0.01)
    pop = planning.sample_hak(ccfg, planning.init_state(ccfg, 0), jax.random.PRNGKey(1))
    s0 = jax.random.normal(jax.random.PRNGKey(2), (S,))
    score = jax.jit(lambda m, c: planning.scores_hak(m, s0, c))
    ref = np.asarray(score(jax.tree_util.Partial(lambda m, s, a: (m.dynamics(s, a)[0], m.reward(s, a)[0]), wm), pop))
    n = ccfg.num_elites
    elites = np.argsort(-ref, kind="stable")[:n]
    spread = float(ref[elites].max() - ref[elites].min())
    assert spread > 0
    variants = [dict(), dict(layout="kf", chunk=0), dict(layout="kf", chunk=300), dict(layout="fk", chunk=0),
                dict(layout="fk", chunk=700), dict(layout="kf", center=False), dict(layout="fk", center=False),
                dict(layout="kf", fuse="yes"), dict(layout="fk", fuse="no"), dict(layout="generic"),
                dict(layout="kf", dtype="bfloat16"), dict(layout="fk", dtype="bfloat16")]
    for kw in variants:
        sc = np.asarray(score(W.model_fn(wm, **kw), pop))
        err = float(np.max(np.abs(sc[elites] - ref[elites])))
        overlap = len(set(np.argsort(-sc, kind="stable")[:n].tolist()) & set(elites.tolist())) / n
        if kw.get("dtype") == "bfloat16":
            assert err < 0.1 * spread and overlap >= 0.8, (kw, err, spread, overlap)
        else:
            assert err < 1e-4 * (1 + float(np.max(np.abs(ref)))) and overlap >= 0.95, (kw, err, overlap)


def test_centred_layers_give_zero_mean_pre_activations_and_the_same_layer_norm():
    """Centring a layer's weight columns and bias over its units leaves LayerNorm's output
    unchanged (it subtracts the feature mean anyway), and the centred pre-activations have
    mean zero, which is why the rollout may skip that reduction."""
    rng = np.random.default_rng(0)
    w, b = jnp.asarray(rng.normal(size=(7, 12)), jnp.float32), jnp.asarray(rng.normal(size=12) + 3.0, jnp.float32)
    g, be = jnp.asarray(rng.normal(size=12), jnp.float32), jnp.asarray(rng.normal(size=12), jnp.float32)
    x = jnp.asarray(rng.normal(size=(5, 7)), jnp.float32)
    ((wc, bc, _, _),) = L.centred([(w, b, g, be)])
    pre = x @ wc + bc
    np.testing.assert_allclose(np.asarray(jnp.mean(pre, axis=-1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(L.ln_tanh_centred(pre, g, be, jnp.tanh, -1)),
                               np.asarray(L.ln_tanh(x @ w + b, g, be)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(L.ln_tanh_centred(pre.T, g, be, jnp.tanh, 0)).T,
                               np.asarray(L.ln_tanh(x @ w + b, g, be)), rtol=1e-5, atol=1e-5)


def test_standardized_input_training_equals_a_fit_on_standardized_states_folded_to_raw_latents():
    """``standardize_input``: the saved model takes raw latents yet predicts exactly what the
    model fit on ``(s - mean) / std`` predicts from the standardised ones (means and log-stds of
    both nets), and its NLL on raw data is that model's; a raw fit is a different model."""
    train, val = _linear_system(600, seed=0), _linear_system(100, seed=1)
    scale = np.array([0.01, 0.2, 1.0, 5.0], np.float32)  # q-VAE-like tiny and beta-VAE-like wide dims
    for d in (train, val):
        d["s"], d["s_next"] = d["s"] * scale + 0.3, d["s_next"] * scale + 0.3
    base = dict(dyn_hidden=(8, 8), rew_hidden=(8,), epochs=5, batch_size=64)
    wm, hist = W.train_world_model(train, val, W.WorldModelConfig(**base, standardize_input=True), progress=False)
    mean, std = W.input_standardization(train["s"])
    np.testing.assert_allclose(mean, train["s"].mean(0), rtol=1e-5, atol=1e-6)
    std_data = {k: {**d, "s": (d["s"] - mean) / std} for k, d in (("train", train), ("val", val))}
    ref, ref_hist = W.train_world_model(std_data["train"], std_data["val"], W.WorldModelConfig(**base), progress=False)
    s, a = jnp.asarray(val["s"]), jnp.asarray(val["a"])
    s_std = jnp.asarray(std_data["val"]["s"])
    for got, want in ((wm.dynamics(s, a), ref.dynamics(s_std, a)), (wm.reward(s, a), ref.reward(s_std, a))):
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=2e-4, atol=2e-4)
    np.testing.assert_allclose(hist["val_dyn"], ref_hist["val_dyn"], rtol=1e-5)
    np.testing.assert_allclose(float(W.nll(wm, val)["dyn"].mean()), hist["val_dyn"][hist["best_epoch_dyn"]],
                               rtol=1e-3)
    raw, _ = W.train_world_model(train, val, W.WorldModelConfig(**base), progress=False)
    assert not np.allclose(np.asarray(raw.dynamics(s, a)[0]), np.asarray(wm.dynamics(s, a)[0]), atol=1e-3)


def test_fold_input_standardization_is_exact_for_an_ensemble_and_refuses_a_delta_head():
    cfg = W.WorldModelConfig(dyn_hidden=(6,), rew_hidden=(5, 4))
    mean, std = np.array([1.0, -2.0, 0.5], np.float32), np.array([0.1, 3.0, 1.0], np.float32)
    members = [W.init_world_model(3, 2, cfg, jax.random.PRNGKey(i)) for i in range(3)]
    stacked = members[0].replace(**{k: jax.tree.map(lambda *x: jnp.stack(x), *[getattr(m, k) for m in members])
                                    for k in ("dyn_params", "rew_params")})
    folded = W.fold_input_standardization(stacked, mean, std)
    rng = np.random.default_rng(0)
    s, a = jnp.asarray(rng.normal(size=(7, 3)) * std + mean, jnp.float32), jnp.asarray(rng.uniform(-1, 1, (7, 2)), jnp.float32)
    for i, m in enumerate(members):
        one = folded.replace(**{k: jax.tree.map(lambda x: x[i], getattr(folded, k)) for k in ("dyn_params", "rew_params")})
        np.testing.assert_allclose(np.asarray(one.dynamics(s, a)[0]), np.asarray(m.dynamics((s - mean) / std, a)[0]),
                                   rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(one.reward(s, a)[0]), np.asarray(m.reward((s - mean) / std, a)[0]),
                                   rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="standardize_input"):
        W.WorldModelConfig(predict_delta=True, standardize_input=True)


def test_standardize_input_config_is_validated_in_one_line_and_stays_out_of_old_hashes():
    from mqvae_jax.experiment import config as C
    from mqvae_jax.experiment import presets as PR

    base = PR.make_config("stretch-reach", "tiny")
    with pytest.raises(C.ConfigError) as e:
        C.validate(C.apply_overrides(base, ["world.standardize_input=true", "world.predict_delta=true"]))
    assert e.value.key == "world.standardize_input" and "\n" not in str(e.value)
    assert "standardize_input" not in C.stage_config(base, "train-world")["world"]
    assert "standardize_input" not in C.stage_config(base, "report")["all"]["world"]
    on = C.validate(C.apply_overrides(base, ["world.standardize_input=true"]))
    changed = {s for s in C.STAGES if C.stage_hash(on, s) != C.stage_hash(base, s)}
    assert changed == {"train-world", "report"}
    from mqvae_jax.experiment.stages import world_model_config
    assert world_model_config(on).standardize_input and not world_model_config(base).standardize_input


def test_beta_nll_is_the_nll_at_beta_0_and_gives_the_means_the_squared_error_gradient_at_beta_1():
    """``nll_beta``: at 0 the training loss is the NLL (same values); at 1 the gradient reaching
    each predicted mean is that of 0.5 (x - mean)^2, whatever the predicted std, so a large
    variance no longer discounts the mean's error (Seitzer et al. 2022)."""
    d = _linear_system(64, seed=2)
    cfg = W.WorldModelConfig(dyn_hidden=(8,), rew_hidden=(8,))
    wm = W.init_world_model(4, 2, cfg, jax.random.PRNGKey(3))
    args = tuple(jnp.asarray(d[k]) for k in ("s", "a", "s_next", "r"))
    for got, want in zip(W.beta_nll_terms(wm, *args, 0.0), W.nll_terms(wm, *args)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
    rng = np.random.default_rng(0)
    x, mean = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    for log_std in (-2.0, 0.0, 1.5):
        def loss(m, beta):
            return jnp.sum(W.beta_nll(jnp.asarray(x), m, jnp.full_like(m, log_std), beta))
        g1 = jax.grad(loss)(jnp.asarray(mean), 1.0)
        np.testing.assert_allclose(np.asarray(g1), mean - x, rtol=1e-5, atol=1e-6)
        g0 = jax.grad(loss)(jnp.asarray(mean), 0.0)
        np.testing.assert_allclose(np.asarray(g0), (mean - x) * np.exp(-2.0 * log_std), rtol=1e-5, atol=1e-6)
    # the same gradient through the model's own loss: beta = 1 ignores the predicted reward std
    def rew_loss(rew_p, beta):
        return jnp.mean(W.beta_nll_terms(wm.replace(rew_params=rew_p), *args, beta)[1])
    g_b1 = jax.grad(rew_loss)(wm.rew_params, 1.0)
    g_b0 = jax.grad(rew_loss)(wm.rew_params, 0.0)
    assert not np.allclose(np.asarray(jax.tree.leaves(g_b1)[0]), np.asarray(jax.tree.leaves(g_b0)[0]))
    with pytest.raises(ValueError, match="nll_beta"):
        W.WorldModelConfig(nll_beta=1.5)


def test_nll_beta_config_is_validated_in_one_line_and_stays_out_of_old_hashes():
    from mqvae_jax.experiment import config as C
    from mqvae_jax.experiment import presets as PR
    from mqvae_jax.experiment.stages import world_model_config

    base = PR.make_config("stretch-reach", "tiny")
    with pytest.raises(C.ConfigError) as e:
        C.validate(C.apply_overrides(base, ["world.nll_beta=2"]))
    assert e.value.key == "world.nll_beta" and "\n" not in str(e.value)
    assert "nll_beta" not in C.stage_config(base, "train-world")["world"]
    assert "nll_beta" not in C.stage_config(base, "report")["all"]["world"]
    on = C.validate(C.apply_overrides(base, ["world.nll_beta=0.5"]))
    assert {s for s in C.STAGES if C.stage_hash(on, s) != C.stage_hash(base, s)} == {"train-world", "report"}
    assert world_model_config(on).nll_beta == 0.5 and world_model_config(base).nll_beta == 0.0


def test_default_rollout_layout_follows_the_measured_rule_and_a_split_plan_takes_blocks():
    """docs/performance.md's rule: on the CPU the highway nets' folding |Z| = 50 model in kf
    blocks of 2500, the non-folding |Z| = 8 one generic on one device but kf blocks when the
    plan is split over devices (evaluate.plan_devices), the stretch-reach nets fk; one kf block
    on accelerators."""
    hw, sr = world_config("highway"), world_config("stretch-reach")
    wide50 = W.init_world_model(50, 2, hw, jax.random.PRNGKey(0))
    wide8 = W.init_world_model(8, 2, hw, jax.random.PRNGKey(0))
    narrow = W.init_world_model(30, 2, sr, jax.random.PRNGKey(0))
    assert W.default_rollout_layout(wide50, "cpu") == ("kf", 2500)
    assert W.default_rollout_layout(wide8, "cpu") == ("generic", 0)
    assert W.default_rollout_layout(wide8, "cpu", split=2) == ("kf", 2500)
    assert W.default_rollout_layout(narrow, "cpu", split=2) == ("fk", 0)
    assert W.default_rollout_layout(wide8, "gpu", split=2) == ("kf", 0)
