"""Properties of the core: Tsallis functions, log-densities, the modified q-VAE loss, t-Adam,
the networks, latent sparsity and the dataset artifact."""

import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mqvae_jax.experiment import presets
from mqvae_jax.core import data, distributions as D, latent, losses, networks, optim, tsallis as T

jax.config.update("jax_enable_x64", False)


# ---------------------------------------------------------------- tsallis
@pytest.mark.parametrize("q", [0.3, 0.9, 0.99, 1.5])
def test_log_q_matches_definition(q):
    x = np.array([0.01, 0.5, 1.0, 2.0, 10.0])
    expected = (x ** (1 - q) - 1) / (1 - q)
    np.testing.assert_allclose(T.log_q(jnp.asarray(x, jnp.float32), q), expected, rtol=1e-5)


def test_log_q_is_continuous_at_one_and_equals_log():
    log_x = jnp.array([-3000.0, -5.0, -0.1, 0.0, 0.7, 50.0])
    np.testing.assert_allclose(T.log_q_from_log(log_x, 1.0), log_x)
    lx = np.asarray(log_x[1:], np.float64)
    for q in (1 - 1e-7, 1 + 1e-7, 1 - 1e-5, 1 - 1e-3):
        # agrees with the float64 definition on both sides of the series/exact switch
        exact = np.expm1((1 - q) * lx) / (1 - q)
        np.testing.assert_allclose(T.log_q_from_log(log_x[1:], q), exact, rtol=1e-5, atol=1e-6)


def test_log_q_from_log_is_finite_for_image_scale_log_likelihoods():
    # |log p| of a 12,288-pixel image is in the thousands: p itself underflows to 0.
    log_x = jnp.array([-20000.0, -5000.0, 3000.0])
    for q in (0.95, 0.99, 0.999):
        out = T.log_q_from_log(log_x, q)
        assert np.all(np.isfinite(out[:2]))
        # finite lower bound -1/(1-q) for q < 1 (Eq. (6))
        np.testing.assert_allclose(out[0], -1.0 / (1.0 - q), rtol=1e-4)
        g = jax.grad(lambda v: T.log_q_from_log(v, q).sum())(log_x[:2])
        assert np.all(np.isfinite(g))
    # positive log-likelihoods grow as exp((1-q) log x)/(1-q): finite at q=0.999, 3000
    assert np.isfinite(T.log_q_from_log(jnp.float32(3000.0), 0.999))


def test_exp_q_inverts_log_q():
    y = jnp.array([0.2, 1.0, 3.0])
    for q in (0.5, 0.99, 1.0, 1.3):
        np.testing.assert_allclose(T.exp_q(T.log_q(y, q), q), y, rtol=1e-5)


def test_pseudo_additivity_and_reciprocal():
    x1, x2, q = 0.3, 2.5, 0.7
    lhs = T.log_q(jnp.float32(x1 * x2), q)
    rhs = T.pseudo_add(T.log_q(jnp.float32(x1), q), T.log_q(jnp.float32(x2), q), q)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-5)
    # ln_q(x1 x2) = x2^(1-q) ln_q(x1) + ln_q(x2)
    np.testing.assert_allclose(lhs, x2 ** (1 - q) * T.log_q(x1, q) + T.log_q(x2, q), rtol=1e-5)
    # ln_q(1/x) = -x^(q-1) ln_q(x)  (Eq. (10))
    np.testing.assert_allclose(T.log_q(1 / x2, q), -(x2 ** (q - 1)) * T.log_q(x2, q), rtol=1e-5)


def test_log_q_decreases_in_q():
    x = jnp.array([0.1, 0.5, 2.0, 7.0])
    assert np.all(np.asarray(T.log_q(x, 0.5)) > np.asarray(T.log_q(x, 0.9)))
    np.testing.assert_allclose(T.log_q(jnp.float32(1.0), 0.5), 0.0, atol=1e-7)


def test_tsallis_divergence_decomposition_and_closed_form():
    key = jax.random.PRNGKey(0)
    m1, s1, m2, s2 = jnp.array([0.3, -0.2]), jnp.array([0.8, 1.2]), jnp.zeros(2), jnp.ones(2)
    x = m1 + s1 * jax.random.normal(key, (400000, 2))
    lp1 = D.gaussian_log_prob(x, m1, jnp.log(s1))
    lp2 = D.gaussian_log_prob(x, m2, jnp.log(s2))
    q = 0.8
    mc = T.tsallis_divergence_mc(lp1, lp2, q)
    dec = T.tsallis_divergence_decomposed_mc(lp1, lp2, q)
    np.testing.assert_allclose(mc, dec, rtol=1e-3, atol=1e-4)  # identical per sample
    closed = T.tsallis_divergence_gaussian(m1, s1, m2, s2, q)
    np.testing.assert_allclose(jnp.mean(mc), closed, rtol=2e-2)
    # q = 1: the KL divergence
    kl = jnp.sum(jnp.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5)
    np.testing.assert_allclose(T.tsallis_divergence_gaussian(m1, s1, m2, s2, 1.0), kl, rtol=1e-6)
    np.testing.assert_allclose(jnp.mean(T.tsallis_divergence_mc(lp1, lp2, 1.0)), kl, rtol=2e-2)


# ---------------------------------------------------------------- distributions
def _cb_log_prob_reference(x, lam):
    # float64 reference with the exact normaliser, lam != 0.5
    C = 2 * np.arctanh(1 - 2 * lam) / (1 - 2 * lam)
    return x * np.log(lam) + (1 - x) * np.log1p(-lam) + np.log(C)


def test_continuous_bernoulli_matches_reference_and_normalises():
    lam = np.array([0.01, 0.2, 0.45, 0.7, 0.99])
    x = np.array([0.0, 0.3, 0.9, 1.0, 0.5])
    logits = np.log(lam) - np.log1p(-lam)
    got = D.continuous_bernoulli_log_prob(jnp.asarray(x, jnp.float32), jnp.asarray(logits, jnp.float32), event_ndim=0)
    np.testing.assert_allclose(got, _cb_log_prob_reference(x, lam), rtol=1e-4, atol=1e-5)
    # the density integrates to one, also inside the Taylor window around lambda = 0.5
    grid = (np.arange(20000) + 0.5) / 20000
    for l in (-30.0, -2.0, -1e-3, 0.0, 2e-3, 4.0, 60.0):
        dens = np.exp(D.continuous_bernoulli_log_prob(jnp.asarray(grid, jnp.float32), jnp.full(grid.shape, l, jnp.float32), event_ndim=0))
        np.testing.assert_allclose(np.mean(dens), 1.0, rtol=2e-3)


def test_continuous_bernoulli_log_norm_is_continuous_at_taylor_window():
    lam_edge = 0.501
    l_edge = math.log(lam_edge / (1 - lam_edge))
    inside = D.continuous_bernoulli_log_norm(jnp.float32(l_edge * 0.999))
    outside = D.continuous_bernoulli_log_norm(jnp.float32(l_edge * 1.001))
    np.testing.assert_allclose(inside, outside, atol=1e-5)
    np.testing.assert_allclose(D.continuous_bernoulli_log_norm(jnp.float32(0.0)), math.log(2.0), atol=1e-7)


def test_continuous_bernoulli_gradients_finite_everywhere():
    logits = jnp.array([-200.0, -30.0, -1e-4, 0.0, 1e-4, 0.004, 30.0, 200.0])
    for xv in (0.0, 0.5, 1.0):
        x = jnp.full(logits.shape, xv)
        g = jax.grad(lambda l: D.continuous_bernoulli_log_prob(x, l, event_ndim=1))(logits)
        v = D.continuous_bernoulli_log_prob(x, logits, event_ndim=0)
        assert np.all(np.isfinite(g)) and np.all(np.isfinite(v)), (xv, g, v)


def test_continuous_bernoulli_mean_matches_numeric_integral():
    grid = (np.arange(20000) + 0.5) / 20000
    for l in (-5.0, -0.001, 0.0, 0.5, 3.0):
        dens = np.exp(D.continuous_bernoulli_log_prob(jnp.asarray(grid, jnp.float32), jnp.full(grid.shape, l, jnp.float32), event_ndim=0))
        np.testing.assert_allclose(D.continuous_bernoulli_mean(jnp.float32(l)), np.mean(grid * dens), atol=1e-3)


def test_gaussian_log_prob_sums_event_dims():
    x = jnp.array([[0.5, -1.0, 2.0]])
    m = jnp.array([[0.0, -0.5, 1.0]])
    ls = jnp.log(jnp.array([[1.0, 2.0, 0.5]]))
    ref = sum(
        -0.5 * ((xi - mi) / si) ** 2 - math.log(si) - 0.5 * math.log(2 * math.pi)
        for xi, mi, si in zip([0.5, -1.0, 2.0], [0.0, -0.5, 1.0], [1.0, 2.0, 0.5])
    )
    out = D.gaussian_log_prob(x, m, ls)
    assert out.shape == (1,)
    np.testing.assert_allclose(out[0], ref, rtol=1e-6)
    np.testing.assert_allclose(D.standard_normal_log_prob(x), D.gaussian_log_prob(x, 0 * x, 0 * x))


# ---------------------------------------------------------------- config + loss
def test_presets_satisfy_sparsity_condition_on_the_boundary():
    for task, methods in presets.qvae_presets().items():
        for name, cfg in methods.items():
            assert cfg.class_names == ("vec", "img"), (task, name)
    hw = presets.qvae_preset("highway", "qvae")
    assert math.isclose(hw.min_beta(), 10.0, rel_tol=1e-9)
    st = presets.qvae_preset("stretch-reach", "qvae")
    assert math.isclose(st.min_beta(), 50.0, rel_tol=1e-9)


def test_sparsity_condition_violation_names_rule_and_min_beta():
    bad = losses.QVAEConfig(q=0.99, q_c=(0.99, 0.999), zeta=(10.0, 1.0), beta=5.0, gamma=3.0)
    with pytest.raises(losses.SparsityConditionError, match=r"beta = 5 < \(1-q\)/\(1-q_1\) zeta_1 = 10.*smallest beta.*10"):
        bad.validate()
    # breaking the per-class chain (zeta_2 too large)
    bad2 = losses.QVAEConfig(q=0.99, q_c=(0.99, 0.999), zeta=(10.0, 5.0), beta=100.0, gamma=3.0)
    with pytest.raises(losses.SparsityConditionError, match=r"zeta_1 = 10 < \(1-q\)/\(1-q_2\) zeta_2 = 50"):
        bad2.validate()
    assert isinstance(losses.SparsityConditionError("beta", "x"), losses.QVAEConfigError)
    assert isinstance(losses.QVAEConfigError("beta", "x"), ValueError)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        bad.replace(allow_unsafe=True).validate()
        assert any(issubclass(x.category, losses.UnsafeConfigWarning) for x in w)


@pytest.mark.parametrize(
    "kwargs, match, sparsity",
    [
        (dict(q=0.0, q_c=(0.5, 0.6), zeta=(1, 1), beta=1, gamma=1), r"q: must satisfy 0 < q <= 1", True),
        (dict(q=0.9, q_c=(0.8, 0.95), zeta=(1, 1), beta=1, gamma=1), r"q=0.9 > q_1=0.8", True),
        (dict(q=0.9, q_c=(0.95, 0.93), zeta=(1, 1), beta=1, gamma=1), r"q_1=0.95 > q_2=0.93", True),
        (dict(q=0.9, q_c=(0.95, 1.2), zeta=(1, 1), beta=1, gamma=1), r"q_2=1.2", True),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(1, 0), beta=1, gamma=1), r"zeta_2 must be finite and > 0", False),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(1, 1), beta=-1, gamma=1), r"beta: must be > 0", False),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(1,), beta=1, gamma=1), r"zeta: needs one entry per observation class", False),
        (dict(q=0.95, q_c=(0.95,), zeta=(50, 1), beta=50, gamma=3), r"q_c: needs one entry per observation class \(2: vec, img\), got 1", False),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(1, 1), beta=1, gamma=1, temperature="on"), r"temperature: must be '' .* or 'auto'", False),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(1, 1), beta=1, gamma=1, s_target=0.0), r"s_target: must be finite and > 0", False),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(1, 1), beta=1, gamma=1, temperature_epochs=0), r"temperature_epochs: must be an integer >= 1", False),
        (dict(q=1.0, q_c=(1.0, 1.0), zeta=(50, 1), beta=10, gamma=1, temperature="auto"), r"beta: temperature='auto' .*beta=10 < zeta_1=50", True),
    ],
)
def test_config_validation_rules_name_the_field_and_the_real_cause(kwargs, match, sparsity):
    """Index order and the condition are SparsityConditionErrors; lengths, ranges, names and the
    temperature fields are plain QVAEConfigErrors (the base class of both)."""
    with pytest.raises(losses.QVAEConfigError, match=match) as err:
        losses.QVAEConfig(**kwargs).validate()
    assert isinstance(err.value, losses.SparsityConditionError) == sparsity, type(err.value)
    assert str(err.value).startswith(err.value.field + ": ")  # the field to change comes first, as an attribute


def test_sparsity_condition_error_names_the_field_to_change():
    base = dict(q=0.95, q_c=(0.95, 0.999), gamma=3.0)
    with pytest.raises(losses.SparsityConditionError) as err:
        losses.QVAEConfig(**base, zeta=(50.0, 1.0), beta=10.0).validate()  # beta below its bound
    assert err.value.field == "beta"
    with pytest.raises(losses.SparsityConditionError) as err:
        losses.QVAEConfig(**base, zeta=(50.0, 100.0), beta=50.0).validate()  # the per-class chain breaks
    assert err.value.field == "zeta"


def test_mqvae_loss_equals_beta_vae_objective_at_q_one():
    rng = np.random.default_rng(0)
    log_px = {"vec": jnp.asarray(rng.normal(-3, 2, 8), jnp.float32),
              "img": jnp.asarray(rng.normal(-4000, 300, 8), jnp.float32)}
    log_pz = jnp.asarray(rng.normal(-40, 5, 8), jnp.float32)
    log_pz_x = jnp.asarray(rng.normal(-10, 5, 8), jnp.float32)
    for m in ("vae", "beta_vae"):
        cfg = presets.qvae_preset("highway", m)
        got = losses.mqvae_loss(log_px, log_pz, log_pz_x, cfg)
        ref = losses.beta_vae_loss(log_px, log_pz, log_pz_x, cfg)
        np.testing.assert_allclose(got, ref, rtol=1e-6)
        np.testing.assert_allclose(losses.mqvae_terms(log_px, log_pz, log_pz_x, cfg)["S"], 0.0)  # S = 0 at q = 1


def test_mqvae_loss_hand_computed_case():
    # C = 2, q = 0.5, q_1 = 0.6, q_2 = 0.8, zeta = (2, 1), beta = 3, gamma = 0.5
    cfg = losses.QVAEConfig(q=0.5, q_c=(0.6, 0.8), zeta=(2.0, 1.0), beta=3.0, gamma=0.5).validate()
    p1, p2, pz, pzx = 0.4, 1.7, 0.2, 0.9
    lnq = lambda x, q: (x ** (1 - q) - 1) / (1 - q)
    expected = -(
        pz ** 0.5 * (2.0 * lnq(p1, 0.6) + 1.0 * p1 ** 0.4 * lnq(p2, 0.8))
        + 3.0 * lnq(pz, 0.5)
        - 0.5 * lnq(pzx, 0.5)
    )
    got = losses.mqvae_loss(
        {"img": jnp.log(jnp.float32(p2))[None], "vec": jnp.log(jnp.float32(p1))[None]},  # by name, any order
        jnp.log(jnp.float32(pz))[None], jnp.log(jnp.float32(pzx))[None], cfg,
    )
    np.testing.assert_allclose(got[0], expected, rtol=1e-5)


def test_mqvae_loss_finite_with_image_scale_likelihood():
    cfg = presets.qvae_preset("highway", "qvae")
    log_px = {"vec": jnp.array([2.0, -50.0]), "img": jnp.array([-12000.0, 9000.0])}
    args = (jnp.array([-80.0, -30.0]), jnp.array([20.0, -5.0]))
    out = losses.mqvae_loss(log_px, *args, cfg)
    assert np.all(np.isfinite(out))
    g = jax.grad(lambda lp: losses.mqvae_loss({"vec": log_px["vec"], "img": lp}, *args, cfg).sum())(log_px["img"])
    assert np.all(np.isfinite(g))


def test_bracket_nonnegative_under_sparsity_condition():
    # Eq. (24): zeta_1 ln_{q_1} p + beta/(1-q) >= 0 for any p when beta >= (1-q)/(1-q_1) zeta_1
    cfg = presets.qvae_preset("stretch-reach", "qvae")
    log_p = jnp.linspace(-1e5, 10.0, 1001)
    bracket = cfg.zeta[0] * T.log_q_from_log(log_p, cfg.q_c[0]) + cfg.beta / (1 - cfg.q)
    assert float(bracket.min()) >= -1e-3


# ---------------------------------------------------------------- t-Adam
def _quadratic_params():
    return {"w": jnp.array([[1.0, -2.0], [0.5, 3.0]]), "b": jnp.array([0.1, -0.3])}


def _run_opt(opt, grads_seq):
    params = _quadratic_params()
    state = opt.init(params)
    upd = jax.jit(opt.update)
    for g in grads_seq:
        u, state = upd(g, state, params)
        params = optax.apply_updates(params, u)
    return params


def _grad_seq(n=30, outlier_at=None):
    rng = np.random.default_rng(1)
    seq = []
    for i in range(n):
        g = {"w": jnp.asarray(rng.normal(0.5, 0.1, (2, 2)), jnp.float32), "b": jnp.asarray(rng.normal(-0.2, 0.1, 2), jnp.float32)}
        if i == outlier_at:
            g = jax.tree.map(lambda x: x * 1000.0, g)
        seq.append(g)
    return seq


def test_tadam_with_infinite_dof_is_exactly_adam():
    seq = _grad_seq()
    a = _run_opt(optax.adam(1e-2), seq)
    t = _run_opt(optim.tadam(1e-2, k_dof=math.inf), seq)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(t)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_tadam_outlier_moves_parameters_less_than_adam():
    clean, spiked = _grad_seq(outlier_at=None), _grad_seq(outlier_at=20)
    for name, make in (("adam", lambda: optax.adam(1e-2)), ("tadam", lambda: optim.tadam(1e-2, k_dof=1.0))):
        pc = _run_opt(make(), clean[:21])
        ps = _run_opt(make(), spiked[:21])
        dev = sum(float(jnp.sum(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(pc), jax.tree.leaves(ps)))
        if name == "adam":
            adam_dev = dev
        else:
            tadam_dev = dev
    assert tadam_dev < 0.5 * adam_dev, (tadam_dev, adam_dev)


def test_tadam_weight_recursion_matches_reference_step():
    # One leaf, hand-computed first two steps of the reference t-momentum recursion.
    b1, b2, eps, k = 0.9, 0.999, 1e-8, 1.0
    g1, g2 = np.array([1.0, 2.0]), np.array([-3.0, 0.5])
    opt = optim.scale_by_tadam(b1, b2, eps, k)
    st = opt.init({"p": jnp.zeros(2)})
    _, st = opt.update({"p": jnp.asarray(g1, jnp.float32)}, st)
    u2, st = opt.update({"p": jnp.asarray(g2, jnp.float32)}, st)
    d, nu = 2, 2.0
    W, m, v = b1 / (1 - b1), np.zeros(2), np.zeros(2)
    for g in (g1, g2):
        Dd = np.sum((g - m) ** 2 / (v + eps))
        w = (d + nu) / (nu + Dd)
        bw = W / (W + w)
        m = bw * m + (1 - bw) * g
        W = b1 * (W + w)
        v = b2 * v + (1 - b2) * g**2
    mhat, vhat = m / (1 - b1**2), v / (1 - b2**2)
    np.testing.assert_allclose(u2["p"], mhat / (np.sqrt(vhat) + eps), rtol=1e-5)
    np.testing.assert_allclose(st.weight_sum["p"], W, rtol=1e-6)


# ---------------------------------------------------------------- networks
def test_vae_shapes_follow_table_net_vae():
    m = networks.VAE(latent_dim=50, vec_dim=2)
    k = jax.random.PRNGKey(0)
    # Shapes only: eval_shape traces the module without compiling it (an eager init compiles every
    # conv op one by one, ~25 s on a 2-core CPU).
    params = jax.eval_shape(m.init, k, jnp.zeros((2, 64, 64, 3)), jnp.zeros((2, 2)), k)
    out = jax.eval_shape(m.apply, params, jnp.zeros((2, 64, 64, 3)), jnp.zeros((2, 2)), k)
    assert out["img_logits"].shape == (2, 64, 64, 3)
    assert out["vec_mean"].shape == (2, 2) and out["z"].shape == (2, 50)
    enc = params["params"]["encoder"]
    convs = sorted(k for k in enc if k.startswith("Conv"))
    assert [enc[c]["kernel"].shape for c in convs] == [(4, 4, 3, 8), (3, 3, 8, 16), (3, 3, 16, 32), (3, 3, 32, 64), (3, 3, 64, 128)]
    dec = params["params"]["decoder"]
    deconvs = sorted(k for k in dec if k.startswith("ConvTranspose"))
    assert [dec[c]["kernel"].shape[:2] for c in deconvs] == [(3, 3)] * 4 + [(4, 4)]
    assert [dec[c]["kernel"].shape[-1] for c in deconvs] == [64, 32, 16, 8, 3]
    mlp = networks.GaussianMLP(hidden=(50, 50), out_dim=8)
    p = mlp.init(k, jnp.zeros((1, 10)))
    mean, log_std = mlp.apply(p, jnp.zeros((3, 10)))
    assert mean.shape == (3, 8) and log_std.shape == (3, 8)


# ---------------------------------------------------------------- latent
def test_hoyer_sparsity_extremes_and_value():
    one_hot = jnp.eye(5)
    assert float(latent.hoyer_sparsity(one_hot)) == pytest.approx(1.0, abs=1e-6)
    equal = jnp.array([[1.0, -1.0, 1.0, 1.0, -1.0], [2.0] * 5])
    assert float(latent.hoyer_sparsity(equal)) == pytest.approx(0.0, abs=1e-6)
    z = jnp.array([[3.0, 4.0, 0.0, 0.0]])  # ratio = 7/5, n = 4
    assert float(latent.hoyer_sparsity(z)) == pytest.approx((2 - 1.4) / (2 - 1), rel=1e-6)


def test_active_mask_uses_std_threshold():
    rng = np.random.default_rng(0)
    z = np.zeros((500, 6), np.float32)
    z[:, 0] = rng.normal(0, 1.0, 500)
    z[:, 3] = rng.normal(0, 0.3, 500)
    z[:, 5] = rng.normal(0, 0.05, 500)
    std = latent.dimension_std(jnp.asarray(z))
    np.testing.assert_allclose(std, np.std(z, axis=0, ddof=1), rtol=1e-5)
    mask = np.asarray(latent.active_mask(jnp.asarray(z)))
    assert mask.tolist() == [True, False, False, True, False, False]
    assert latent.apply_mask(jnp.asarray(z), mask).shape == (500, 2)
    assert np.asarray(latent.importance_order(jnp.asarray(z)))[:2].tolist() == [0, 3]


# ---------------------------------------------------------------- dataset artifact
def test_dataset_roundtrip_and_refusals(tmp_path):
    split = data.synthetic_dataset(40, vec_dim=4, seed=0)
    data.save_dataset(tmp_path / "ds", {"train": split, "val": split, "test": split}, {"task": "synthetic", "seed": 0})
    loaded, meta = data.load_dataset(tmp_path / "ds")
    assert meta["sizes"]["train"] == 40
    np.testing.assert_array_equal(loaded["train"]["img"], split["img"])
    bad = dict(split, vec=split["vec"].copy())
    bad["vec"][3, 1] = np.nan
    with pytest.raises(data.DatasetError, match=r"vec: 1 NaN/inf values \(first at tuple 3\)"):
        data.save_split(tmp_path / "bad.npz", bad)
    assert not (tmp_path / "bad.npz").exists()
    with pytest.raises(data.DatasetError, match=r"img: dtype must be uint8"):
        data.validate_split(dict(split, img=split["img"].astype(np.float32)))
    with pytest.raises(data.DatasetError, match=r"action: values must lie in \[-1, 1\]"):
        data.validate_split(dict(split, action=split["action"] * 5))
    (tmp_path / "corrupt.npz").write_bytes(b"not a zip file")
    with pytest.raises(data.DatasetError, match="not a readable .npz"):
        data.load_split(tmp_path / "corrupt.npz")
    np.savez(tmp_path / "missing.npz", img=split["img"])
    with pytest.raises(data.DatasetError, match="missing arrays"):
        data.load_split(tmp_path / "missing.npz")


def test_vae_objective_short_training_reduces_loss():
    split = data.synthetic_dataset(64, vec_dim=2, seed=0)
    model = networks.VAE(latent_dim=8, vec_dim=2)
    cfg = presets.qvae_preset("highway", "qvae")
    k = jax.random.PRNGKey(0)
    params = model.init(k, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 2)), k)
    opt = optim.tadam(3e-3)
    st = opt.init(params)
    f = functools.partial(losses.vae_objective, model=model, config=cfg)
    batch = {"img": jnp.asarray(split["img"]), "vec": jnp.asarray(split["vec"])}

    @jax.jit
    def step(params, st, key):
        (l, _), g = jax.value_and_grad(f, has_aux=True)(params, batch, key)
        u, st = opt.update(g, st, params)
        return optax.apply_updates(params, u), st, l

    first = None
    for i in range(40):
        params, st, l = step(params, st, jax.random.fold_in(k, i))
        first = float(l) if first is None else first
        assert np.isfinite(float(l))
    assert float(l) < first - 0.1 * abs(first)


def test_standardised_vector_vae_is_the_plain_vae_on_standardised_data():
    """encode / decode / the vector likelihood of a VAE with vec_loc/vec_scale equal those of the
    same parameters on (vec - loc) / scale, mapped back to the observation's units."""
    loc, scale = (0.9, 0.25, 0.0, 0.01), (0.05, 0.1, 0.002, 0.004)
    plain = networks.VAE(latent_dim=3, vec_dim=4)
    std = networks.VAE(latent_dim=3, vec_dim=4, vec_loc=loc, vec_scale=scale)
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.uniform(size=(2, 64, 64, 3)), jnp.float32)
    vec = jnp.asarray(np.asarray(loc) + np.asarray(scale) * rng.normal(size=(2, 4)), jnp.float32)
    key = jax.random.PRNGKey(1)
    params = plain.init(key, img, vec, key)
    v_std = (vec - jnp.asarray(loc)) / jnp.asarray(scale)
    np.testing.assert_allclose(std.apply(params, img, vec, method=std.encode)[0],
                               plain.apply(params, img, v_std, method=plain.encode)[0], rtol=1e-5, atol=1e-6)
    z = jnp.asarray(rng.normal(size=(2, 3)), jnp.float32)
    d_plain, d_std = plain.apply(params, z, method=plain.decode), std.apply(params, z, method=std.decode)
    np.testing.assert_allclose(d_std["vec_mean"], d_plain["vec_mean"] * jnp.asarray(scale) + jnp.asarray(loc),
                               rtol=1e-5, atol=1e-7)
    cfg = presets.qvae_preset("stretch-reach", "qvae")
    _, ll_std, _, _ = losses.vae_log_densities(params, img, vec, key, model=std, config=cfg)
    _, ll_plain, _, _ = losses.vae_log_densities(params, img, v_std, key, model=plain, config=cfg)
    np.testing.assert_allclose(ll_std["vec"], ll_plain["vec"], rtol=1e-4)
    np.testing.assert_allclose(ll_std["img"], ll_plain["img"], rtol=1e-5)
