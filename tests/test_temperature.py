"""The temperature rule (mqvae_jax.core.temperature, mqvae_jax.vae.temperature): the reduction of
Eq. (23) to beta/(1-q) (e^S - 1) - gamma ln_q p(z|x) at the equality of Eq. (27), the rule's
output (on that equality, S = s_target at the measured nats), a tiny end-to-end run with
temperature="auto", and explicit configs left as they are."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax import vae
from mqvae_jax.core import data, losses
from mqvae_jax.core.temperature import MIN_TAU, TemperatureRuleError, tempered_config
from mqvae_jax.experiment.presets import qvae_preset
from mqvae_jax.vae.records import tensorboard_tags
from mqvae_jax.vae.temperature import measure_class_nats, resolve_temperature


def _equality_config(rng):
    """A random config on the equality of Eq. (27): beta/(1-q) = zeta_c/(1-q_c)."""
    omq = rng.uniform(0.01, 0.2)
    zeta = np.sort(rng.uniform(0.5, 20.0, 2))[::-1]
    beta = zeta[0] * rng.uniform(1.0, 3.0)
    q_c = tuple(1.0 - omq * z / beta for z in zeta)
    return losses.QVAEConfig(q=1.0 - omq, q_c=q_c, zeta=tuple(zeta), beta=beta, gamma=rng.uniform(0.1, 5)).validate()


def _reduced_objective(cfg, log_px, log_pz, log_pz_x):
    """beta/(1-q) (e^S - 1) - gamma ln_q p(z|x), written out in numpy float64."""
    omq = 1.0 - cfg.q
    S = omq * log_pz + sum((1.0 - qc) * log_px[c] for qc, c in zip(cfg.q_c, cfg.class_names))
    return cfg.beta / omq * np.expm1(S) - cfg.gamma * np.expm1(omq * log_pz_x) / omq, S


def test_at_the_equality_of_the_condition_eq_mqvae_is_beta_over_one_minus_q_times_expm1_S():
    rng = np.random.default_rng(0)
    configs = [qvae_preset("highway", "qvae"), qvae_preset("stretch-reach", "qvae")] + \
        [_equality_config(rng) for _ in range(4)]
    with jax.enable_x64(True):  # float64 end to end, so the identity is checked to 1e-9
        for cfg in configs:
            n = 64
            log_px = {"vec": rng.normal(0, 20, n), "img": rng.normal(0, 2.0 / (1 - cfg.q_c[1]), n)}
            log_pz, log_pz_x = rng.normal(-40, 10, n), rng.normal(5, 10, n)
            terms = losses.mqvae_terms({c: jnp.asarray(v) for c, v in log_px.items()}, jnp.asarray(log_pz),
                                       jnp.asarray(log_pz_x), cfg)
            objective, S = _reduced_objective(cfg, log_px, log_pz, log_pz_x)
            np.testing.assert_allclose(-np.asarray(terms["loss"]), objective, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(terms["S"], S, rtol=1e-12)
            np.testing.assert_allclose(losses.tempered_log_density(log_px, log_pz, cfg), S, rtol=1e-12)
        # off the equality (beta above its bound) the reduced form is not the objective: the check bites
        off = configs[0].replace(beta=2 * configs[0].beta)
        terms = losses.mqvae_terms({c: jnp.asarray(v) for c, v in log_px.items()}, jnp.asarray(log_pz),
                                   jnp.asarray(log_pz_x), off)
        assert not np.allclose(-np.asarray(terms["loss"]), _reduced_objective(off, log_px, log_pz, log_pz_x)[0],
                               rtol=1e-3)


@pytest.mark.parametrize("task", ["highway", "stretch-reach"])
@pytest.mark.parametrize("s_target", [0.3, 1.0, 4.0])
def test_the_rule_puts_q_on_the_equality_and_S_at_the_target_on_the_measured_nats(task, s_target):
    paper = qvae_preset(task, "qvae")
    auto = paper.replace(temperature="auto", s_target=s_target).validate()
    log_px, log_pz = {"vec": 7.5, "img": 9000.0}, -42.0
    cfg = tempered_config(auto, log_px, log_pz)
    assert cfg.temperature == "" and (cfg.zeta, cfg.beta, cfg.gamma) == (paper.zeta, paper.beta, paper.gamma)
    # Eq. (27) at equality: beta / (1-q) = zeta_c / (1-q_c) for every class
    for z, qc in zip(cfg.zeta, cfg.q_c):
        assert math.isclose(cfg.beta / (1 - cfg.q), z / (1 - qc), rel_tol=1e-9)
        assert math.isclose((1 - cfg.q) / (1 - qc), cfg.beta / z, rel_tol=1e-9)
    assert cfg.q <= cfg.q_c[0] <= cfg.q_c[1] < 1.0
    S = (1 - cfg.q) * log_pz + (1 - cfg.q_c[0]) * log_px["vec"] + (1 - cfg.q_c[1]) * log_px["img"]
    assert math.isclose(S, s_target, rel_tol=1e-9)
    assert math.isclose(float(losses.tempered_log_density(log_px, log_pz, cfg)), s_target, rel_tol=1e-9)
    # the paper's own indices at the same levels give a much larger S (the regime the rule changes)
    if task == "stretch-reach":
        assert float(losses.tempered_log_density(log_px, log_pz, paper)) > 5.0


def test_the_rule_refuses_levels_that_admit_no_temperature():
    auto = qvae_preset("highway", "qvae").replace(temperature="auto")
    with pytest.raises(TemperatureRuleError, match=r"W = beta ln p\(z\) .* = -910 nats is not > 0"):
        tempered_config(auto, {"vec": -1.0, "img": -500.0}, -40.0)  # S < 0 for every q < 1
    with pytest.raises(TemperatureRuleError, match=r"1-q = s_target beta / W = .* >= 1"):
        tempered_config(auto, {"vec": 0.0, "img": 1.5}, 0.0, s_target=2.0)
    with pytest.raises(TemperatureRuleError, match=rf"1-q_C = .* < {MIN_TAU:g}"):
        tempered_config(auto, {"vec": 0.0, "img": 1e7}, 0.0)
    with pytest.raises(losses.SparsityConditionError, match=r"^zeta: temperature='auto' .*zeta_1=1 < zeta_2=2"):
        auto.replace(zeta=(1.0, 2.0), beta=5.0).validate()  # the rule's indices would be out of order


@pytest.fixture(scope="module")
def auto_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("auto")
    ds = root / "ds"
    data.save_dataset(ds, {"train": data.synthetic_dataset(16, seed=0), "val": data.synthetic_dataset(6, seed=1),
                           "test": data.synthetic_dataset(4, seed=2)}, {"task": "synthetic"})
    # Adam at 1e-2: 4 warm-up epochs (8 steps) take the CB image log-likelihood to thousands of nats, so
    # W > 0; the default 1e-4 t-Adam with 2 warm-up epochs measured W = -230 nats here (the rule refuses)
    qc = qvae_preset("highway", "qvae").replace(temperature="auto", temperature_epochs=4)
    tc = vae.TrainConfig(epochs=2, batch_size=8, num_seeds=2, seed=3, latent_dim=2, checkpoint_every=2,
                         eval_batch_size=6, learning_rate=1e-2, k_dof=math.inf)
    summary = vae.train_vae(ds, root / "run", qc, tc, progress=False)
    return ds, root / "run", qc, tc, summary


def test_a_run_with_temperature_auto_records_the_measurement_and_trains_the_rules_q(auto_run):
    ds, run, qc, tc, summary = auto_run
    rec = summary["temperature"]
    assert rec == json.loads((run / "config.json").read_text())["temperature"]
    assert rec["measured_in_this_call"] and rec["measured"]["epochs"] == 4 and rec["measured"]["seeds"] == [3, 4]
    assert set(rec["log_px"]) == {"vec", "img"} and all(np.isfinite(v) for v in rec["log_px"].values())
    assert math.isclose(rec["S"], qc.s_target, rel_tol=1e-9) and math.isclose(rec["tau"], 1 - rec["q_c"][-1])
    # the trained config is the rule's output on the recorded levels
    trained = losses.QVAEConfig.from_dict(json.loads((run / "config.json").read_text())["qvae"])
    expected = tempered_config(qc, rec["log_px"], rec["log_pz"])
    assert trained == expected and (trained.q, list(trained.q_c)) == (rec["q"], rec["q_c"])
    # the measurement is the warm-up's (q = q_c = 1) validation log-likelihoods, reproducibly
    again = measure_class_nats(ds, qc, tc)
    assert again["log_px"] == rec["log_px"] and again["log_pz"] == rec["log_pz"]
    # S per epoch is a validation metric (TensorBoard tag val/S)
    rows = vae.read_metrics(run)
    assert len(rows) == tc.epochs * tc.num_seeds and all(np.isfinite(r["S"]) and r["S"] != 0.0 for r in rows)
    assert "val/S" in tensorboard_tags(rows[0])


def test_a_resumed_auto_run_reuses_its_measurement(auto_run):
    ds, run, qc, tc, summary = auto_run
    again = vae.train_vae(ds, run, qc, tc, progress=False)  # nothing left to train: resumes at the end
    assert not again["temperature"]["measured_in_this_call"]
    assert again["temperature"]["q_c"] == summary["temperature"]["q_c"] and again["resumed_from_epoch"] == tc.epochs


def test_explicit_configs_are_left_as_they_are(auto_run):
    ds, _, _, tc, _ = auto_run
    for method in ("vae", "beta_vae", "qvae"):
        qc = qvae_preset("highway", method)
        cfg, record = resolve_temperature(ds, qc, tc)
        assert cfg is qc and record is None
