"""True state in datasets, latent probes and the measured minimal realization (mqvae_jax.data, mqvae_jax.latent)."""

import numpy as np
import pytest

from mqvae_jax.core import data, latent


# ---------------------------------------------------------------- state arrays in a dataset
def _with_state(split, f=3, seed=0):
    rng = np.random.default_rng(seed)
    n = split["img"].shape[0]
    return dict(split, state=rng.normal(size=(n, f)).astype(np.float32),
                next_state=rng.normal(size=(n, f)).astype(np.float32))


def test_state_arrays_round_trip_with_their_names(tmp_path):
    split = _with_state(data.synthetic_dataset(30, vec_dim=4, seed=0))
    meta = {"task": "synthetic", "state_names": ["a", "b", "c"]}
    data.save_dataset(tmp_path / "ds", {"train": split, "val": split, "test": split}, meta)
    loaded, meta_read = data.load_dataset(tmp_path / "ds")
    assert data.state_names(meta_read) == ["a", "b", "c"]
    for k in ("state", "next_state"):
        np.testing.assert_array_equal(loaded["test"][k], split[k])
        assert loaded["test"][k].dtype == np.float32
    both = data.concat_splits([loaded["train"], loaded["val"]])
    assert both["state"].shape == (60, 3)


def test_datasets_without_state_still_load(tmp_path):
    split = data.synthetic_dataset(20, vec_dim=4, seed=1)
    data.save_dataset(tmp_path / "old", {"train": split, "val": split, "test": split}, {"task": "synthetic"})
    loaded, meta = data.load_dataset(tmp_path / "old")
    assert "state" not in loaded["train"] and data.state_names(meta) == []
    assert "state" not in data.concat_splits([loaded["train"], loaded["val"]])


def test_state_arrays_are_validated_like_the_others(tmp_path):
    split = _with_state(data.synthetic_dataset(20, vec_dim=4, seed=2))
    with pytest.raises(data.DatasetError, match=r"state: dtype must be float32"):
        data.validate_split(dict(split, state=split["state"].astype(np.float64)))
    with pytest.raises(data.DatasetError, match=r"next_state: shape must equal state's"):
        data.validate_split(dict(split, next_state=split["next_state"][:, :2]))
    with pytest.raises(data.DatasetError, match=r"state: shape must be \[N=20, F >= 1\]"):
        data.validate_split(dict(split, state=split["state"][:5]))
    bad = dict(split, next_state=split["next_state"].copy())
    bad["next_state"][7, 0] = np.inf
    with pytest.raises(data.DatasetError, match=r"next_state: 1 NaN/inf values \(first at tuple 7\)"):
        data.validate_split(bad)
    lone = {k: v for k, v in split.items() if k != "next_state"}
    with pytest.raises(data.DatasetError, match=r"come together; missing \['next_state'\]"):
        data.validate_split(lone)
    splits = {"train": split, "val": split, "test": split}
    with pytest.raises(data.DatasetError, match=r"state_names: 2 names for train/state with F=3"):
        data.save_dataset(tmp_path / "x", splits, {"state_names": ["a", "b"]})
    with pytest.raises(data.DatasetError, match=r"state_names: needs a list of factor names"):
        data.save_dataset(tmp_path / "y", splits, {})


# ---------------------------------------------------------------- probes
def _factors(n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n, 3))


def test_r2_is_one_for_a_perfect_prediction_and_zero_for_the_mean():
    y = np.random.default_rng(0).normal(size=(50, 2))
    np.testing.assert_allclose(latent.r2_score(y, y), 1.0)
    np.testing.assert_allclose(latent.r2_score(y, np.broadcast_to(y.mean(0), y.shape)), 0.0, atol=1e-12)
    np.testing.assert_allclose(latent.r2_score(y, y + 1.0), 1.0 - 50 / np.sum((y - y.mean(0)) ** 2, 0))


def test_linear_probe_recovers_a_linear_map_of_the_state_and_not_noise():
    s_tr, s_te = _factors(800, 0), _factors(300, 1)
    a = np.random.default_rng(2).normal(size=(3, 8))
    r2 = latent.linear_probe(s_tr @ a, s_tr, s_te @ a, s_te)
    assert np.all(r2 > 0.999)
    rng = np.random.default_rng(3)
    r2_noise = latent.linear_probe(rng.normal(size=(800, 8)), s_tr, rng.normal(size=(300, 8)), s_te)
    assert np.all(np.abs(r2_noise) < 0.05)
    # only the dims that carry a factor count: drop the one dim holding factor 0
    z_tr = np.concatenate([s_tr, rng.normal(size=(800, 2))], 1)
    z_te = np.concatenate([s_te, rng.normal(size=(300, 2))], 1)
    r2_part = latent.probe_r2(z_tr, s_tr, z_te, s_te, dims=[1, 2, 3, 4])
    assert r2_part[0] < 0.05 and np.all(r2_part[1:] > 0.999)


def test_mlp_probe_recovers_a_smooth_nonlinear_map_and_not_noise():
    s_tr, s_te = _factors(800, 4), _factors(300, 5)
    a = np.random.default_rng(6).normal(size=(3, 6))

    def embed(s):  # smooth, invertible on the box, far from linear
        return np.concatenate([np.tanh(1.5 * s @ a), np.sin(2.0 * s)], 1)

    lin = latent.linear_probe(embed(s_tr), s_tr, embed(s_te), s_te)
    mlp = latent.mlp_probe(embed(s_tr), s_tr, embed(s_te), s_te, steps=1500)
    assert np.all(mlp > 0.97) and np.all(mlp > lin)
    rng = np.random.default_rng(7)
    noise = latent.mlp_probe(rng.normal(size=(800, 6)), s_tr, rng.normal(size=(300, 6)), s_te, steps=1500)
    assert np.all(np.abs(noise) < 0.1)  # early stopping keeps it near the mean predictor


def test_threshold_sweep_counts_dims_and_probes_each_mask():
    s_tr, s_te = _factors(600, 8), _factors(200, 9)
    scale = np.array([1.0, 0.5, 0.2, 0.01])  # std of U(-1,1) * scale: 0.58, 0.29, 0.12, 0.006
    z_tr = np.concatenate([s_tr, np.zeros((600, 1))], 1) * scale
    z_te = np.concatenate([s_te, np.zeros((200, 1))], 1) * scale
    sweep = latent.threshold_sweep(z_tr, s_tr, z_te, s_te, thresholds=(0.05, 0.15, 0.3), kinds=("linear",))
    assert [r["n_active"] for r in sweep] == [3, 2, 1]
    assert sweep[1]["dims"] == [0, 1]
    r2 = np.array(sweep[1]["r2_linear"])
    assert np.all(r2[:2] > 0.999) and r2[2] < 0.05  # factor 2's dim (std 0.12) is cut by 0.15


# ---------------------------------------------------------------- the sim's own minimum
def _system(n, seed):
    """Known answer: p' = p + a/2, v' = a (v drives nothing), c' = c, j' = j (j drives nothing),
    r = -|p' - c|. The minimal realization is {p, c}."""
    rng = np.random.default_rng(seed)
    p, v, c, j = rng.uniform(-1, 1, size=(4, n))
    a = rng.uniform(-1, 1, size=(n, 1))
    p2 = p + 0.5 * a[:, 0]
    return {"state": np.stack([p, v, c, j], 1), "next_state": np.stack([p2, a[:, 0], c, j], 1), "action": a,
            "reward": -np.abs(p2 - c)}


def test_minimal_factors_finds_the_known_minimum_of_a_synthetic_system():
    res = latent.minimal_factors(_system(1000, 0), _system(400, 1), ["p", "v", "c", "j"],
                                 mlp_kwargs={"steps": 800})
    assert res["minimal"] == ["p", "c"] and res["dimension"] == 2
    assert res["targets"] == ["p'", "v'", "c'", "j'", "r"]
    # dropping p or c makes the reward unpredictable; dropping v or j costs nothing
    assert res["drop_one"]["p"][-1] < 0.5 and res["drop_one"]["c"][-1] < 0.5
    assert res["drop_one"]["v"][-1] > res["full"][-1] - 0.01
    assert np.isnan(res["drop_one"]["v"][1])  # a dropped factor's own target is not scored
    assert [s["dropped"] for s in res["steps"]] and all(s["worst_margin"] >= 0 for s in res["steps"])


def test_minimal_factors_ignores_targets_the_full_fit_cannot_predict(monkeypatch):
    """Two recorded factors whose next values no fit predicts (R^2 below 0 with every factor,
    and worse by 0.1 with each one dropped, as a near-constant scored target behaves) must not
    keep the factors the rest of the system does not need; with them in the test (the old
    rule, ``min_full_r2=-inf``) nothing can be dropped."""
    names = ["p", "c", "w", "x"]

    def fake_probe(x_tr, y_tr, x_te, y_te, *, in_mask, out_mask, **kw):
        kept = set(np.flatnonzero(in_mask[:4]))
        noisy = -1.0 - 0.1 * (4 - len(kept))
        r2 = np.array([1.0 if 0 in kept else 0.0, 1.0 if 1 in kept else 0.0, noisy, noisy,
                       1.0 if {0, 1} <= kept else 0.0])
        return np.where(out_mask, r2, np.nan)

    monkeypatch.setattr(latent, "mlp_probe", fake_probe)
    data = {"state": np.zeros((8, 4)), "next_state": np.zeros((8, 4)), "action": np.zeros((8, 1)),
            "reward": np.zeros(8)}
    res = latent.minimal_factors(data, data, names)
    assert res["minimal"] == ["p", "c"] and res["uninformative"] == ["w'", "x'"]
    assert all(s["worst_margin"] >= 0 for s in res["steps"])
    old = latent.minimal_factors(data, data, names, min_full_r2=-np.inf)
    assert old["minimal"] == names and old["steps"] == [] and old["uninformative"] == []


def test_sweep_table_scores_the_measured_minimum_not_a_factor_outside_it():
    # object_dx is recorded but outside the minimum and encoded by no model: the table's
    # smallest R^2 must come from the minimum's factors (0.4 here), not from it (-0.2)
    from mqvae_jax.experiment.report_realization import sweep_table

    names = ["y", "z", "object_dx"]
    probed = {"qvae": {"sweep": [{"threshold": 0.1, "n_active": 7, "r2_mlp": [0.95, 0.4, -0.2]},
                                 {"threshold": 0.15, "n_active": 3, "r2_mlp": [0.9, 0.1, -0.3]}]}}
    md = sweep_table(probed, names, {"minimal": ["y", "z"], "dimension": 2})
    rows = [ln for ln in md.splitlines() if ln.startswith("| q-VAE")]
    assert rows == ["| q-VAE | 0.1 | 7 | 0.95 | 0.40 | 0.40 |", "| q-VAE | 0.15 | 3 | 0.90 | 0.10 | 0.10 |"]
    assert "object_dx" not in md.splitlines()[2]  # header names the minimum's factors only
    # without a measured minimum every recorded factor is scored
    assert "| q-VAE | 0.1 | 7 | 0.95 | 0.40 | -0.20 | -0.20 |" in sweep_table(probed, names, None)
