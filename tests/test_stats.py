"""The intervals respect the design (trials in world models in VAE seeds) and the verdict rule
needs enough VAE seeds: a coverage simulation with a known between-seed spread, the flat cases
against scipy, and one test per "not measured at this scale" reason."""

import numpy as np
import pytest
from scipy import stats as sps

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment import stats as ST
from mqvae_jax.experiment.stats import Nested


def _clustered(rng, seeds: int, worlds: int, trials: int, seed_sd: float, world_sd: float, mu: float = 0.0):
    """Bernoulli trials whose log-odds get a VAE-seed effect and a world-model effect."""
    a = rng.normal(0.0, seed_sd, seeds)[:, None] + rng.normal(0.0, world_sd, (seeds, worlds)) + mu
    p = 1.0 / (1.0 + np.exp(-a))
    return rng.binomial(1, p[..., None], (seeds, worlds, trials)).astype(float)


def _nested(y) -> Nested:
    return Nested({s: {w: y[s, w] for w in range(y.shape[1])} for s in range(y.shape[0])})


def _true_rate(seed_sd, world_sd, mu=0.0, n=400_000):
    rng = np.random.default_rng(123)
    a = rng.normal(0, seed_sd, n) + rng.normal(0, world_sd, n) + mu
    return float(np.mean(1.0 / (1.0 + np.exp(-a))))


def test_the_naive_per_trial_interval_undercovers_and_the_cluster_interval_does_not():
    """5 VAE seeds x 3 world models x 30 trials, the seeds' log-odds spread by 1 (a success rate
    spread of about 0.2 between seeds, as the committed runs show): pooling the 450 trials as
    independent covers the true rate in well under 95 % of the draws; the t interval over the VAE
    seeds' means close to 95 %; the hierarchical bootstrap in between (it shrinks the spread by
    (K-1)/K and uses normal quantiles with 5 units)."""
    rng = np.random.default_rng(0)
    truth = _true_rate(1.0, 0.5)
    reps, hits = 300, {"naive": 0, "cluster": 0, "bootstrap": 0}
    for r in range(reps):
        y = _clustered(rng, 5, 3, 30, 1.0, 0.5)
        lo, hi = ST.wilson(int(y.sum()), y.size)
        hits["naive"] += lo <= truth <= hi
        _, lo, hi = ST.cluster_interval(_nested(y))
        hits["cluster"] += lo <= truth <= hi
        _, lo, hi = ST.hierarchical_bootstrap(_nested(y), seed=r, n_resamples=300)
        hits["bootstrap"] += lo <= truth <= hi
    cov = {k: v / reps for k, v in hits.items()}
    assert cov["naive"] < 0.6, cov
    assert 0.90 <= cov["cluster"] <= 0.99, cov
    assert cov["bootstrap"] < cov["cluster"] - 0.03, cov


def test_without_a_cluster_effect_every_interval_covers():
    """The same design with no seed or world-model effect: the trials are independent, so the naive
    interval is right too (the simulation can tell the cases apart)."""
    rng = np.random.default_rng(1)
    truth, reps, naive, cluster = 0.5, 200, 0, 0
    for _ in range(reps):
        y = _clustered(rng, 5, 3, 30, 0.0, 0.0)
        lo, hi = ST.wilson(int(y.sum()), y.size)
        naive += lo <= truth <= hi
        _, lo, hi = ST.cluster_interval(_nested(y))
        cluster += lo <= truth <= hi
    assert naive / reps >= 0.9 and cluster / reps >= 0.9


def test_the_hierarchical_bootstrap_of_flat_data_is_scipys_percentile_bootstrap():
    """One world model of one trial per VAE seed: resampling seeds, world models and trials is the
    ordinary bootstrap of the values, so its percentile interval matches scipy's (up to Monte
    Carlo error)."""
    x = np.random.default_rng(2).normal(3.0, 2.0, 40)
    flat = Nested({i: {0: np.array([v])} for i, v in enumerate(x)})
    _, lo, hi = ST.hierarchical_bootstrap(flat, seed=0, n_resamples=20000)
    ref = sps.bootstrap((x,), np.mean, method="percentile", n_resamples=20000, random_state=0).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.05) and hi == pytest.approx(ref.high, abs=0.05)
    # the general path (an unbalanced design) and the vectorised one agree in distribution too
    uneven = Nested({**{i: {0: np.array([v])} for i, v in enumerate(x[:-2])}, 99: {0: x[-2:]}})
    _, lo2, hi2 = ST.hierarchical_bootstrap(uneven, seed=0, n_resamples=4000)
    assert abs(lo2 - ref.low) < 0.3 and abs(hi2 - ref.high) < 0.3


def test_the_flat_procedures_are_scipys():
    lo, hi = ST.wilson(81, 263)  # Wilson (1927) / Newcombe (1998) example: 0.2553 .. 0.3662
    assert (lo, hi) == (pytest.approx(0.2553, abs=1e-4), pytest.approx(0.3662, abs=1e-4))
    m, lo, hi = ST.mean_interval([1.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(12.706205 * 1.0, rel=1e-6)  # t_{0.975, 1} * s / sqrt(2)
    d, lo, hi = ST.welch([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert d == 0.0 and lo < 0 < hi
    assert ST.geometric_ratio([2.0, 2.0], [1.0, 1.0]) == (2.0, 2.0, 2.0)
    assert ST.mean_interval([1.0]) is None


def test_a_vae_seeds_mean_weights_its_world_models_equally():
    x = Nested({0: {0: np.ones(10), 1: np.zeros(2)}, 1: {0: np.zeros(4), 1: np.zeros(4)}})
    np.testing.assert_allclose(x.seed_means(), [0.5, 0.0])
    assert x.vae_seeds == 2 and x.world_counts() == {0: 2, 1: 2} and x.trials() == 20


def test_the_hierarchical_bootstrap_is_seeded():
    x = _nested(_clustered(np.random.default_rng(3), 4, 2, 10, 1.0, 0.5))
    assert ST.hierarchical_bootstrap(x, seed=5) == ST.hierarchical_bootstrap(x, seed=5)
    assert ST.hierarchical_bootstrap(x, seed=5) != ST.hierarchical_bootstrap(x, seed=6)


# --------------------------------------------------------------------------- the verdict rule


def _policy(rates_by_seed, worlds=3, trials=10) -> Nested:
    """Success outcomes: VAE seed s's world models each succeed in round(rate * trials) trials."""
    return Nested({s: {w: (np.arange(trials) < round(r * trials)).astype(float) for w in range(worlds)}
                   for s, r in enumerate(rates_by_seed)})


def test_one_vae_seed_per_method_is_not_measured_at_this_scale_whatever_the_trials():
    """The quick preset's situation: one VAE per method, 3 world models, a large apparent gap."""
    q, b = _policy([0.5], trials=6), _policy([0.0], trials=6)
    c = CL.rate_difference_claim("c", "p", q, b, ("q", "b"))
    assert c.verdict == CL.UNMEASURED and c.why == "1 VAE seed per method; needs 3"
    assert CL.rate_claim("c", "p", _policy([1.0], trials=30), 0.5, "q").verdict == CL.UNMEASURED


def test_too_few_vae_seeds_for_one_policy_names_it():
    c = CL.rate_difference_claim("c", "p", _policy([0.9, 0.8, 0.9]), _policy([0.1, 0.2]), ("q-VAE", "β-VAE"))
    assert c.verdict == CL.UNMEASURED and c.why == "β-VAE: 2 VAE seeds; needs 3"


def test_a_vae_seed_with_one_world_model_is_not_enough():
    c = CL.rate_claim("c", "p", _policy([0.9, 0.8, 0.9], worlds=1), 0.5, "q-VAE")
    assert c.verdict == CL.UNMEASURED
    assert c.why == "q-VAE: VAE seeds 0, 1, 2 have 1 world model; needs 2"


def test_the_papers_protocol_row_never_gets_a_verdict():
    c = CL.rate_claim("c", "p", _policy([1.0, 1.0, 1.0]), 0.5, "q", gap="the paper's protocol: the median VAE only")
    assert c.verdict == CL.UNMEASURED and c.why.startswith("the paper's protocol")


def test_enough_seeds_and_a_clear_interval_give_holds_and_does_not_hold():
    q, b = _policy([0.9, 0.8, 0.9, 1.0]), _policy([0.1, 0.2, 0.0, 0.1])
    assert CL.rate_difference_claim("c", "p", q, b, ("q", "b")).verdict == CL.HOLDS
    assert CL.rate_difference_claim("c", "p", b, q, ("b", "q")).verdict == CL.FAILS
    assert CL.rate_claim("c", "p", q, 0.5, "q").verdict == CL.HOLDS
    assert CL.rate_claim("c", "p", b, 0.5, "b").verdict == CL.FAILS
    # seeds that disagree: the interval straddles the bound
    mixed = _policy([1.0, 0.0, 0.9, 0.1])
    assert CL.rate_claim("c", "p", mixed, 0.5, "m").verdict == CL.INCONCLUSIVE
    # enough units, a point estimate against the claim, an interval across 0: inconclusive, which
    # is not "not measured" (the run has what a verdict needs) and not "does not hold"
    against = CL.rate_difference_claim("c", "p", _policy([0.1, 0.2, 0.0, 0.1, 0.2]),
                                       _policy([0.05, 0.6, 0.3, 0.0, 0.9]), ("q", "b"))
    assert against.verdict == CL.INCONCLUSIVE and against.why.startswith("95 % t interval")


def test_seed_level_claims_need_three_seeds_per_method():
    labels = {"qvae": "q-VAE", "beta_vae": "β-VAE"}
    assert CL.sparsity_claim({"qvae": [4, 5, 4], "beta_vae": [30, 29, 30]}, 30, "p", labels).verdict == CL.HOLDS
    assert CL.sparsity_claim({"qvae": [30, 29, 30], "beta_vae": [4, 5, 4]}, 30, "p", labels).verdict == CL.FAILS
    two = CL.sparsity_claim({"qvae": [4, 5], "beta_vae": [30, 29]}, 30, "p", labels)
    assert two.verdict == CL.UNMEASURED and two.why == "2 VAE seeds per method; needs 3"
    assert CL.parity_claim("c", "p", [1.0, 0.8, 1.3], [1.0, 1.0, 1.0], "r", "n").verdict == CL.HOLDS
    assert CL.parity_claim("c", "p", [3.0, 3.1, 2.9], [1.0, 1.05, 0.95], "r", "n").verdict == CL.FAILS
    assert CL.parity_claim("c", "p", [1.0, 1.1], [1.0, 1.0], "r", "n").verdict == CL.UNMEASURED
