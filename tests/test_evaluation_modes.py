"""Reproducible evaluation (fixed / replayed CEM iteration counts) and the TensorBoard event
files: fast unit tests, no training (the intervals and verdicts: tests/test_stats.py)."""

import math

import numpy as np
import pytest

from mqvae_jax.core.events import ScalarLog, read_scalars, write_curves
from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import presets as PR
from mqvae_jax.plan import cem as P
from mqvae_jax.plan.realtime import RealtimeCEM

from test_planning import S0, lq_step  # tests/ is on sys.path (pytest prepend import mode)


def _trajectory(rt, steps, counts=None):
    """Closed loop on the LQ model: the actions, and the counts each step ran."""
    import jax.numpy as jnp

    from test_planning import A_LQ, B_LQ

    s, actions, ran = np.asarray(S0, np.float32), [], []
    for t in range(steps):
        a, info = rt.act(s, iterations=None if counts is None else counts[t])
        actions.append(a)
        ran.append(info["iterations"])
        s = np.asarray(jnp.asarray(A_LQ, jnp.float32) @ s + jnp.asarray(B_LQ, jnp.float32) @ a)
    return np.stack(actions), ran


def test_a_budgeted_run_replayed_from_its_counts_gives_the_same_actions():
    cfg = P.CEMConfig(horizon=4, max_iterations=30, num_candidates=4000, elite_ratio=0.01)
    rt = RealtimeCEM(lq_step, cfg, budget_s=60.0)
    _, info = rt.act(S0)  # 30 iterations: their median time sets a budget that binds
    budget = 4.0 * float(np.median(info["iteration_s"][1:]))
    rt = RealtimeCEM(lq_step, cfg, budget_s=budget)
    actions, counts = _trajectory(rt, 5)
    assert min(counts) < cfg.max_iterations, counts
    replay = RealtimeCEM(lq_step, cfg, budget_s=1e-9)  # the budget is ignored with a count
    actions2, counts2 = _trajectory(replay, 5, counts)
    assert counts2 == counts
    np.testing.assert_array_equal(actions2, actions)
    full = RealtimeCEM(lq_step, cfg, budget_s=60.0)  # other counts give other actions: the test can fail
    actions3, _ = _trajectory(full, 5, [cfg.max_iterations] * 5)
    assert not np.array_equal(actions3, actions)


def test_a_fixed_count_outside_1_to_max_iterations_is_refused():
    rt = RealtimeCEM(lq_step, P.CEMConfig(horizon=2, max_iterations=3, num_candidates=64), budget_s=1.0)
    for n in (0, 4):
        with pytest.raises(ValueError, match="iterations: must be in \\[1, 3\\]"):
            rt.act(S0, iterations=n)


@pytest.mark.parametrize("sets, key", [(["evaluate.iterations_mode=fixed"], "evaluate.fixed_iterations"),
                                       (["evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=21"],
                                        "evaluate.fixed_iterations"),
                                       (["evaluate.fixed_iterations=3"], "evaluate.fixed_iterations"),
                                       (["evaluate.iterations_mode=replay", "evaluate.replay_from=/nonexistent"],
                                        "evaluate.replay_from"),
                                       (["evaluate.iterations_mode=wall"], "evaluate.iterations_mode")])
def test_bad_iteration_settings_are_refused_naming_the_key(sets, key):
    with pytest.raises(C.ConfigError) as e:
        C.validate(C.apply_overrides(PR.make_config("stretch-reach", "quick"), sets))
    assert e.value.key == key


def test_the_budget_mode_keeps_the_evaluate_hash_and_the_others_change_it():
    cfg = PR.make_config("stretch-reach", "quick")
    fixed = C.apply_overrides(cfg, ["evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=5"])
    assert "iterations_mode" not in C.stage_config(cfg, "evaluate")["evaluate"]
    assert C.stage_config(fixed, "evaluate")["evaluate"]["fixed_iterations"] == 5
    assert C.stage_hash(cfg, "evaluate") != C.stage_hash(fixed, "evaluate")


# --------------------------------------------------------------------------- event files


def test_event_files_hold_the_scalars_and_a_resume_purges_the_cut_epochs(tmp_path):
    with ScalarLog(tmp_path) as log:
        for e in (1, 2, 3):
            log.add(e, {"val/loss": 10.0 - e, "train/loss": float(e)})
    with ScalarLog(tmp_path, purge_step=3) as log:  # resumed from the epoch-2 checkpoint
        log.add(3, {"val/loss": 0.5})
    got = read_scalars(tmp_path)
    assert got["val/loss"] == [(1, 9.0), (2, 8.0), (3, 0.5)]
    assert got["train/loss"] == [(1, 1.0), (2, 2.0)]
    write_curves(tmp_path / "w", {"val/nll_dyn": [1.5, 1.25, math.inf]})
    assert read_scalars(tmp_path / "w")["val/nll_dyn"] == [(1, 1.5), (2, 1.25), (3, math.inf)]


def test_an_interrupted_evaluate_keeps_its_finished_combos_and_ends_as_an_uninterrupted_one(tmp_path, monkeypatch):
    """The evaluate stage, killed mid-way (a call's time limit), resumed in its partial folder:
    combos already written are not run again, and the summary equals that of one clean pass."""
    from mqvae_jax.experiment import evaluation as EV
    from mqvae_jax.experiment.context import StageContext
    from mqvae_jax.experiment.layout import world_name

    cfg = PR.make_config("highway", "tiny")
    names = [world_name(m, k) for m, k in cfg.combos()]
    assert len(names) >= 2
    for n in names:
        (tmp_path / "train-world" / n).mkdir(parents=True)
        (tmp_path / "train-world" / n / "world_model.npz").write_bytes(b"")
    calls, fail_at = [], {"combo": names[1]}

    class FakeTask:
        @staticmethod
        def evaluate(policy, episodes, seed, max_steps, progress, first=0):
            if policy == fail_at["combo"]:
                fail_at["combo"] = None
                raise KeyboardInterrupt  # the call's time limit
            calls.append(policy)
            return [{"steps": 3 + len(policy) + i, "reward": float(i), "survived": i % 2 == 0, "seed": i,
                     "iterations": [2, 3, 4]} for i in range(episodes)]

    from _fakes import fake_task, use_task

    use_task(monkeypatch, fake_task(FakeTask))
    monkeypatch.setattr(EV, "vae_units", lambda root, m, k: [{"vae_seed": 0, "dir": ".",
                                                             "world_seeds": [{"seed_index": 0, "dir": "."}]}])
    monkeypatch.setattr(EV, "make_policy", lambda cfg, root, m, k, world_seed=0, vae_seed=None: world_name(m, k))

    def ctx(work):
        return StageContext(cfg=cfg, root=tmp_path, stage="evaluate", progress=False, workdir=work)

    with pytest.raises(KeyboardInterrupt):
        EV.stage_evaluate(ctx(tmp_path / ".evaluate.partial"))
    assert calls == names[:1]
    resumed = EV.stage_evaluate(ctx(tmp_path / ".evaluate.partial"))
    assert calls == names  # the first combo was not run again, every other once
    calls.clear()
    clean = EV.stage_evaluate(ctx(tmp_path / "clean"))
    assert calls == names
    assert resumed["combos"] == clean["combos"]
