"""The mutual information gap (mqvae_jax/core/disentangle.py): entropies and mutual
informations equal their closed forms on small discrete examples, and MIG is ~1 for latents
that are the factors permuted and scaled, ~0 for latents independent of them, exactly 0.5 for a
factor carried whole by one dim and at half its entropy by another, and lower for latents that
mix two factors than for clean ones."""

import math

import numpy as np
import pytest

from mqvae_jax.core import disentangle as D


def test_entropy_matches_closed_forms():
    assert D.entropy(np.array([0, 0, 1, 1, 2, 2])) == pytest.approx(math.log(3))
    assert D.entropy(np.array([0, 1, 1, 1])) == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75)))
    assert D.entropy(np.array([4, 4, 4])) == 0.0
    assert D.entropy(np.array([7, 9])) == pytest.approx(math.log(2))  # unused label values do not count


def test_mutual_information_matches_a_closed_form_joint():
    """Counts [[2, 0], [1, 1]]: p(a) = (1/2, 1/2), p(b) = (3/4, 1/4)."""
    a, b = np.array([0, 0, 1, 1]), np.array([0, 0, 0, 1])
    want = 0.5 * math.log(0.5 / (0.5 * 0.75)) + 0.25 * math.log(0.25 / (0.5 * 0.75)) + 0.25 * math.log(0.25 / (0.5 * 0.25))
    assert D.mutual_information(a, b) == pytest.approx(want)
    assert D.mutual_information(b, a) == pytest.approx(want)


def test_mutual_information_of_a_copy_is_its_entropy_and_of_a_product_design_zero():
    a = np.repeat(np.arange(4), 3)  # 0,0,0,1,1,1,...
    b = np.tile(np.arange(3), 4)  # every (a, b) pair exactly once
    assert D.mutual_information(a, a) == pytest.approx(math.log(4))
    assert D.mutual_information(a, b) == pytest.approx(0.0, abs=1e-12)
    assert D.mutual_information(a, a // 2) == pytest.approx(math.log(2))  # a function of a: its own entropy


def test_discretize_cuts_each_column_into_equal_width_bins():
    x = np.stack([np.linspace(0.0, 1.0, 400), np.linspace(-5.0, 3.0, 400) ** 3, np.full(400, 2.0)], axis=1)
    lab = D.discretize(x, bins=4)
    assert lab.min() == 0 and lab.max() == 3 and lab[-1, 0] == 3  # the maximum lands in the last bin
    assert np.array_equal(np.bincount(lab[:, 0]), [100, 100, 100, 100])
    assert np.array_equal(lab[:, 1], D.discretize(2.0 * x[:, 1] + 5.0, 4)[:, 0])  # an affine map keeps the bins
    assert not lab[:, 2].any()  # a constant column is one bin


def test_a_discrete_factor_keeps_its_classes():
    f = np.stack([np.repeat([0.0, 1.0, 2.0], 50), np.linspace(0, 1, 150)], axis=1)
    lab = D.factor_labels(f, bins=20)
    assert sorted(set(lab[:, 0])) == [0, 1, 2] and D.entropy(lab[:, 0]) == pytest.approx(math.log(3))
    assert len(set(lab[:, 1])) == 20


def _factors(n=20_000, k=3, seed=0):
    return np.random.default_rng(seed).uniform(0.0, 1.0, (n, k))


def test_mig_of_permuted_and_scaled_factors_is_close_to_one():
    f = _factors()
    noise = np.random.default_rng(1).normal(size=(len(f), 2))
    z = np.stack([-2.0 * f[:, 2] + 1.0, 0.5 * f[:, 0], 3.0 * f[:, 1] + 7.0, *noise.T], axis=1)
    out = D.mig(z, f)
    # the plug-in bias of a 20 x 20 table, (19 * 19) / 2N nats, is what keeps it below 1
    assert out["mig"] > 0.97 and out["top"] == [1, 2, 0]
    assert np.allclose(np.max(out["mi"], axis=0), out["entropy"])  # an affine copy carries everything
    assert D.mig(z[:, ::-1], f)["mig"] == pytest.approx(out["mig"])  # dims in any order


def test_mig_of_latents_independent_of_the_factors_is_close_to_zero():
    f = _factors()
    z = np.random.default_rng(2).normal(size=(len(f), 5))
    assert D.mig(z, f)["mig"] < 0.03


def test_mig_is_one_half_when_a_second_dim_carries_half_the_factor():
    f = np.repeat(np.arange(4.0), 100)[:, None]  # H = ln 4
    z = np.stack([f[:, 0], f[:, 0] // 2], axis=1)  # ln 4 and ln 2 nats about the factor
    out = D.mig(z, f)
    assert out["mig"] == pytest.approx(0.5) and out["entropy"] == [pytest.approx(math.log(4))]


def test_mixing_two_factors_scores_lower_than_the_clean_latents():
    f = _factors()
    clean = D.mig(f.copy(), f)
    mixed = D.mig(np.stack([f[:, 0] + f[:, 1], f[:, 0] - f[:, 1], f[:, 2]], axis=1), f)
    assert mixed["mig"] < clean["mig"] - 0.5
    assert max(mixed["gaps"][:2]) < 0.2 and mixed["gaps"][2] > 0.97  # the mixed pair lost its gap, the third kept it


def test_mig_scores_a_subset_of_dims_and_skips_constant_factors():
    f = np.concatenate([_factors(5000, 2), np.zeros((5000, 1))], axis=1)
    z = np.concatenate([f[:, :2], np.random.default_rng(3).normal(size=(5000, 2))], axis=1)
    out = D.mig(z, f, dims=np.array([True, True, False, False]))
    assert out["dims"] == [0, 1] and math.isnan(out["gaps"][2]) and out["mig"] > 0.97
    with pytest.raises(ValueError, match="at least 2 latent dims"):
        D.mig(z, f, dims=[0])
    with pytest.raises(ValueError, match="row counts differ"):
        D.mig(z[:10], f)
