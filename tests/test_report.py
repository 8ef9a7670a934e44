"""The report's Claims table and figures on synthetic run data (no training): the verdicts
follow the numbers, the settings table leaves out keys the task does not read."""

from pathlib import Path

import numpy as np
import pytest

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import figures as F
from mqvae_jax.experiment import presets as PR
from mqvae_jax.experiment import report as R
from mqvae_jax.experiment.report_data import Run


def _trained(active: dict, mse: dict) -> dict:
    return {m: {"final_val": {str(i): {"active_dims": a, "img_mse": mse[m][i], "vec_mse": mse[m][i], "hoyer": 0.5}
                              for i, a in enumerate(active[m])}} for m in active}


def _units(per_unit: list[dict], seeds: int, worlds: int) -> list[dict]:
    """``per_unit`` repeated for every VAE seed x world model (the evaluation's design)."""
    return [{**r, "vae_seed": s, "world_seed": w} for s in range(seeds) for w in range(worlds) for r in per_unit]


def _stretch_episodes(successes: int, n: int, iters: int, steps_ok: int = 5, seeds: int = 3,
                      worlds: int = 2) -> list[dict]:
    """``n`` trials of which ``successes`` succeed, on each of ``seeds`` VAE seeds x ``worlds`` world models."""
    out = []
    for i in range(n):
        ok = i < successes
        steps = steps_ok + i % 2 if ok else 20
        out.append({"target_z": (0.2, 0.3, 0.4)[i % 3], "trial": i // 3, "success": ok, "steps": steps,
                    "iterations": [iters] * steps, "mean_iterations": float(iters), "mean_reward": -0.1,
                    "final_distance": 0.01 if ok else 0.2})
    return _units(out, seeds, worlds)


NAMES = ["y", "z", "vy", "vz", "target_z", "object_dx"]


def _realizing_probes(root: Path) -> dict:
    """analyze's records of a q-VAE whose every seed's 6 active dims hold the 5 factors of the
    minimum, and the simulator's minimum itself (``root/analyze/minimal.json``)."""
    import json

    (root / "analyze").mkdir(parents=True, exist_ok=True)
    (root / "analyze" / "minimal.json").write_text(json.dumps(
        {"minimal": NAMES[:5], "dimension": 5, "max_loss": 0.005, "drop_one": {}, "names": NAMES}))
    seed = {"n_active": 6, "active": {"mlp": [0.97, 0.99, 0.93, 0.95, 0.92, 0.0]},
            "all": {"mlp": [0.97, 0.99, 0.93, 0.95, 0.92, 0.0]}}
    return {"qvae": {"probe": {"names": NAMES, "seeds": [seed] * 25, "median": seed}}}


def _run(task: str, episodes: dict, root: Path = Path("."), analyses: dict | None = None, **kw) -> R.Run:
    cfg = PR.make_config(task, "quick")
    rng = np.random.default_rng(0)
    r = rng.normal(size=200)
    test_eval = {"qvae_masked": {"reward_true": r, "reward_pred": r + 0.1 * rng.normal(size=200)},
                 "qvae_unmasked": {"reward_true": r, "reward_pred": r + 0.1 * rng.normal(size=200)}}
    trained = _trained({"qvae": [5, 6, 5], "beta_vae": [30, 29, 30]},
                       {"qvae": [0.010, 0.011, 0.012], "beta_vae": [0.010, 0.012, 0.011]})
    for m, t in trained.items():
        t["median_seed"] = 0
    # the one-step test reward error of each VAE seed's world models, masked and unmasked alike
    worlds = {c: {"vae_units": [{"vae_seed": s, "world_seeds": [{"test_reward_mse": 0.01 + 0.001 * (s + w)}
                                                                for w in range(2)]} for s in range(3)]}
              for c in ("qvae_masked", "qvae_unmasked")}
    ev = {"iterations_mode": kw.get("mode", "budget"), "budget_s": cfg.evaluate.budget_s, "combos": {}}
    return R.Run(root, cfg, {}, analyses or {}, trained, worlds, test_eval, ev, episodes)


def _verdicts(run) -> dict:
    return {c.claim.split(":")[0] + ":" + c.claim.split(":")[1][:30]: c.verdict for c in R.claims(run)}


def test_a_run_that_reproduces_the_paper_gets_holds_everywhere(tmp_path):
    run = _run("stretch-reach", {"qvae_masked": _stretch_episodes(6, 6, 20),
                                 "beta_vae_unmasked": _stretch_episodes(2, 6, 8, steps_ok=8)},
               root=tmp_path, analyses=_realizing_probes(tmp_path))
    rows = R.claims(run)
    got = {c.claim: c.verdict for c in rows}
    assert all(v == CL.HOLDS for k, v in got.items() if "paper's protocol" not in k), got
    # the median VAE alone (the paper's protocol) never gets a verdict
    assert all(v == CL.UNMEASURED for k, v in got.items() if "paper's protocol" in k), got
    assert [c.claim.split(":")[0] for c in rows][:5] == ["sparsity", "q-VAE's active dims are a minimal realization",
                                                         "reconstruction parity (image)",
                                                         "reconstruction parity (vector)", "prediction parity"]


def test_a_run_where_nothing_works_gets_does_not_hold_or_not_measured():
    run = _run("stretch-reach", {"qvae_masked": _stretch_episodes(0, 6, 20),
                                 "beta_vae_unmasked": _stretch_episodes(0, 6, 20)})
    got = {c.claim: c for c in R.claims(run)}
    most = next(c for k, c in got.items() if "in most trials" in k)
    assert most.verdict == CL.FAILS and most.ours.startswith("0/36 = 0.00 (3 VAE seeds x 2 world models")
    its = next(c for k, c in got.items() if k.startswith("iterations gained"))
    assert its.verdict == CL.UNMEASURED and "never bound" in its.why  # every step ran all 20
    speed = next(c for k, c in got.items() if k.startswith("speed"))
    assert speed.verdict == CL.UNMEASURED


def test_claims_that_need_the_masked_q_vae_say_when_its_mask_kept_no_dim():
    """The paper-exact run's case: the median q-VAE keeps 0 dims, so train-world skips the masked
    q-VAE; the claims that need it name that, not a missing setting; without the stage's record
    they keep the setting's reason."""
    episodes = {"beta_vae_unmasked": _stretch_episodes(0, 6, 20), "qvae_unmasked": _stretch_episodes(0, 6, 20)}
    empty = {"train-world": {"summary": {"qvae_masked": {"skipped": "no active latent dimension"}}}}
    for stages, want in ((empty, "no latent dim above the threshold 0.15 (train split)"), ({}, "needs")):
        run = _run("stretch-reach", episodes)
        run.stages = stages
        run.test_eval.pop("qvae_masked")
        run.worlds.pop("qvae_masked")
        rows = {c.claim.split(":")[0]: c for c in R.claims(run)}
        for name in ("prediction parity", "iterations gained by masking", "control"):
            assert rows[name].verdict == CL.UNMEASURED and want in rows[name].why, (name, rows[name].why)
        assert ("no masked q-VAE world model" in rows["control"].why) == bool(stages)
    hw = _run("highway", {"qvae_unmasked": _highway_episodes([50, 40], 2)})
    hw.stages = empty
    control = {c.claim: c for c in R.claims(hw) if c.claim.startswith("control")}
    assert all(c.verdict == CL.UNMEASURED for c in control.values())
    assert "no masked q-VAE" in control["control: q-VAE w/ mask survives most of the 50 steps"].why
    assert "needs β-VAE w/ mask and β-VAE w/o mask evaluated" in \
        control["control: the mask makes the β-VAE policy worse (fewer steps survived)"].why


def test_fixed_iterations_are_not_a_measurement_of_what_masking_buys():
    run = _run("stretch-reach", {"qvae_masked": _stretch_episodes(6, 6, 5),
                                 "beta_vae_unmasked": _stretch_episodes(6, 6, 5)}, mode="fixed")
    its = next(c for c in R.claims(run) if c.claim.startswith("iterations gained"))
    assert its.verdict == CL.UNMEASURED and "fixed" in its.why


def _highway_episodes(steps: list[int], iters: int, seeds: int = 3, worlds: int = 2) -> list[dict]:
    return _units([{"seed": i, "steps": s, "success": s >= 50, "iterations": [iters] * s, "mean_iterations": float(iters)}
                   for i, s in enumerate(steps)], seeds, worlds)


def test_highway_claims_compare_survival_and_iterations_with_and_without_the_mask(tmp_path):
    eps = {"qvae_masked": _highway_episodes([50, 50, 48, 50], 4), "qvae_unmasked": _highway_episodes([50, 40, 50, 45], 2),
           "beta_vae_masked": _highway_episodes([5, 7, 6, 4], 4), "beta_vae_unmasked": _highway_episodes([40, 45, 50, 42], 2)}
    got = {c.claim: c.verdict for c in R.claims(_run("highway", eps))}
    assert got["iterations gained by masking: q-VAE w/ mask runs more than 1x the CEM iterations of q-VAE w/o mask"] \
        == CL.HOLDS
    assert got["control: q-VAE w/ mask survives most of the 50 steps"] == CL.HOLDS
    assert got["control: the mask makes the β-VAE policy worse (fewer steps survived)"] == CL.HOLDS
    p = F.plot_ctrl(eps, tmp_path / "ctrl.png", dpi=40, max_steps=50, max_iterations=10)
    assert p.stat().st_size > 0


def test_a_tasks_sections_hold_only_its_own_keys_and_the_table_leaves_out_unread_ones():
    """stretch-reach has no episode count, highway no target heights: the key does not exist for the
    other task (so the settings table cannot list it), and the keys a mode does not read are left out."""
    for task, foreign in (("stretch-reach", "evaluate.episodes=7"), ("highway", "evaluate.trials=9")):
        with pytest.raises(C.ConfigError, match="unknown key"):
            C.apply_overrides(PR.make_config(task, "quick"), [foreign])
    sr = C.apply_overrides(PR.make_config("stretch-reach", "quick"), ["methods.vae.beta=2"])
    assert "methods.vae" in R.unused_keys(sr) and "evaluate.fixed_iterations" in R.unused_keys(sr)
    assert "methods.vae" not in R.settings_section(R.Run(Path("."), sr, {}, {}, {}, {}, {}, None, {}))
    hw = C.apply_overrides(PR.make_config("highway", "quick"), ["evaluate.max_steps=40"])
    assert "evaluate.max_steps" in R.settings_section(R.Run(Path("."), hw, {}, {}, {}, {}, {}, None, {}))


def test_result_figure_draws_few_trials_as_dots_with_intervals(tmp_path):
    eps = {"qvae_masked": _stretch_episodes(3, 6, 12), "beta_vae_unmasked": _stretch_episodes(0, 6, 20)}
    p = F.plot_result(eps, [0.2, 0.3, 0.4], tmp_path / "result.png", dpi=40, max_steps=20, max_iterations=20,
                      success_distance=0.02)
    assert p.stat().st_size > 0
    p = F.plot_latent_std({"qvae": np.linspace(0.21, 0.01, 30), "beta_vae": np.linspace(1.7, 0.3, 30)}, 0.15,
                          tmp_path / "latent.png", dpi=40)
    assert p.stat().st_size > 0


def test_minimal_realization_claim_counts_seeds_whose_active_dims_carry_the_minimum():
    from mqvae_jax.experiment.probes import carries_minimum
    from mqvae_jax.experiment.report_realization import realization_claim

    names = ["y", "z", "vy", "vz", "target_z", "object_dx"]
    minimal = {"minimal": ["y", "z", "vy", "vz", "target_z"], "dimension": 5}

    def seed(n_active, r2):
        return {"n_active": n_active, "active": {"mlp": r2, "linear": r2}, "all": {"mlp": r2, "linear": r2}}

    good = seed(6, [0.95, 0.99, 0.92, 0.97, 0.91, -0.1])  # object_dx is not needed
    too_many = seed(8, [0.95, 0.99, 0.92, 0.97, 0.91, 0.5])
    misses_target = seed(5, [0.95, 0.99, 0.92, 0.97, 0.6, 0.0])
    assert carries_minimum(good, names, minimal["minimal"])
    assert not carries_minimum(too_many, names, minimal["minimal"])
    assert not carries_minimum(misses_target, names, minimal["minimal"])
    probe = lambda seeds: {"qvae": {"probe": {"names": names, "seeds": seeds, "median": seeds[0]}}}  # noqa: E731
    assert realization_claim(probe([good] * 25), minimal).verdict == "holds"
    assert realization_claim(probe([misses_target] * 25), minimal).verdict == "does not hold"
    assert realization_claim(probe([good, misses_target]), minimal).verdict == "not measured at this scale"
    assert realization_claim({}, minimal).verdict == "not measured at this scale"


def test_with_calibrate_the_iteration_claim_reads_the_budgeted_calibration_episodes_only():
    # the later episodes ran every policy at one given count: were they read, the ratio would be 1
    def eps(cal_iters, fixed_iters):
        cal = [{**e, "calibration": True} for e in _highway_episodes([50, 48, 50], cal_iters)]
        return cal + _highway_episodes([50] * 20, fixed_iters)

    episodes = {"qvae_masked": eps(4, 3), "qvae_unmasked": eps(2, 3)}
    c = next(c for c in R.claims(_run("highway", episodes, mode="calibrate"))
             if c.claim.startswith("iterations gained"))
    assert c.verdict == CL.HOLDS and "calibration" in c.why and c.ours.count("18 trials") == 2, c.ours  # 3 x 2 x 3
    budget = next(c for c in R.claims(_run("highway", episodes)) if c.claim.startswith("iterations gained"))
    assert budget.ours.count("138 trials") == 2 and budget.verdict == CL.HOLDS  # 3 x 2 x 23


def test_the_report_names_the_command_of_each_stage_when_they_differ():
    cfg = PR.make_config("highway", "quick")
    env = {"node": "n", "machine": "x86_64", "cpus": 2, "jax": "0", "backend": "cpu", "devices": ["cpu:0"],
           "python": "3"}
    rec = {"wall_s": 1.0, "config_hash": "h", "command": "mqvae run highway --preset quick --out R", "environment": env}
    stages = {"collect": rec, "train-vae": rec, "evaluate": {**rec, "command": "mqvae run ... --stages evaluate"}}
    text = R.stages_section(R.Run(Path("."), cfg, stages, {}, {}, {}, {}, None, {}))
    assert "- collect, train-vae: `mqvae run highway --preset quick --out R`" in text
    assert "- evaluate: `mqvae run ... --stages evaluate`" in text
    one = R.stages_section(R.Run(Path("."), cfg, {"collect": rec}, {}, {}, {}, {}, None, {}))
    assert "Command: `mqvae run highway --preset quick --out R`" in one


def test_with_calibrate_the_iteration_table_and_figure_show_the_calibration_steps(tmp_path):
    def stats(hist):
        its = [int(k) for k, v in hist.items() for _ in range(v)]
        return {"steps": len(its), "min": min(its), "median": float(np.median(its)), "max": max(its),
                "histogram": hist}

    run = _run("highway", {"qvae_masked": [{**e, "calibration": i < 2} for i, e in
                                           enumerate(_highway_episodes([50, 48, 50, 50], 4))]}, mode="calibrate")
    run.ev["combos"] = {"qvae_masked": {"episodes": 4, "iterations_per_step": stats({"3": 100}),
                                        "calibration": {"iterations_per_step": stats({"4": 90, "5": 8})}}}
    table = R._iteration_table(run)
    assert "calibration" in table and "4: 90, 5: 8" in table and "3: 100" not in table
    p = F.plot_ctrl(run.episodes, tmp_path / "ctrl.png", dpi=40, max_steps=50, max_iterations=10,
                    calibration_only=True)
    assert p.stat().st_size > 0


def test_report_names_each_machine_of_a_run_split_over_two_and_the_scaled_budget():
    # a run whose training ran on a GPU host and whose evaluation ran on a CPU one must say so,
    # and a budget scaled by evaluate.budget_scale is the one the iterations were counted in
    from types import SimpleNamespace

    def rec(node, backend, cmd):
        return {"environment": {"node": node, "machine": "x86_64", "cpus": 16 if backend == "gpu" else 2,
                                "jax": "0.0", "backend": backend, "devices": [backend], "python": "3.12"},
                "command": cmd, "wall_s": 1.0, "config_hash": "h"}

    gpu = rec("g", "gpu", "/home/u/mqvae_jax/__main__.py run stretch-reach --out r")
    cpu = rec("c", "cpu", "mqvae run stretch-reach --out r --stages evaluate")
    md = R.stages_section(SimpleNamespace(stages={"collect": gpu, "train-vae": gpu, "evaluate": cpu}))
    assert "- collect, train-vae: g (x86_64, 16 CPUs)" in md and "- evaluate: c (x86_64, 2 CPUs)" in md
    assert "`mqvae run stretch-reach --out r`" in md and "/home/u" not in md
    one = R.stages_section(SimpleNamespace(stages={"collect": gpu, "train-vae": gpu}))
    assert "Machine: g (x86_64, 16 CPUs)" in one
    ev = {"budget_s": 0.56, "budget_scale": 0.1, "planner_budget_s": 0.056}
    assert R._mode_words(ev).startswith("as many as fit the 0.056 s budget (0.56 s x budget_scale 0.1)")
    assert R._mode_words({"budget_s": 0.56, "budget_scale": 1.0}).startswith("as many as fit the 0.56 s budget (")


def test_the_papers_minimal_realization_count_is_quoted_only_for_the_task_it_was_given_for():
    """Sec. exp gives 5 factors in theory for stretch-reach and no count for highway: the report
    must not put the stretch-reach count beside a highway run's measured minimum."""
    from types import SimpleNamespace

    from mqvae_jax.experiment.report_realization import paper_minimal

    stretch = paper_minimal(SimpleNamespace(cfg=PR.make_config("stretch-reach", "tiny")))
    highway = paper_minimal(SimpleNamespace(cfg=PR.make_config("highway", "tiny")))
    assert stretch.startswith("5 in theory")
    assert "5" not in highway and highway == "none given for this task"


def test_the_control_table_gives_intervals_over_vae_seeds_of_steps_reward_and_budgeted_iterations(tmp_path):
    """Steps and reward over every episode; iterations, with calibrate, over the budgeted
    calibration episodes only (the others ran a given count); each interval is the t interval over
    the VAE seeds' means (each the mean of its world models' means), not over the episodes."""
    from mqvae_jax.experiment import stats as ST

    eps = []
    for s, (steps, reward, its) in enumerate([(50, 10, 4.0), (30, 20, 3.0), (40, 30, 5.0)]):
        for w in range(2):
            eps += [{"seed": 0, "steps": steps + w, "success": steps >= 50, "total_reward": reward + w,
                     "mean_iterations": its + w, "calibration": True, "vae_seed": s, "world_seed": w},
                    {"seed": 1, "steps": steps + w, "success": False, "total_reward": reward + w,
                     "mean_iterations": 9.0, "calibration": False, "vae_seed": s, "world_seed": w}]
    run = _run("highway", {"qvae_masked": eps}, mode="calibrate")
    run.ev.update(mode="native (cpu)", backend="cpu")
    run.ev["combos"] = {"qvae_masked": {"episodes": 12, "successes": 4, "mean_steps": 40.5, "mean_total_reward": 20.5,
                                        "mean_iterations": 6.0}}
    text = R.control_section(run, R.Figures(tmp_path, 40), {})
    row = next(ln for ln in text.splitlines() if ln.startswith("| q-VAE w/ mask"))
    for seed_means in ([50.5, 30.5, 40.5], [10.5, 20.5, 30.5], [4.5, 3.5, 5.5]):
        m, lo, hi = ST.mean_interval(seed_means)
        assert f"{R._fmt(m)} [{R._fmt(lo)}, {R._fmt(hi)}]" in row, row
    assert "| 3 x 2 |" in row and "budgeted calibration episodes" in text
    # records without the value: the summary's mean alone
    run.episodes = {"qvae_masked": [{k: v for k, v in e.items() if k != "total_reward"} for e in eps]}
    row = next(ln for ln in R.control_section(run, R.Figures(tmp_path, 40), {}).splitlines()
               if ln.startswith("| q-VAE w/ mask"))
    assert "| 20.5 |" in row


def test_the_world_section_lists_a_combo_whose_median_vae_has_no_mask_as_not_trained_with_its_other_seeds(tmp_path):
    """With several VAE seeds in the closed loop, a combination can have world models on some seeds
    but none on the median VAE (its mask is empty): the size and NLL tables skip it, the text says
    so and counts the other seeds."""
    cfg = PR.make_config("highway", "tiny")
    trained = {"state_dim": 3, "io": {"dynamics": {"io": 10}, "reward": {"io": 5}},
               "params": {"dynamics": 100, "reward": 20, "total": 120},
               "test_nll_dyn_mean": 1.0, "test_nll_dyn_max": 2.0, "test_nll_rew_mean": 0.5, "test_nll_rew_max": 0.7}
    why = "no active latent dimension"
    skipped = {"skipped": why, "vae_units": [{"vae_seed": 2000, "skipped": why}, {"vae_seed": 2001, "state_dim": 3},
                                             {"vae_seed": 2002, "state_dim": 2}]}
    stages = {"train-world": {"summary": {"qvae_masked": {"skipped": why, "vae_units": 3}}}}
    run = Run(tmp_path, cfg, stages, {}, {}, {"beta_vae_unmasked": trained, "qvae_masked": skipped}, {}, None, {})

    class NoFigures:
        missing: list = []

        def __call__(self, *args, **kwargs):
            return None

    summary = {}
    md = R.world_section(run, NoFigures(), summary)
    assert f"Not trained: q-VAE w/ mask ({why} on the median VAE; trained on 2 other VAE seed(s))." in md
    assert list(summary["world_params"]) == ["beta_vae_unmasked"]
    assert "| β-VAE w/o mask | 3 |" in md
