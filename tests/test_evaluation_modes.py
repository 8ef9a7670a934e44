"""Reproducible evaluation (fixed / replayed CEM iteration counts), the report's intervals and
verdicts, and the TensorBoard event files: fast unit tests, no training."""

import math

import numpy as np
import pytest

from mqvae_jax.core.events import ScalarLog, read_scalars, write_curves
from mqvae_jax.experiment import claims as CL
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


# --------------------------------------------------------------------------- intervals


def test_wilson_interval_matches_the_closed_form_values():
    lo, hi = CL.wilson(0, 6)
    assert lo == 0.0 and hi == pytest.approx(3.8415 / (6 + 3.8415), abs=1e-4)  # z^2 / (n + z^2) at k = 0
    lo, hi = CL.wilson(81, 263)  # Wilson (1927) / Newcombe (1998) example: 0.2553 .. 0.3662
    assert (lo, hi) == (pytest.approx(0.2553, abs=1e-4), pytest.approx(0.3662, abs=1e-4))


def test_newcombe_difference_matches_the_published_example():
    d, lo, hi = CL.newcombe(56, 70, 48, 80)  # Newcombe (1998), table II, example (a)
    assert d == pytest.approx(0.2)
    assert (lo, hi) == (pytest.approx(0.0524, abs=1e-4), pytest.approx(0.3339, abs=1e-4))


def test_t_and_welch_intervals_use_student_quantiles():
    m, lo, hi = CL.t_interval([1.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(12.706205 * 1.0, rel=1e-6)  # t_{0.975, 1} * s / sqrt(2)
    d, lo, hi = CL.welch([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert d == 0.0 and lo < 0 < hi
    r, lo, hi = CL.geometric_ratio([2.0, 2.0], [1.0, 1.0])
    assert (r, lo, hi) == (2.0, 2.0, 2.0)


def test_bootstrap_ratio_resamples_groups_and_brackets_the_ratio():
    a = [[10, 10], [8, 12], [9, 11, 10]]
    b = [[5, 5], [4, 6], [5]]
    r, lo, hi = CL.bootstrap_ratio(a, b)
    assert r == pytest.approx(70 / 7 / (25 / 5))
    assert lo <= r <= hi
    assert CL.bootstrap_ratio(a, b) == CL.bootstrap_ratio(a, b)  # seeded: a report is reproducible
    assert CL.bootstrap_ratio([[1]], b) is None


def test_verdicts_follow_the_interval_and_the_bound():
    assert CL.rate_claim("c", "p", 6, 6, 0.5).verdict == CL.HOLDS  # Wilson lower 0.61 > 0.5
    assert CL.rate_claim("c", "p", 0, 6, 0.5).verdict == CL.FAILS  # upper 0.39 < 0.5
    assert CL.rate_claim("c", "p", 3, 6, 0.5).verdict == CL.UNMEASURED
    assert CL.rate_difference_claim("c", "p", (10, 10), (0, 10), ("a", "b")).verdict == CL.HOLDS
    assert CL.rate_difference_claim("c", "p", (0, 6), (0, 6), ("a", "b")).verdict == CL.UNMEASURED
    assert CL.parity_claim("c", "p", (1.0, 0.8, 1.3), "r", "n").verdict == CL.HOLDS
    assert CL.parity_claim("c", "p", (3.0, 2.5, 4.0), "r", "n").verdict == CL.FAILS
    labels = {"qvae": "q-VAE", "beta_vae": "β-VAE"}
    assert CL.sparsity_claim({"qvae": [4, 5, 4], "beta_vae": [30, 29, 30]}, 30, "p", labels).verdict == CL.HOLDS
    assert CL.sparsity_claim({"qvae": [30, 29, 30], "beta_vae": [4, 5, 4]}, 30, "p", labels).verdict == CL.FAILS
    assert CL.sparsity_claim({"qvae": [4], "beta_vae": [30]}, 30, "p", labels).verdict == CL.UNMEASURED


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
            return [{"steps": 3 + len(policy) + i, "total_reward": float(i), "survived": i % 2 == 0,
                     "iterations": [2, 3, 4]} for i in range(episodes)]

    monkeypatch.setattr(EV, "task_module", lambda task: FakeTask)
    monkeypatch.setattr(EV, "world_seeds", lambda root, m, k: [{"seed_index": 0, "dir": "."}])
    monkeypatch.setattr(EV, "make_policy", lambda cfg, root, m, k, world_seed=0: world_name(m, k))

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
