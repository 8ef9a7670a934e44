"""The experiment pipeline: stage skipping and --force (on stub stages, fast), the CLI's
config checks, and the whole pipeline end to end on tiny settings through the real stages."""

import json

import numpy as np
import pytest

from mqvae_jax.experiment import claims as CL, config as C
from mqvae_jax.experiment import presets as PR
from mqvae_jax.experiment import layout as L, pipeline as P, stages as S


# --------------------------------------------------------------------------- stub stages


@pytest.fixture
def stubs(monkeypatch):
    """Replace every stage by one that writes a file derived from its config and inputs and
    counts its calls: the bookkeeping is tested without training anything."""
    calls = {s: 0 for s in C.STAGES}

    def make(stage):
        def fn(ctx):
            calls[stage] += 1
            payload = {"stage": stage, "config": C.stage_config(ctx.cfg, stage)}
            # Read the upstream outputs, as a real stage would.
            for dep in P.STAGE_DEPS[stage]:
                payload[dep] = (ctx.path(dep) / "out.json").read_text()
            (ctx.dir / "out.json").write_text(json.dumps(payload, sort_keys=True))
            return {"n": calls[stage]}
        return fn

    monkeypatch.setattr(P, "STAGE_FUNCS", {s: make(s) for s in C.STAGES})
    monkeypatch.setattr(P, "STAGE_CHECKS", {})  # the stubs write none of the real outputs
    return calls


def _cfg(*overrides):
    return C.validate(C.apply_overrides(PR.make_config("stretch-reach", "tiny"), list(overrides)))


def test_first_run_runs_every_stage_and_records_it(tmp_path, stubs):
    res = P.run_pipeline(_cfg(), tmp_path, progress=False)
    assert all(not r.skipped for r in res.values())
    assert all(n == 1 for n in stubs.values())
    for s in C.STAGES:
        rec = json.loads((tmp_path / s / "stage.json").read_text())
        assert rec["config_hash"] == C.stage_hash(_cfg(), s)
        assert "out.json" in rec["outputs"] and len(rec["outputs"]["out.json"]["sha256"]) == 64
        assert set(rec["inputs"]) == set(P.STAGE_DEPS[s]) | set(P.OPTIONAL_DEPS.get(s, ()))
        assert not (tmp_path / s / "attempt.json").exists()
    saved = json.loads((tmp_path / "config.json").read_text())
    assert C.from_dict(saved["config"]) == _cfg()


def test_rerun_with_unchanged_config_skips_every_stage(tmp_path, stubs):
    P.run_pipeline(_cfg(), tmp_path, progress=False)
    res = P.run_pipeline(_cfg(), tmp_path, progress=False)
    assert all(r.skipped for r in res.values())
    assert all(n == 1 for n in stubs.values())


def test_force_all_reruns_every_stage(tmp_path, stubs):
    P.run_pipeline(_cfg(), tmp_path, progress=False)
    res = P.run_pipeline(_cfg(), tmp_path, progress=False, force=True)
    assert not any(r.skipped for r in res.values())
    assert all(n == 2 for n in stubs.values())


def test_force_one_stage_reruns_it_and_downstream_only_if_its_outputs_change(tmp_path, stubs):
    P.run_pipeline(_cfg(), tmp_path, progress=False)
    # Same config -> same output bytes -> same fingerprint: downstream stays valid.
    res = P.run_pipeline(_cfg(), tmp_path, progress=False, force=["analyze"])
    assert not res["analyze"].skipped and stubs["analyze"] == 2
    assert res["train-world"].skipped and res["collect"].skipped
    # A forced stage whose output changes invalidates everything downstream of it.
    P.STAGE_FUNCS["analyze"] = _writer("analyze", "different bytes")
    res = P.run_pipeline(_cfg(), tmp_path, progress=False, force=["analyze"])
    assert [s for s, r in res.items() if not r.skipped] == ["analyze", "train-world", "evaluate", "report"]


def _writer(stage, text):
    def fn(ctx):
        (ctx.dir / "out.json").write_text(text)
    return fn


def test_config_change_reruns_the_stages_that_read_it_and_their_downstream(tmp_path, stubs):
    P.run_pipeline(_cfg(), tmp_path, progress=False)
    res = P.run_pipeline(_cfg("world.epochs=4"), tmp_path, progress=False)
    assert [s for s, r in res.items() if not r.skipped] == ["train-world", "evaluate", "report"]
    res = P.run_pipeline(_cfg("world.epochs=4", "report.dpi=40"), tmp_path, progress=False)
    assert [s for s, r in res.items() if not r.skipped] == ["report"]


def test_missing_output_makes_a_stage_stale(tmp_path, stubs):
    P.run_pipeline(_cfg(), tmp_path, progress=False)
    (tmp_path / "train-world" / "out.json").unlink()
    assert P.stage_status(tmp_path, _cfg(), "train-world")[0] == "stale"
    res = P.run_pipeline(_cfg(), tmp_path, progress=False)
    assert not res["train-world"].skipped and res["analyze"].skipped


def test_stage_without_its_upstream_fails_naming_the_command(tmp_path, stubs):
    with pytest.raises(P.StageError, match="needs stage 'collect'.*mqvae collect"):
        P.run_stage("train-vae", _cfg(), tmp_path, progress=False)
    assert stubs["train-vae"] == 0


def test_interrupted_stage_keeps_its_folder_and_a_config_change_clears_it(tmp_path, stubs):
    P.run_pipeline(_cfg(), tmp_path, stages=["collect"], progress=False)
    seen = []

    def crash(ctx):
        seen.append(sorted(p.name for p in ctx.dir.iterdir()))
        (ctx.dir / "partial.ckpt").write_text("epoch 3")
        raise KeyboardInterrupt

    P.STAGE_FUNCS["train-vae"] = crash
    with pytest.raises(KeyboardInterrupt):
        P.run_stage("train-vae", _cfg(), tmp_path, progress=False)
    assert not (tmp_path / "train-vae" / "stage.json").exists()
    with pytest.raises(KeyboardInterrupt):
        P.run_stage("train-vae", _cfg(), tmp_path, progress=False)
    assert "partial.ckpt" in seen[1], "same config: the interrupted work is kept for resuming"
    with pytest.raises(KeyboardInterrupt):
        P.run_stage("train-vae", _cfg("train.epochs=2"), tmp_path, progress=False)
    assert "partial.ckpt" not in seen[2], "new config: the stage starts from an empty folder"


def test_cli_stage_subcommand_reuses_the_saved_config_and_honours_force(tmp_path, stubs):
    out = str(tmp_path)
    assert P.run_main(["stretch-reach", "--preset", "tiny", "--out", out, "--no-progress",
                       "--set", "world.epochs=2"]) == 0
    assert P.analyze_main(["--out", out, "--no-progress"]) == 0  # no TASK: OUT/config.json
    assert stubs["analyze"] == 1
    assert P.analyze_main(["--out", out, "--no-progress", "--force"]) == 0
    assert stubs["analyze"] == 2
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["config"]["world"]["epochs"] == 2
    assert P.run_main(["stretch-reach", "--preset", "tiny", "--out", out, "--no-progress",
                       "--set", "world.epochs=2", "--force", "report", "--force", "collect"]) == 0
    assert stubs["report"] == 2 and stubs["collect"] == 2 and stubs["train-vae"] == 1


@pytest.mark.parametrize("item, key", [("evaluate.budget_s=-1", "evaluate.budget_s"),
                                       ("methods.qvae.beta=1", "methods.qvae.beta"),
                                       ("train.epoch=3", "train.epoch")])
def test_cli_rejects_a_bad_config_before_any_work(tmp_path, stubs, capsys, item, key):
    rc = P.run_main(["stretch-reach", "--preset", "tiny", "--out", str(tmp_path / "run"), "--set", item])
    assert rc == 2
    assert key in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    assert sum(stubs.values()) == 0


def test_window_starts_stay_inside_one_episode():
    split = {"episode": np.array([0, 0, 0, 1, 1, 1, 1, 2], np.int32),
             "step": np.array([0, 1, 2, 0, 1, 2, 3, 0], np.int32)}
    assert S.window_starts(split, 2).tolist() == [0, 1, 3, 4, 5]
    assert S.window_starts(split, 3).tolist() == [0, 3, 4]


def test_a_highway_record_is_put_in_the_pipelines_vocabulary_by_its_task():
    from envs.highway.task import normalize

    hw = normalize({"steps": 4, "reward": 2.0, "survived": False, "iterations": [3, 5]})
    assert (hw["total_reward"], hw["mean_reward"], hw["mean_iterations"], hw["success"]) == (2.0, 0.5, 4.0, False)
    assert normalize({"steps": 200, "reward": 9.0, "survived": True, "iterations": []})["mean_iterations"] is None


def test_budget_scale_sets_the_planners_budget_and_iterations_per_step_are_summarised():
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["evaluate.budget_s=0.56",
                                                                      "evaluate.budget_scale=0.25"])
    assert S.planner_budget_s(cfg) == pytest.approx(0.14)
    recs = [{"steps": 2, "total_reward": 0.0, "mean_reward": 0.0, "success": True, "iterations": [3, 5],
             "mean_iterations": 4.0},
            {"steps": 1, "total_reward": 0.0, "mean_reward": 0.0, "success": False, "iterations": [2],
             "mean_iterations": 2.0}]
    summ = S.episode_summary(recs)
    # per step over all episodes (mean of 3, 5, 2), not the mean of the per-episode means
    it = summ["iterations_per_step"]
    assert (it["mean"], it["min"], it["max"], it["steps"]) == (pytest.approx(10 / 3), 2, 5, 3)
    assert summ["mean_iterations"] == pytest.approx(3.0)


# --------------------------------------------------------------------------- end to end


EXPECTED_FIGURES = {"spectra", "factor_corr", "learn", "recon_img", "recon_vec", "sparse", "latent", "world_nll", "pred_img", "pred_vec",
                    "reward", "result"}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_run")
    rc = P.run_main(["stretch-reach", "--preset", "tiny", "--out", str(out), "--no-progress"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_tiny_pipeline_produces_every_artifact_and_figure(tiny_run):
    cfg = PR.make_config("stretch-reach", "tiny")
    for s in C.STAGES:
        assert P.stage_status(tiny_run, cfg, s)[0] == "done", s
    from mqvae_jax.core.data import load_dataset

    splits, meta = load_dataset(tiny_run / "collect" / "dataset")
    assert splits["train"]["vec"].shape[1] == 4
    for m in cfg.train.methods:
        a = json.loads((tiny_run / "analyze" / m / "analysis.json").read_text())
        std = np.asarray(a["std"])
        assert a["mask"] == (std > cfg.analyze.threshold).tolist()
        assert a["n_active"] == int(np.sum(a["mask"])) and len(std) == cfg.train.latent_dim
        assert 0.0 <= a["hoyer"]["train"] <= 1.0
        # what the dims hold: every seed probed against the dataset's true state
        pr = a["probe"]
        assert pr["names"] == ["y", "z", "vy", "vz", "target_z", "object_dx"]
        assert [r["seed"] for r in pr["seeds"]] == json.loads((tiny_run / "train-vae" / m / "summary.json").read_text())["seeds"]
        assert all(len(r["active"]["mlp"]) == len(pr["names"]) and r["n_active"] == len(r["active_dims"])
                   for r in pr["seeds"])
        assert len(pr["corr"]) == cfg.train.latent_dim and len(pr["corr"][0]) == len(pr["names"])
        with np.load(tiny_run / "analyze" / m / "latents.npz") as f:
            assert f["test_z_mean"].shape == (splits["test"]["img"].shape[0], cfg.train.latent_dim)
    for m, k in cfg.combos():
        s = json.loads((tiny_run / "train-world" / L.world_name(m, k) / "summary.json").read_text())
        if k == "masked":
            mask = json.loads((tiny_run / "analyze" / m / "analysis.json").read_text())["mask"]
            assert s["state_dim"] == sum(mask)
        else:
            assert s["state_dim"] == cfg.train.latent_dim
        # Every world-model seed is its own model and runs every trial.
        n_ws = cfg.world.num_seeds
        assert n_ws >= 2 and [w["seed_index"] for w in s["world_seeds"]] == list(range(n_ws))
        folder = tiny_run / "train-world" / L.world_name(m, k)
        with np.load(folder / "world_model.npz") as f0, np.load(L.world_seed_dir(folder, 1) / "world_model.npz") as f1:
            assert any(not np.array_equal(f0[key], f1[key]) for key in f0.files if f0[key].dtype.kind == "f")
        ep = json.loads((tiny_run / "evaluate" / L.world_name(m, k) / "episodes.json").read_text())["records"]
        assert len(ep) == len(cfg.evaluate.target_heights) * cfg.evaluate.trials * n_ws
        assert sorted({r["world_seed"] for r in ep}) == list(range(n_ws))
        assert all(1 <= r["steps"] <= cfg.evaluate.max_steps and r["mean_iterations"] >= 1 for r in ep)
    ev = json.loads((tiny_run / "evaluate" / "summary.json").read_text())
    assert ev["mode"].startswith("native") and ev["budget_s"] == cfg.evaluate.budget_s
    for name, c in ev["combos"].items():
        assert c["world_seeds"] == cfg.world.num_seeds and len(c["per_world_seed"]) == c["world_seeds"]
        assert sum(p["episodes"] for p in c["per_world_seed"]) == c["episodes"]
    figs = {p.stem for p in (tiny_run / "report" / "figures").glob("*.png")}
    assert EXPECTED_FIGURES <= figs, EXPECTED_FIGURES - figs
    md = (tiny_run / "report" / "report.md").read_text()
    for name in EXPECTED_FIGURES:
        assert f"figures/{name}.png" in md
    assert "not** at the paper's scale" in md and "This run beside the paper" in md
    assert "success rate per VAE seed (one VAE: per world model)" in md
    assert "Not produced" not in md
    # The report opens with the Claims table, one verdict per claim; final distances are shown.
    assert md.index("## Claims") < md.index("## Stages") < md.index("## Latent space")
    summary = json.loads((tiny_run / "report" / "summary.json").read_text())
    assert [c["claim"].split(":")[0] for c in summary["claims"]][:3] == [
        "sparsity", "q-VAE's active dims are a minimal realization", "reconstruction parity (image)"]
    assert all(c["verdict"] in CL.VERDICTS for c in summary["claims"])
    assert "final distance per trial [m]" in md and "as many as fit the 5.0 s budget" in md
    assert "| evaluate.episodes |" not in md, "stretch-reach does not read evaluate.episodes"


@pytest.mark.slow
def test_tiny_pipeline_writes_tensorboard_event_files_with_the_metrics(tiny_run):
    from mqvae_jax.core.events import read_scalars
    from mqvae_jax.vae.train import read_metrics

    cfg = PR.make_config("stretch-reach", "tiny")
    for m in cfg.train.methods:
        rows = read_metrics(tiny_run / "train-vae" / m)
        for seed in sorted({r["seed"] for r in rows}):
            got = read_scalars(tiny_run / "train-vae" / m / "tensorboard" / f"seed_{seed}")
            for key, tag in (("img_mse", "val/img_mse"), ("hoyer", "val/hoyer"), ("train_loss", "train/loss")):
                want = [(r["epoch"], r[key]) for r in rows if r["seed"] == seed]
                assert [s for s, _ in got[tag]] == [e for e, _ in want]
                np.testing.assert_allclose([v for _, v in got[tag]], [v for _, v in want], rtol=1e-6)
    folder = tiny_run / "train-world" / "qvae_masked"
    hist = json.loads((folder / "history.json").read_text())
    got = read_scalars(folder / "tensorboard")
    np.testing.assert_allclose([v for _, v in got["val/nll_dyn"]], hist["val_dyn"], rtol=1e-6)
    assert [s for s, _ in got["train/nll_rew"]] == list(range(1, len(hist["train_rew"]) + 1))


def _timeless(records):
    return [{k: v for k, v in r.items() if k not in ("seconds", "wall_s", "plan_elapsed_s")} for r in records]


@pytest.mark.slow
def test_fixed_iterations_repeat_exactly_and_a_replay_reproduces_the_budgeted_run(tiny_run, tmp_path):
    import shutil

    def evaluate(name, *sets):
        dst = tmp_path / name
        shutil.copytree(tiny_run, dst)
        cfg = _cfg("evaluate.combos=qvae:masked", *sets)
        P.run_stage("evaluate", cfg, dst, progress=False)
        return dst, json.loads((dst / "evaluate" / "qvae_masked" / "episodes.json").read_text())["records"]

    fixed = ("evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=1")
    a_dir, a = evaluate("fixed_a", *fixed)
    _, b = evaluate("fixed_b", *fixed)
    assert all(r["iterations"] == [1] * r["steps"] for r in a)
    assert _timeless(a) == _timeless(b)
    ev = json.loads((a_dir / "evaluate" / "summary.json").read_text())
    assert ev["iterations_mode"] == "fixed" and ev["combos"]["qvae_masked"]["iterations_per_step"]["histogram"] == {
        "1": sum(r["steps"] for r in a)}
    P.run_stage("report", _cfg("evaluate.combos=qvae:masked", *fixed), a_dir, progress=False)
    assert "fixed at 1 (`evaluate.iterations_mode=fixed`" in (a_dir / "report" / "report.md").read_text()
    _, c = evaluate("replay", "evaluate.iterations_mode=replay", f"evaluate.replay_from={tiny_run}")
    budgeted = json.loads((tiny_run / "evaluate" / "qvae_masked" / "episodes.json").read_text())["records"]
    assert _timeless(c) == _timeless(budgeted)


@pytest.mark.slow
def test_tiny_pipeline_rerun_skips_and_forced_report_reruns(tiny_run):
    before = {s: json.loads((tiny_run / s / "stage.json").read_text())["finished"] for s in C.STAGES}
    assert P.run_main(["stretch-reach", "--preset", "tiny", "--out", str(tiny_run), "--no-progress"]) == 0
    after = {s: json.loads((tiny_run / s / "stage.json").read_text())["finished"] for s in C.STAGES}
    assert before == after
    assert P.report_main(["--out", str(tiny_run), "--no-progress", "--force"]) == 0
    rec = json.loads((tiny_run / "report" / "stage.json").read_text())
    assert rec["finished"] > before["report"]
    # A changed world-model setting makes exactly train-world and what follows it stale.
    cfg = C.apply_overrides(PR.make_config("stretch-reach", "tiny"), ["world.epochs=1"])
    status = {s: P.stage_status(tiny_run, cfg, s)[0] for s in C.STAGES}
    assert status == {"collect": "done", "train-vae": "done", "analyze": "done", "train-world": "stale",
                      "evaluate": "done", "report": "stale"}


def test_reward_landscape_reports_the_true_reward_at_rest_and_the_world_models_prediction(tiny_run, monkeypatch):
    """scripts/reward_landscape.py on a finished run: the true column is -(e + 0.3 v) of the tip at
    rest (v = 0, y on the target's line, so e = |z - (h + 0.02)|), the predicted one is finite."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "reward_landscape.py"
    monkeypatch.syspath_prepend(str(path.parent))  # as when it runs as a script: its helpers beside it
    spec = importlib.util.spec_from_file_location("reward_landscape", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    arm_z = (0.05, 0.23, 0.42)
    res = mod.landscape(tiny_run, "qvae", "masked", heights=(0.2, 0.4), arm_z=arm_z)
    for h, t in res["targets"].items():
        assert np.allclose(t["true"], [-abs(z - (float(h) + 0.02)) for z in arm_z], atol=2e-3), (h, t["true"])
        assert t["best_true_z"] == min(arm_z, key=lambda z: abs(z - float(h) - 0.02))
        assert np.all(np.isfinite(t["pred"]))


def test_planning_gap_replays_the_evaluations_episodes_and_splits_steps_by_outcome(tiny_run):
    """scripts/planning_gap.py: its episodes are the evaluation's (same keys, same fixed
    iteration counts: the same rewards step for step, its extra encodes and model calls leave
    the planner untouched); the summary's gap is predicted - true, and its success / failure
    parts partition the steps."""
    import importlib.util
    from pathlib import Path

    from envs.stretch_reach import evaluate as stretch_evaluate
    from envs.stretch_reach.env import StretchReach
    from mqvae_jax.experiment.config import load_config, run_seed
    from mqvae_jax.experiment.evaluation import StepIterations, make_policy

    path = Path(__file__).resolve().parents[1] / "scripts" / "planning_gap.py"
    spec = importlib.util.spec_from_file_location("planning_gap", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = mod.episode_gaps(tiny_run, "qvae", "unmasked", 0, trials=1, iterations=2, heights=(0.3,))
    cfg = load_config(tiny_run / "config.json")
    policy = StepIterations(make_policy(cfg, tiny_run, "qvae", "unmasked"), lambda ep, t: 2)
    rec = stretch_evaluate(policy, target_heights=(0.3,), trials=1, seed=run_seed(cfg, "evaluate"), progress=False,
                           env=StretchReach(max_steps=cfg.evaluate.max_steps, **cfg.collect.env_options()))[0]
    assert [r["reward"] for r in rows] == pytest.approx(rec["rewards"], abs=1e-6)
    assert all(r["success"] == rec["success"] for r in rows) and all(r["latent_err2"] >= 0 for r in rows)
    summ = mod.summarize(rows)
    assert summ["all"]["gap"] == pytest.approx(np.mean([r["predicted"] - r["true"] for r in rows]), abs=1e-9)
    assert summ["episodes"] == 1 and summ["successes"] == int(rec["success"])
    # a made-up second episode that failed: the parts split the steps by their episode's outcome
    other = [{**r, "trial": 1, "success": not r["success"], "predicted": r["predicted"] + 1.0} for r in rows]
    both = mod.summarize(rows + other)
    assert both["success"]["steps"] + both["failure"]["steps"] == both["all"]["steps"] == 2 * len(rows)
    assert both["episodes"] == 2 and both["successes"] == 1
    ref = mod.test_split_errors(tiny_run, "qvae", mod.load_world(tiny_run, "qvae", "unmasked", 0))
    assert ref["reward_rmse"] >= abs(ref["reward_bias"]) and ref["latent_err"] >= 0


def test_latent_grid_probe_pairs_every_arm_height_with_every_object_height(tiny_run, monkeypatch):
    """scripts/latent_grid_probe.py: row i * H + j of the grid is arm height i with object height j,
    and on a finished run every probe score and both variances are finite."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "latent_grid_probe.py"
    monkeypatch.syspath_prepend(str(path.parent))  # as when it runs as a script: its helpers beside it
    spec = importlib.util.spec_from_file_location("latent_grid_probe", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    zs, hs = (0.05, 0.25, 0.45), (0.2, 0.4)
    g = mod.grid_states(0.935, zs, hs)
    assert g.shape == (6, 3) and np.all(g[:, 0] == 0.935)
    assert [tuple(r) for r in g[:, 1:]] == [(z, h) for z in zs for h in hs]
    res = mod.grid_probe(tiny_run, "qvae", arm_z=zs, heights=hs, mlp_steps=20)
    assert res["object_heights"] == list(hs) and res["arm_z"] == list(zs)
    for v in res["probe"].values():
        assert set(v["grid"]) == {"z", "target_z"} and all(np.isfinite(x) for x in v["grid"].values())
    assert res["variance"]["object"] >= 0 and res["variance"]["arm"] > 0


def test_an_ensemble_run_trains_members_per_seed_and_plans_over_them(tiny_run, tmp_path):
    """world.ensemble_size=2 on a finished run: train-world reruns (its config changed), each
    world-model file holds 2 members, and evaluate records the ensemble options it planned with."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    rc = P.run_main(["stretch-reach", "--preset", "tiny", "--out", str(out), "--no-progress", "--stages",
                     "train-world,evaluate", "--set", "world.ensemble_size=2", "--set", "evaluate.propagation=ts_inf",
                     "--set", "evaluate.disagreement_penalty=0.5"])
    assert rc == 0
    from mqvae_jax.world import load_world_model
    from mqvae_jax.world.ensemble import WorldEnsemble

    for f in (out / "train-world").rglob("world_model.npz"):
        wm = load_world_model(f)
        assert isinstance(wm, WorldEnsemble) and wm.size == 2, f
    summary = json.loads((out / "evaluate" / "summary.json").read_text())
    assert summary["ensemble"] == {"ensemble_size": 2, "propagation": "ts_inf", "disagreement_penalty": 0.5}


def test_vaes_and_world_models_trained_in_worker_processes_equal_those_trained_here(tiny_run, tmp_path):
    """train.workers / world.workers = 2 on the tiny run's dataset: the methods and the
    combinations train in spawned processes, and every VAE parameter and world-model file equals
    the one the tiny run (one process) wrote; the stages' config hashes do not change."""
    import shutil

    import jax

    from mqvae_jax import vae

    out = tmp_path / "run"
    out.mkdir()
    for s in ("collect", "config.json"):
        (shutil.copytree if (tiny_run / s).is_dir() else shutil.copy)(tiny_run / s, out / s)
    rc = P.run_main(["stretch-reach", "--preset", "tiny", "--out", str(out), "--no-progress", "--stages",
                     "collect,train-vae,analyze,train-world", "--set", "train.workers=2", "--set", "world.workers=2"])
    assert rc == 0
    for s in ("train-vae", "train-world"):
        assert (json.loads((out / s / "stage.json").read_text())["config_hash"]
                == json.loads((tiny_run / s / "stage.json").read_text())["config_hash"])
    for m in ("beta_vae", "qvae"):
        (_, a), (_, b) = vae.load_vae(tiny_run / "train-vae" / m), vae.load_vae(out / "train-vae" / m)
        assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))), m
    files = sorted(p.relative_to(tiny_run) for p in (tiny_run / "train-world").rglob("world_model.npz"))
    assert len(files) == 4 * 2  # 4 combinations x 2 world-model seeds
    for f in files:
        assert (tiny_run / f).read_bytes() == (out / f).read_bytes(), f


def test_recorded_command_names_the_program_not_a_local_path():
    # stage records and the reports made from them are committed: no checkout path in them
    assert P.command_line(["/home/u/src/mqvae_jax/__main__.py", "run", "x"]) == "mqvae run x"
    assert P.command_line(["/home/u/.venv/bin/mqvae", "train-vae", "--out", "r"]) == "mqvae train-vae --out r"
    assert P.command_line(["/home/u/src/scripts/bench_cem.py", "--quick"]) == "bench_cem.py --quick"
    assert P.command_line(["/usr/lib/python3/pytest/__main__.py"]) == "__main__.py"


@pytest.mark.slow
def test_several_vae_seeds_get_their_own_mask_world_models_and_closed_loop(tiny_run, tmp_path):
    """``evaluate.vae_seeds = 2``: analyze gives the second VAE seed its own latents and mask,
    train-world its own world models, every policy runs on both, each record names its VAE seed
    and world-model seed, and the report calls a comparison from 2 VAE seeds unmeasured. The trials
    run 2 at a time (stretch-reach's batched evaluation) with fixed counts, and equal the same
    trials run one at a time."""
    import shutil

    dst = tmp_path / "seeds"
    shutil.copytree(tiny_run, dst)
    sets = ("evaluate.vae_seeds=2", "evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=1")
    P.run_pipeline(_cfg(*sets, "evaluate.parallel_episodes=2"), dst, stages=["analyze", "train-world", "evaluate",
                                                                            "report"], progress=False)
    cfg = _cfg(*sets)
    for m in cfg.train.methods:
        summ = json.loads((dst / "train-vae" / m / "summary.json").read_text())
        units = json.loads((dst / "analyze" / m / "analysis.json").read_text())["closed_loop_seeds"]
        assert units[0] == summ["median_seed"] and sorted(units) == sorted(summ["seeds"])
        other = json.loads((L.vae_seed_dir(dst / "analyze" / m, units[1], units[0]) / "analysis.json").read_text())
        assert other["vae_seed"] == units[1] and len(other["mask"]) == cfg.train.latent_dim
    for m, k in cfg.combos():
        listing = json.loads((dst / "train-world" / L.world_name(m, k) / "summary.json").read_text())["vae_units"]
        assert [u["vae_seed"] for u in listing][0] == json.loads(
            (dst / "train-vae" / m / "summary.json").read_text())["median_seed"]
        ep = json.loads((dst / "evaluate" / L.world_name(m, k) / "episodes.json").read_text())["records"]
        per_unit = len(cfg.evaluate.target_heights) * cfg.evaluate.trials
        assert sorted({(r["vae_seed"], r["world_seed"]) for r in ep}) == sorted(
            (u["vae_seed"], w["seed_index"]) for u in listing for w in u["world_seeds"])
        assert len(ep) == per_unit * sum(len(u["world_seeds"]) for u in listing)
    md = (dst / "report" / "report.md").read_text()
    assert "2 VAE seeds per method; needs 3" in md and "paper's protocol (median VAE)" in md
    # the batched trials are the serial ones (same reset keys, same plans per slot)
    serial = tmp_path / "serial"
    shutil.copytree(dst, serial)
    P.run_stage("evaluate", cfg, serial, force=True, progress=False)
    for m, k in cfg.combos():
        a = json.loads((dst / "evaluate" / L.world_name(m, k) / "episodes.json").read_text())["records"]
        b = json.loads((serial / "evaluate" / L.world_name(m, k) / "episodes.json").read_text())["records"]
        assert [(r["vae_seed"], r["world_seed"], r["target_z"], r["trial"], r["steps"], r["success"]) for r in a] == \
            [(r["vae_seed"], r["world_seed"], r["target_z"], r["trial"], r["steps"], r["success"]) for r in b]
        np.testing.assert_allclose([r["final_distance"] for r in a], [r["final_distance"] for r in b], atol=1e-4)
