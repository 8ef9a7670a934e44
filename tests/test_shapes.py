"""The shapes benchmark (envs/shapes): the renderer draws what its factors say (closed-form
areas, exact translations, the colour wheel), deterministically; the task's dataset is the
static tuple format with the factors as its true state; and the tiny pipeline runs its four
stages end to end, probing every factor."""

import json
import math

import numpy as np
import pytest

from envs import registry
from envs.shapes import render as R
from envs.shapes.task import SIZES, ShapesCollectConfig, image_only_overrides
from mqvae_jax.core.data import load_dataset
from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import pipeline as P
from mqvae_jax.experiment import presets as PR

BASE = {"shape": 0.0, "scale": 1.0, "orientation": 0.3, "x": 0.5, "y": 0.5, "hue": 0.0}


def row(**changes) -> np.ndarray:
    return np.array([[{**BASE, **changes}[f] for f in R.FACTORS]], np.float32)


def test_factors_are_drawn_independently_and_uniformly_over_their_ranges():
    f = R.sample_factors(np.random.default_rng(0), 20_000)
    assert f.shape == (20_000, len(R.FACTORS)) and f.dtype == np.float32
    counts = np.bincount(f[:, 0].astype(int), minlength=len(R.SHAPES))
    assert np.all(np.abs(counts / len(f) - 1 / len(R.SHAPES)) < 0.02)
    for i, name in enumerate(R.FACTORS[1:], start=1):
        lo, hi = R.RANGES[name]
        assert lo <= f[:, i].min() and f[:, i].max() <= hi, name
        # a uniform's mean and variance (standard errors ~0.002 of the range here)
        assert abs(f[:, i].mean() - (lo + hi) / 2) < 0.01 * (hi - lo), name
        assert abs(f[:, i].var() - (hi - lo) ** 2 / 12) < 0.03 * (hi - lo) ** 2 / 12, name
    assert np.abs(np.corrcoef(f.T) - np.eye(len(R.FACTORS))).max() < 0.03  # no factor follows another


def test_rendering_is_deterministic_given_the_seed():
    a = R.render(R.sample_factors(np.random.default_rng(5), 64))
    b = R.render(R.sample_factors(np.random.default_rng(5), 64))
    c = R.render(R.sample_factors(np.random.default_rng(6), 64))
    assert a.dtype == np.uint8 and a.shape == (64, R.SIZE, R.SIZE, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("name", R.FACTORS)
def test_every_factor_changes_the_image(name):
    lo, hi = R.RANGES.get(name, (0, len(R.SHAPES) - 1))
    a, b = R.render(row(**{name: lo})), R.render(row(**{name: hi}))
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 255 * 20, name


@pytest.mark.parametrize("shape, area", [(0, 2.0), (1, math.pi * R.ELLIPSE_AXES[0] * R.ELLIPSE_AXES[1])])
def test_the_anti_aliased_coverage_integrates_to_the_shapes_area(shape, area):
    """A square inscribed in a circle of radius r has area 2 r^2, a 2:1 ellipse pi r (r / 2); the
    coverage sums to it at any orientation and scale, to a few tenths of a pixel per edge."""
    for scale in (0.5, 0.8, 1.0):
        for theta in (0.0, 0.4, math.pi / 4):
            r = scale * R.R_MAX
            cov = R.coverage(row(shape=shape, scale=scale, orientation=theta, x=0.37, y=0.61))[0]
            assert abs(cov.sum() - area * r * r) < 0.01 * area * r * r, (scale, theta)


def test_a_change_of_position_translates_the_image_exactly():
    step = 5 / (R.SIZE - 2 * R.MARGIN)  # 5 pixels in factor units
    for axis, name in ((1, "y"), (2, "x")):
        a = R.coverage(row(shape=2, scale=0.7, **{name: 0.2}))[0]
        b = R.coverage(row(shape=2, scale=0.7, **{name: 0.2 + step}))[0]
        assert np.allclose(np.roll(a, 5, axis=axis - 1), b, atol=1e-5), name


def test_hue_colours_the_same_coverage():
    """Hue changes the colour only: the brightest channel is the coverage, and the channels
    follow the colour wheel (red, yellow, green, cyan, blue at 0, 1/6, 1/3, 1/2, 2/3)."""
    wheel = {0.0: (1, 0, 0), 1 / 6: (1, 1, 0), 1 / 3: (0, 1, 0), 1 / 2: (0, 1, 1), 2 / 3: (0, 0, 1)}
    assert np.allclose(R.hue_to_rgb(np.array(list(wheel))), np.array(list(wheel.values())))
    cov = np.round(R.coverage(row())[0] * 255)
    for h in wheel:
        img = R.render(row(hue=h))[0]
        assert np.array_equal(img.max(axis=-1), cov.astype(np.uint8)), h


def test_the_orientation_range_is_one_to_one_for_every_shape():
    """Within [0, pi/4) no two orientations render the same image, and the range's two ends are
    far apart (the square at 0 and at 45 degrees): the factor is an interval, not a circle."""
    for k in range(len(R.SHAPES)):
        thetas = np.linspace(*R.ORIENTATION_RANGE, 10)
        cov = np.stack([R.coverage(row(shape=k, orientation=t))[0] for t in thetas])
        diff = np.abs(cov[:, None] - cov[None]).sum(axis=(2, 3))
        assert np.all(diff[~np.eye(len(thetas), dtype=bool)] > 1.0), R.SHAPES[k]
    end = [R.coverage(row(shape=0, orientation=t))[0] for t in (0.0, math.pi / 4 - 1e-6)]
    assert np.abs(end[0] - end[1]).sum() > 40


def test_factors_outside_their_ranges_are_refused_by_name():
    with pytest.raises(ValueError, match="hue"):
        R.render(row(hue=0.9))
    with pytest.raises(ValueError, match="shape"):
        R.render(row(shape=1.5))
    with pytest.raises(ValueError, match="factors"):
        R.render(np.zeros((2, 5)))


def test_the_dataset_is_static_tuples_with_the_factors_as_state(tmp_path):
    task = registry.get_task("shapes")
    cfg = ShapesCollectConfig(sizes=(40, 8, 12))
    task.collect(tmp_path / "pos", cfg, seed=3)
    splits, meta = load_dataset(tmp_path / "pos")
    assert meta["state_names"] == list(R.FACTORS) and meta["sizes"] == {"train": 40, "val": 8, "test": 12}
    tr = splits["train"]
    assert np.array_equal(tr["img"], R.render(tr["state"]))
    assert np.array_equal(tr["img"], tr["next_img"]) and np.array_equal(tr["state"], tr["next_state"])
    assert np.array_equal(tr["vec"], tr["state"][:, [3, 4]])
    assert tr["action"].shape == (40, 1) and not tr["action"].any() and not tr["reward"].any()
    assert tr["done"].all() and not tr["step"].any() and np.array_equal(tr["episode"], np.arange(40))
    assert not np.array_equal(splits["val"]["state"], tr["state"][:8])  # each split its own draws
    task.collect(tmp_path / "none", ShapesCollectConfig(sizes=(40, 8, 12), vector="none"), seed=3)
    none, _ = load_dataset(tmp_path / "none")
    assert none["train"]["vec"].shape == (40, 1) and not none["train"]["vec"].any()
    assert np.array_equal(none["train"]["img"], tr["img"])  # the vector option leaves the images alone


def test_the_collection_config_names_its_rules():
    with pytest.raises(ValueError, match="vector: must be one of"):
        ShapesCollectConfig(vector="velocity")
    assert set(SIZES) == set(ShapesCollectConfig.PRESETS)


def test_the_task_has_no_closed_loop():
    task = registry.get_task("shapes")
    cfg = C.validate(PR.make_config("shapes", "tiny"))
    assert P.task_stages(cfg) == ("collect", "train-vae", "analyze", "report")
    assert task.episode_count(cfg.evaluate.episodes_config()) == 0
    with pytest.raises(NotImplementedError, match="without a closed loop"):
        task.evaluation(cfg.evaluate.episodes_config(), cfg.collect)
    with pytest.raises(C.ConfigError, match="no closed loop"):
        P.run_pipeline(cfg, "/nonexistent", stages=["train-world"])


def test_the_paper_settings_put_the_q_vae_on_the_equality_of_eq_condition():
    for overrides in ([], image_only_overrides()):
        cfg = C.validate(C.apply_overrides(PR.make_config("shapes", "paper"), overrides))
        q = cfg.qvae_config("qvae")
        assert q.class_names == (("img",) if overrides else ("vec", "img"))
        k = [q.beta / (1 - q.q)] + [z / (1 - qc) for z, qc in zip(q.zeta, q.q_c)]
        assert np.allclose(k, k[0]), k
    assert cfg.collect.vector == "none"


@pytest.mark.slow
def test_the_tiny_pipeline_runs_collect_train_analyze_report(tmp_path):
    out = tmp_path / "run"
    assert P.run_main(["shapes", "--preset", "tiny", "--out", str(out), "--no-progress"]) == 0
    for stage in ("collect", "train-vae", "analyze", "report"):
        assert json.loads((out / stage / "stage.json").read_text())["stage"] == stage
    assert not (out / "train-world").exists() and not (out / "evaluate").exists()
    cfg = PR.make_config("shapes", "tiny")
    for m in cfg.train.methods:
        probe = json.loads((out / "analyze" / m / "analysis.json").read_text())["probe"]
        assert probe["names"] == list(R.FACTORS)
        assert len(probe["seeds"]) == cfg.train.num_seeds  # every VAE seed probed
        for rec in probe["seeds"]:
            assert len(rec["active"]["mlp"]) == len(R.FACTORS) == len(rec["all"]["linear"])
    md = (out / "report" / "report.md").read_text()
    assert "## Claims" in md and "sparsity: the q-VAE keeps fewer active latent dims" in md
