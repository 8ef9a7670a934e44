"""The typed run config: presets, --set overrides, validation naming the key, stage hashes."""

import json
import pickle

import pytest

from envs.registry import task_names
from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import presets as PR
from mqvae_jax.experiment.presets import qvae_preset


@pytest.mark.parametrize("task", task_names())
@pytest.mark.parametrize("preset", C.PRESET_NAMES)
def test_every_preset_of_every_task_validates(task, preset):
    cfg = C.validate(PR.make_config(task, preset))
    assert cfg.task == task and cfg.preset == preset
    assert cfg.label, "every preset says what it is in the report"


def test_paper_preset_carries_the_paper_settings():
    s = PR.make_config("stretch-reach", "paper")
    assert s.train.latent_dim == 30 and s.train.num_seeds == 25
    assert (s.train.batch_size, s.train.learning_rate) == (256, 1e-4)
    assert (s.world.dyn_hidden, s.world.rew_hidden) == ((10, 10), (10, 10))
    assert (s.world.dyn_lr, s.world.rew_lr, s.world.batch_size) == (1e-3, 3e-4, 512)
    e = s.evaluate
    assert (e.num_candidates, e.horizon, e.max_iterations, e.elite_ratio, e.smoothing, e.budget_s) == \
        (10000, 5, 20, 0.01, 0.4, 0.56)
    assert e.target_heights == (0.2, 0.3, 0.4) and e.trials >= 5 and e.max_steps == 20
    assert s.qvae_config("qvae") == qvae_preset("stretch-reach", "qvae")
    assert (s.qvae_config("qvae").q, s.qvae_config("qvae").q_c) == (0.95, (0.95, 0.999))  # Table 3
    h = PR.make_config("highway", "paper")
    assert h.train.latent_dim == 50 and set(h.train.methods) == {"vae", "beta_vae", "qvae"}
    assert (h.world.dyn_hidden, h.world.rew_hidden) == ((50, 50), (20, 10))
    assert (h.evaluate.horizon, h.evaluate.max_iterations, h.evaluate.budget_s, h.evaluate.max_steps) == (10, 10, 0.1, 200)
    for m in ("vae", "beta_vae", "qvae"):
        assert h.qvae_config(m) == qvae_preset("highway", m)
    assert (h.qvae_config("qvae").q, h.qvae_config("qvae").zeta, h.qvae_config("qvae").beta) == (0.99, (10.0, 1.0), 10.0)


def test_quick_preset_is_smaller_than_paper_and_labelled():
    q, p = PR.make_config("stretch-reach", "quick"), PR.make_config("stretch-reach", "paper")
    assert q.train.num_seeds < p.train.num_seeds and q.train.epochs < p.train.epochs
    assert q.evaluate.trials < p.evaluate.trials
    assert "NOT" in q.label
    # The planner itself stays the paper's: the quick run is small, not a different controller.
    assert (q.evaluate.num_candidates, q.evaluate.budget_s) == (p.evaluate.num_candidates, p.evaluate.budget_s)
    keys = {k for k, _, _ in C.diff_from(q, p)}
    assert {"train.num_seeds", "train.epochs", "evaluate.trials"} <= keys


def test_overrides_are_typed():
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), [
        "train.epochs=5", "train.learning_rate=3e-4", "evaluate.target_heights=0.2,0.3",
        "evaluate.cpu_constrained=true", "world.dyn_hidden=[4, 4]", "collect.preset=quick",
        "methods.qvae.zeta=50,1"])
    assert cfg.train.epochs == 5 and isinstance(cfg.train.epochs, int)
    assert cfg.train.learning_rate == 3e-4
    assert cfg.evaluate.target_heights == (0.2, 0.3)
    assert cfg.evaluate.cpu_constrained is True
    assert cfg.world.dyn_hidden == (4, 4)
    assert cfg.collect.preset == "quick"
    assert cfg.methods.qvae.zeta == (50.0, 1.0)


def test_overrides_do_not_change_the_input_config():
    base = PR.make_config("stretch-reach", "tiny")
    C.apply_overrides(base, ["train.epochs=9"])
    assert base.train.epochs == PR.make_config("stretch-reach", "tiny").train.epochs


@pytest.mark.parametrize("item, key", [
    ("train.epochs=1.5", "train.epochs"),
    ("train.epochs=many", "train.epochs"),
    ("evaluate.cpu_constrained=maybe", "evaluate.cpu_constrained"),
    ("evaluate.target_heights=0.2,high", "evaluate.target_heights[1]"),
    ("train.epoch=3", "train.epoch"),
    ("trian.epochs=3", "trian"),
    ("train=3", "train"),
    ("train.epochs.x=3", "train.epochs"),
])
def test_bad_override_names_the_key(item, key):
    with pytest.raises(C.ConfigError) as e:
        C.apply_overrides(PR.make_config("stretch-reach", "tiny"), [item])
    assert e.value.key == key
    assert str(e.value).startswith(key)


@pytest.mark.parametrize("item, key", [
    ("evaluate.budget_s=-0.1", "evaluate.budget_s"),
    ("evaluate.budget_s=0", "evaluate.budget_s"),
    ("evaluate.budget_scale=0", "evaluate.budget_scale"),
    ("evaluate.budget_scale=-0.5", "evaluate.budget_scale"),
    ("train.num_seeds=0", "train.num_seeds"),
    ("world.epochs=-2", "world.epochs"),
    ("evaluate.elite_ratio=1.5", "evaluate.elite_ratio"),
    ("evaluate.smoothing=1", "evaluate.smoothing"),
    ("evaluate.target_heights=0.6", "evaluate.target_heights"),
    ("evaluate.combos=vae:masked", "evaluate.combos"),
    ("evaluate.combos=qvae:sideways", "evaluate.combos"),
    ("train.methods=qvae,qvae", "train.methods"),
    ("train.methods=ae", "train.methods"),
    ("world.maskings=partly", "world.maskings"),
    ("analyze.threshold=-1", "analyze.threshold"),
    ("analyze.split=all", "analyze.split"),
    ("collect.random_goal_prob=1.5", "collect.random_goal_prob"),
    ("collect.random_goal_prob=-0.1", "collect.random_goal_prob"),
    ("task=cartpole", "task"),
])
def test_invalid_value_fails_validation_naming_the_key(item, key):
    # a section that checks itself on construction refuses at the override already
    with pytest.raises(C.ConfigError) as e:
        C.validate(C.apply_overrides(PR.make_config("stretch-reach", "tiny"), [item]))
    assert e.value.key == key, str(e.value)


def test_random_goals_are_a_stretch_reach_collector_option_only():
    # highway's collection config has no such key: the task's section holds only its own
    with pytest.raises(C.ConfigError) as e:
        C.apply_overrides(PR.make_config("highway", "tiny"), ["collect.random_goal_prob=0.3"])
    assert e.value.key == "collect.random_goal_prob" and "unknown key" in str(e.value)
    C.validate(C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["collect.random_goal_prob=0.3"]))


def test_qvae_config_breaking_the_sparsity_condition_fails_naming_the_key():
    # beta must be >= (1-q)/(1-q_1) zeta_1 = 50 for the stretch-reach q-VAE.
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["methods.qvae.beta=10"])
    with pytest.raises(C.ConfigError) as e:
        C.validate(cfg)
    assert e.value.key == "methods.qvae.beta"
    assert "sparsity condition" in str(e.value)
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["methods.qvae.q_c=0.9,0.95"])
    with pytest.raises(C.ConfigError) as e:
        C.validate(cfg)
    assert e.value.key.startswith("methods.qvae")
    # One q_c for two observation classes: q_c is the key to change, not zeta.
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["methods.qvae.q_c=0.95"])
    with pytest.raises(C.ConfigError) as e:
        C.validate(cfg)
    assert e.value.key == "methods.qvae.q_c" and "one entry per observation class" in str(e.value)
    # A method that is not trained is not checked.
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["methods.vae.beta=-1"])
    C.validate(cfg)


def test_stage_hash_changes_only_for_the_stages_that_read_the_key():
    base = PR.make_config("stretch-reach", "tiny")
    h0 = {s: C.stage_hash(base, s) for s in C.STAGES}
    cases = {
        "world.epochs=7": {"train-world", "report"},
        "evaluate.trials=3": {"evaluate", "report"},
        "methods.qvae.gamma=2": {"train-vae", "report"},
        "methods.vae.gamma=2": {"report"},  # vae is not trained in tiny
        "report.dpi=50": {"report"},
        "evaluate.budget_scale=0.25": {"evaluate", "report"},
        "seed=3": set(C.STAGES),
    }
    for item, changed in cases.items():
        cfg = C.apply_overrides(base, [item])
        got = {s for s in C.STAGES if C.stage_hash(cfg, s) != h0[s]}
        assert got == changed, item
    assert C.stage_hash(PR.make_config("stretch-reach", "tiny"), "train-vae") == h0["train-vae"]
    # a field added later stays out of the hash at its default, so earlier runs are not redone
    assert "budget_scale" not in C.stage_config(base, "evaluate")["evaluate"]


def test_resolved_config_round_trips_through_json(tmp_path):
    cfg = C.apply_overrides(PR.make_config("highway", "quick"), ["train.epochs=3", "evaluate.episodes=2"])
    C.save_config(cfg, tmp_path / "config.json", task="highway", preset="quick", overrides=["train.epochs=3"])
    d = json.loads((tmp_path / "config.json").read_text())
    assert d["overrides"] == ["train.epochs=3"]
    assert d["stage_hashes"]["train-vae"] == C.stage_hash(cfg, "train-vae")
    assert C.load_config(tmp_path / "config.json") == cfg


def test_from_dict_rejects_unknown_keys():
    d = C.to_dict(PR.make_config("stretch-reach", "tiny"))
    d["world"]["layers"] = 3
    with pytest.raises(C.ConfigError) as e:
        C.from_dict(d)
    assert e.value.key == "world.layers"


def test_unknown_task_and_preset_are_named():
    with pytest.raises(C.ConfigError) as e:
        PR.make_config("cartpole", "quick")
    assert e.value.key == "task"
    with pytest.raises(C.ConfigError) as e:
        PR.make_config("stretch-reach", "huge")
    assert e.value.key == "preset"


def test_paper_exact_preset_undoes_exactly_the_paper_presets_changes_to_paper_settings():
    # the paper's own settings run under their own name: on stretch-reach the raw arm state and the
    # paper's collector, nothing else; highway has no such change
    s, p = PR.make_config("stretch-reach", "paper-exact"), PR.make_config("stretch-reach", "paper")
    keys = {k: (a, b) for k, a, b in C.diff_from(s, p) if k not in ("preset", "label")}
    assert keys == {"train.vec_standardize": (False, True), "collect.explore_prob": (0.0, 0.3)}
    assert s.qvae_config("qvae") == qvae_preset("stretch-reach", "qvae")
    assert (s.qvae_config("qvae").q, s.qvae_config("qvae").q_c) == (0.95, (0.95, 0.999))  # Table 3
    h, hp = PR.make_config("highway", "paper-exact"), PR.make_config("highway", "paper")
    assert [k for k, _, _ in C.diff_from(h, hp) if k not in ("preset", "label")] == []
    assert "paper-exact" in s.label and "train.vec_standardize=False" in s.label


def test_report_of_a_paper_exact_run_compares_with_its_own_preset():
    from pathlib import Path

    from mqvae_jax.experiment import report as R

    cfg = PR.make_config("stretch-reach", "paper-exact")
    text = R.settings_section(R.Run(Path("."), cfg, {}, {}, {}, {}, {}, None, {}))
    assert "All settings are the paper-exact preset's" in text
    assert "`train.vec_standardize` = false (paper preset: true)" in text
    assert "`collect.explore_prob` = 0.0 (paper preset: 0.3)" in text
    cfg = C.apply_overrides(cfg, ["train.epochs=5"])
    assert "| train.epochs | 5 | 300 |" in R.settings_section(R.Run(Path("."), cfg, {}, {}, {}, {}, {}, None, {}))


@pytest.mark.parametrize("task", ["stretch-reach", "highway", "shapes"])
def test_a_run_config_survives_pickling_as_worker_processes_receive_it(task):
    cfg = PR.make_config(task, "quick")
    back = pickle.loads(pickle.dumps(cfg))
    assert back == cfg and type(back.evaluate) is type(cfg.evaluate)
    assert back.evaluate.episodes_config() == cfg.evaluate.episodes_config()
