"""The decoder likelihoods (mqvae_jax.core.likelihoods): each log-density against scipy.stats or a
closed form, the decoded means, the learned log-sigma's gradient, the config's refusal of an
unknown name, and a model trained with non-default likelihoods saved and loaded back with them."""

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from mqvae_jax import vae
from mqvae_jax.core import data, likelihoods as L, losses, networks
from mqvae_jax.core.distributions import continuous_bernoulli_log_norm
from mqvae_jax.experiment.presets import qvae_preset
from mqvae_jax.vae.checkpoints import run_fingerprint
from mqvae_jax.vae.engine import init_params
from mqvae_jax.vae.io import model_from_entry

RNG = np.random.default_rng(0)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_gaussian_image_likelihoods_are_scipy_normal_logpdf_at_the_sigmoid_mean_summed_over_pixels():
    x = RNG.uniform(size=(2, 4, 5, 3))
    logits = RNG.normal(size=(2, 4, 5, 3))
    log_std = np.log([0.05, 0.1, 0.3]).reshape(1, 1, 1, 3) + RNG.normal(0, 0.1, (2, 1, 1, 3))
    out = {"img_logits": jnp.asarray(logits, jnp.float32), "img_log_std": jnp.asarray(log_std, jnp.float32)}
    ref = stats.norm.logpdf(x, _sigmoid(logits), np.exp(log_std)).sum(axis=(1, 2, 3))
    for name in ("gaussian", "gaussian_learned"):  # the same density; they differ in where sigma comes from
        lik = L.get_likelihood("img", name)
        np.testing.assert_allclose(lik.log_prob(jnp.asarray(x, jnp.float32), out), ref, rtol=1e-5)
        np.testing.assert_allclose(lik.mean(out), _sigmoid(logits), rtol=1e-6)


def test_vector_likelihoods_are_scipy_normal_logpdf_summed_over_components():
    x, mean = RNG.normal(size=(3, 4)), RNG.normal(size=(3, 4))
    log_std = RNG.normal(-1.0, 0.5, (3, 4))
    out = {"vec_mean": jnp.asarray(mean, jnp.float32), "vec_log_std": jnp.asarray(log_std, jnp.float32)}
    ref = stats.norm.logpdf(x, mean, np.exp(log_std)).sum(axis=1)
    for name in L.likelihood_names("vec"):
        lik = L.get_likelihood("vec", name)
        np.testing.assert_allclose(lik.log_prob(jnp.asarray(x, jnp.float32), out), ref, rtol=1e-5)
        np.testing.assert_array_equal(lik.mean(out), out["vec_mean"])


@pytest.mark.parametrize("lam", [0.01, 0.2, 0.4995, 0.5, 0.7, 0.99])
def test_continuous_bernoulli_normaliser_has_its_closed_form_and_the_density_integrates_to_one(lam):
    # C(lambda) = 2 artanh(1 - 2 lambda) / (1 - 2 lambda), and 2 at lambda = 0.5
    closed = 2.0 if lam == 0.5 else 2.0 * np.arctanh(1 - 2 * lam) / (1 - 2 * lam)
    logit = np.log(lam / (1 - lam))
    lik = L.get_likelihood("img", "continuous_bernoulli")
    np.testing.assert_allclose(np.exp(float(continuous_bernoulli_log_norm(jnp.float32(logit)))), closed, rtol=1e-5)

    def density(x):
        out = {"img_logits": jnp.full((1, 1, 1, 1), logit, jnp.float32)}
        return float(np.exp(lik.log_prob(jnp.full((1, 1, 1, 1), x, jnp.float32), out)[0]))

    total, _ = integrate.quad(density, 0.0, 1.0, epsabs=1e-6, epsrel=1e-6)  # the density is float32
    np.testing.assert_allclose(total, 1.0, rtol=1e-4)
    # decoded mean: lambda/(2 lambda - 1) + 1/(2 artanh(1 - 2 lambda)), 0.5 at lambda = 0.5 -- not lambda itself
    mean = 0.5 if lam == 0.5 else lam / (2 * lam - 1) + 1 / (2 * np.arctanh(1 - 2 * lam))
    got = float(lik.mean({"img_logits": jnp.float32(logit)}))
    np.testing.assert_allclose(got, mean, atol=2e-5)
    if abs(lam - 0.5) > 0.1:
        assert abs(got - lam) > 0.01  # the CB mean is not the sigmoid of its logits


def test_unknown_likelihood_names_are_refused_in_one_line_naming_the_field_and_the_choices():
    with pytest.raises(losses.QVAEConfigError) as e:
        qvae_preset("highway", "qvae").replace(image_likelihood="bernoulli").validate()
    assert e.value.field == "image_likelihood" and not isinstance(e.value, losses.SparsityConditionError)
    assert str(e.value) == ("image_likelihood: unknown likelihood 'bernoulli' for the 'img' class; valid: "
                            "continuous_bernoulli, gaussian, gaussian_learned")
    with pytest.raises(losses.QVAEConfigError, match=r"^vector_likelihood: unknown likelihood 'laplace' .* valid: "
                                                     r"gaussian_predicted, gaussian, gaussian_learned$"):
        qvae_preset("highway", "qvae").replace(vector_likelihood="laplace").validate()
    with pytest.raises(losses.QVAEConfigError, match=r"^image_sigma: must be finite and > 0, got 0.0$"):
        qvae_preset("highway", "qvae").replace(image_likelihood="gaussian", image_sigma=0.0).validate()
    with pytest.raises(ValueError, match=r"^image_likelihood: unknown likelihood 'cb'"):  # the network refuses too
        jax.eval_shape(networks.Decoder(image_likelihood="cb").init, jax.random.key(0), jnp.zeros((1, 2)))


def test_a_model_built_otherwise_than_its_config_is_refused():
    model = networks.VAE(latent_dim=2, vec_dim=2, image_likelihood="gaussian")
    cfg = qvae_preset("highway", "qvae")
    with pytest.raises(ValueError, match=r"model: its likelihoods differ from the config's \(image_likelihood: "
                                         r"config 'continuous_bernoulli', model 'gaussian'\)"):
        losses.vae_log_densities({}, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 2)), jax.random.key(0), model=model,
                                 config=cfg)


def test_learned_log_sigmas_start_at_log_sigma_and_get_the_closed_form_gradient():
    """d loss / d offset_c = -zeta_img mean_b sum_hw ((x - mu)^2 / sigma_c^2 - 1) sigmoid(u - floor) for the
    image (soft floor) and -zeta_vec mean_b ((v - m)^2 / sigma^2 - 1) for the vector (no floor), at q = 1."""
    cfg = qvae_preset("highway", "beta_vae").replace(image_likelihood="gaussian_learned", image_sigma=0.1,
                                                     vector_likelihood="gaussian_learned", vector_sigma=0.5)
    model = networks.VAE(latent_dim=2, vec_dim=2, conv_impl="matmul", **cfg.model_likelihoods())
    params = init_params(model, jax.random.key(0), (64, 64, 3), 2)
    dec = params["params"]["decoder"]
    assert dec["img_log_sigma"]["bias"].shape == (3,) and dec["vec_log_sigma"]["bias"].shape == (2,)
    split = data.synthetic_dataset(4, seed=0)
    batch = {"img": jnp.asarray(split["img"]), "vec": jnp.asarray(split["vec"])}
    key = jax.random.key(1)
    f = functools.partial(losses.vae_objective, model=model, config=cfg)
    out, grads = jax.jit(lambda p: (model.apply(p, networks.image_to_unit(batch["img"]), batch["vec"], key),
                                    jax.grad(lambda q: f(q, batch, key)[0])(p)))(params)
    np.testing.assert_allclose(out["img_log_std"][0, 0, 0], np.log(0.1), rtol=1e-6)
    np.testing.assert_allclose(out["vec_log_std"], np.log(0.5), rtol=1e-6)
    x = np.asarray(batch["img"], np.float64) / 255.0
    mu = _sigmoid(np.asarray(out["img_logits"], np.float64))
    u = L.soft_floor_inverse(np.log(0.1), L.IMAGE_LOG_SIGMA_FLOOR)
    ref_img = -cfg.zeta[1] * np.mean(np.sum((x - mu) ** 2 / 0.01 - 1.0, axis=(1, 2)), axis=0) \
        * _sigmoid(u - L.IMAGE_LOG_SIGMA_FLOOR)
    g = grads["params"]["decoder"]
    np.testing.assert_allclose(g["img_log_sigma"]["bias"], ref_img, rtol=1e-3)
    v, m = np.asarray(batch["vec"], np.float64), np.asarray(out["vec_mean"], np.float64)
    ref_vec = -cfg.zeta[0] * np.mean((v - m) ** 2 / 0.25 - 1.0, axis=0)
    np.testing.assert_allclose(g["vec_log_sigma"]["bias"], ref_vec, rtol=1e-3)


def test_the_image_log_sigma_soft_floor_sits_at_the_8_bit_quantisation_noise():
    np.testing.assert_allclose(np.exp(L.IMAGE_LOG_SIGMA_FLOOR), np.sqrt(1.0 / 12.0) / 255.0)
    low = L.learned_log_sigma(jnp.float32(-100.0), 0.1, L.IMAGE_LOG_SIGMA_FLOOR)
    assert L.IMAGE_LOG_SIGMA_FLOOR < float(low) < L.IMAGE_LOG_SIGMA_FLOOR + 1e-6
    assert float(jax.grad(lambda o: L.learned_log_sigma(o, 0.1, L.IMAGE_LOG_SIGMA_FLOOR))(jnp.float32(0.0))) > 0.9


def test_a_model_trained_with_other_likelihoods_is_saved_with_them_and_loads_back(tmp_path):
    """A short train_vae run with a learned image sigma and a fixed vector sigma: the learned sigma
    moves toward the reconstruction error (from 0.1 up), model.json and config.json record the
    likelihoods, and load_vae rebuilds the same model."""
    ds = tmp_path / "ds"
    data.save_dataset(ds, {"train": data.synthetic_dataset(16, seed=0), "val": data.synthetic_dataset(4, seed=1),
                           "test": data.synthetic_dataset(4, seed=2)}, {"task": "synthetic"})
    qc = qvae_preset("highway", "beta_vae").replace(image_likelihood="gaussian_learned", vector_likelihood="gaussian",
                                                    vector_sigma=0.5)
    # Adam (k_dof = inf): t-Adam gives the first steps of a fresh state almost no weight
    tc = vae.TrainConfig(epochs=2, batch_size=8, num_seeds=1, latent_dim=2, learning_rate=1e-2, k_dof=math.inf,
                         checkpoint_every=2, eval_batch_size=4)
    vae.train_vae(ds, tmp_path / "run", qc, tc, progress=False)
    model, params = vae.load_vae(tmp_path / "run")
    assert model.likelihood_fields() == qc.model_likelihoods()
    meta = json.loads((tmp_path / "run" / "median" / "model.json").read_text())
    assert {k: meta[k] for k in L.MODEL_LIKELIHOOD_DEFAULTS} == qc.model_likelihoods()
    offset = np.asarray(params["params"]["decoder"]["img_log_sigma"]["bias"])
    assert np.all(offset > 0.01), offset  # sigma 0.1 is far below the early reconstruction error
    assert "vec_log_std" not in params["params"]["decoder"]  # no per-sample head for a fixed sigma
    img, vec = vae.reconstruct(model, params, data.synthetic_dataset(2, seed=3)["img"],
                               data.synthetic_dataset(2, seed=3)["vec"])
    assert img.shape == (2, 64, 64, 3) and 0.0 <= img.min() and img.max() <= 1.0
    rows = vae.read_metrics(tmp_path / "run")
    assert all(r["S"] == 0.0 and np.isfinite(r["log_px_img"]) for r in rows)  # S = 0 at q = 1


def test_saved_models_without_likelihood_fields_load_as_the_defaults_with_unchanged_fingerprints():
    old = {"latent_dim": 2, "vec_dim": 2, "img_shape": [64, 64, 3]}  # a description written before the fields
    assert model_from_entry(old).likelihood_fields() == L.MODEL_LIKELIHOOD_DEFAULTS
    qc = qvae_preset("highway", "qvae")
    legacy_qvae = {k: v for k, v in qc.to_dict().items() if k not in losses.ADDED_FIELD_DEFAULTS}
    ds = {"n_train": 1, "n_val": 2, "train_fingerprint": "a", "val_fingerprint": "b"}
    resolved = {"qvae": qc.to_dict(), "train": vae.TrainConfig().to_dict(), "dataset": ds,
                "model": {**old, **qc.model_likelihoods()}}
    legacy = {**resolved, "qvae": legacy_qvae, "model": old}
    assert run_fingerprint(resolved) == run_fingerprint(legacy)  # runs saved before the fields still resume
    changed = {**resolved, "model": {**old, **qc.replace(image_likelihood="gaussian").model_likelihoods()}}
    assert run_fingerprint(changed) != run_fingerprint(legacy)
