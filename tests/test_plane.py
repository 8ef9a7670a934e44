"""scripts/likelihood_plane.py: the grid's settings are the ones its docstring names (the lower
temperature keeps Eq. (27)'s equality), the criterion and the Wilson share are computed as
fixed on hand-made probe records, and a tiny plane of two settings runs, writes its files and is
not retrained by a second call."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from envs.shapes import FACTORS
from mqvae_jax.experiment import config as C

PATH = Path(__file__).resolve().parents[1] / "scripts" / "likelihood_plane.py"
_spec = importlib.util.spec_from_file_location("likelihood_plane", PATH)
plane_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(plane_mod)

NAMES = list(FACTORS)


def probe(seed, n_active, r2):
    """A seed's analyze probe record (mqvae_jax/experiment/probes.py: seed_probe) with the MLP R^2
    ``r2`` of every factor from its active dims."""
    r2 = [r2] * len(NAMES) if np.isscalar(r2) else list(r2)
    return {"seed": seed, "n_active": n_active, "active": {"mlp": r2, "linear": r2}, "all": {"mlp": r2, "linear": r2}}


def test_the_criterion_needs_few_enough_dims_and_every_factor_at_r2_0_9():
    f = len(NAMES)
    assert plane_mod.seed_record(probe(0, f + 1, 0.95), NAMES, NAMES)["minimal"]
    assert plane_mod.seed_record(probe(0, 2, 0.9), NAMES, NAMES)["minimal"]  # the bound itself passes
    assert not plane_mod.seed_record(probe(0, f + 2, 0.99), NAMES, NAMES)["minimal"]  # one dim too many
    low = [0.95] * f
    low[2] = 0.89
    rec = plane_mod.seed_record(probe(0, f, low), NAMES, NAMES)
    assert not rec["minimal"] and rec["worst_factor"] == NAMES[2] and rec["worst_r2"] == 0.89
    nan = [0.95] * f
    nan[4] = float("nan")
    rec = plane_mod.seed_record(probe(0, f, nan), NAMES, NAMES)
    assert not rec["minimal"] and rec["worst_factor"] == NAMES[4]  # an unscored factor is the worst


def test_a_factor_outside_the_criterions_set_does_not_count():
    """For a task with a closed loop the set is the measured minimum: a recorded factor outside
    it (stretch-reach's object_dx) may be unencoded, and the bound is the minimum's size + 1."""
    need = NAMES[:4]
    r2 = [0.95, 0.95, 0.95, 0.95, 0.1, -0.3]
    rec = plane_mod.seed_record(probe(3, 5, r2), NAMES, need)
    assert rec["minimal"] and rec["worst_factor"] in need and rec["worst_r2"] == 0.95
    assert not plane_mod.seed_record(probe(3, 6, r2), NAMES, need)["minimal"]


def test_the_share_counts_diverged_seeds_and_takes_the_wilson_interval():
    recs = [plane_mod.seed_record(probe(s, 6, 0.95 if s < 3 else 0.5), NAMES, NAMES, {"mig": 0.1 * s, "gaps": [0] * 6})
            for s in range(7)]
    recs.append({"seed": 7, "diverged": True, "n_active": None, "worst_r2": None, "mig": None, "minimal": False})
    out = plane_mod.summarize(recs)
    ci = stats.binomtest(3, 8).proportion_ci(method="wilson")
    assert (out["k"], out["n"], out["diverged"]) == (3, 8, 1) and out["share"] == pytest.approx(3 / 8)
    assert out["wilson"] == [pytest.approx(ci.low), pytest.approx(ci.high)]
    assert out["median_mig"] == pytest.approx(0.3) and out["median_active"] == 6.0
    assert plane_mod.summarize([])["share"] is None


def test_the_grid_is_three_likelihoods_by_three_temperatures_and_the_beta_vae():
    base = plane_mod.base_config("shapes", "tiny", 3, 2)
    grid = plane_mod.grid(base)
    assert len(grid) == 12 and sum(n.startswith("beta_vae-") for n in grid) == 3
    q0 = base.methods.qvae
    for name, overrides in grid.items():
        cfg = C.validate(C.apply_overrides(base, overrides))
        method = cfg.train.methods[0]
        assert cfg.train.methods == (method,) and cfg.evaluate.combos == (f"{method}:masked",)
        assert cfg.train.num_seeds == 3 and cfg.train.epochs == 2
        q = cfg.qvae_config(method)
        assert q.image_likelihood == name.split("-")[1]
        if name.endswith("-lower"):
            assert 1 - q.q == pytest.approx((1 - q0.q) / 10)
            assert np.allclose(1 - np.array(q.q_c), (1 - np.array(q0.q_c)) / 10)
            k = [q.beta / (1 - q.q)] + [z / (1 - qc) for z, qc in zip(q.zeta, q.q_c)]
            assert np.allclose(k, k[0])  # Eq. (27)'s equality, 10x the paper's constant
        assert (q.temperature == "auto") == name.endswith("-auto")


@pytest.mark.slow
def test_a_tiny_plane_runs_writes_its_files_and_resumes(tmp_path):
    out = tmp_path / "plane"
    argv = ["shapes", "--preset", "tiny", "--out", str(out), "--seeds", "2", "--no-progress",
            "--settings", "qvae-continuous_bernoulli-paper,beta_vae-gaussian"]
    assert plane_mod.main(argv) == 0
    plane = json.loads((out / "plane.json").read_text())
    assert sorted(plane["settings"]) == ["beta_vae-gaussian", "qvae-continuous_bernoulli-paper"]
    assert plane["factors"] == NAMES and plane["max_active"] == len(NAMES) + 1
    for name, s in plane["settings"].items():
        assert [r["seed"] for r in s["seeds"]] == [0, 1] and s["summary"]["n"] == 2
        for r in s["seeds"]:
            assert 0.0 <= r["mig"] <= 1.0 and set(r["r2_mlp_active"]) == set(NAMES)
        assert plane["ran"][name] == ["train-vae", "analyze"]  # collect came from OUT/data
        # every setting trained on the one dataset
        assert (out / name / "collect" / "stage.json").read_text() == (out / "data" / "collect" / "stage.json").read_text()
    md = (out / "plane.md").read_text()
    assert "Criterion (fixed before any run)" in md and "## beta_vae-gaussian" in md
    assert (out / "plane.png").stat().st_size > 0
    trained = (out / "beta_vae-gaussian" / "train-vae" / "stage.json").read_text()
    assert plane_mod.main(argv) == 0  # everything is done: nothing reruns
    again = json.loads((out / "plane.json").read_text())
    assert again["ran"] == {n: [] for n in plane["settings"]}
    assert (out / "beta_vae-gaussian" / "train-vae" / "stage.json").read_text() == trained
    assert again["settings"] == plane["settings"] and not math.isnan(again["settings"]["beta_vae-gaussian"]["seeds"][0]["mig"])
