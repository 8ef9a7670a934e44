"""The task interface (envs/task.py): a task written against it alone runs the whole pipeline,
and the experiment layer never names a task."""

import ast
import json
from pathlib import Path

import pytest

from envs import registry
from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import pipeline as P
from mqvae_jax.experiment import presets as PR

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def dot_task():
    from toy_task import DotTask  # tests/ is on sys.path

    registry.register("dot", DotTask)
    yield registry.get_task("dot")
    registry.unregister("dot")


@pytest.mark.slow
def test_a_registered_toy_task_runs_the_tiny_pipeline_end_to_end(dot_task, tmp_path):
    out = tmp_path / "run"
    assert P.run_main(["dot", "--preset", "tiny", "--out", str(out), "--no-progress"]) == 0
    for stage in C.STAGES:
        assert (out / stage / "stage.json").is_file(), stage
    ep = json.loads((out / "evaluate" / "qvae_masked" / "episodes.json").read_text())["records"]
    cfg = PR.make_config("dot", "tiny")
    assert len(ep) == cfg.evaluate.episodes * cfg.world.num_seeds
    assert all(1 <= r["steps"] <= cfg.evaluate.max_steps for r in ep)
    md = (out / "report" / "report.md").read_text()
    assert "control: q-VAE w/ mask reaches the goal more often than β-VAE w/o mask" in md
    # the toy's true factors were probed against the latent dims
    probe = json.loads((out / "analyze" / "qvae" / "analysis.json").read_text())["probe"]
    assert probe["names"] == list(dot_task.factors)


def test_a_tasks_config_holds_its_own_keys_and_its_action_box(dot_task):
    cfg = C.validate(PR.make_config("dot", "tiny"))
    assert (cfg.evaluate.action_dim, cfg.evaluate.action_low, cfg.evaluate.action_high) == (2, (-1.0, -1.0), (1.0, 1.0))
    assert C.apply_overrides(cfg, ["collect.episode_length=3"]).collect.episode_length == 3
    for foreign in ("collect.explore_prob=0.1", "evaluate.trials=3", "collect.workers=2"):
        with pytest.raises(C.ConfigError, match="unknown key"):
            C.apply_overrides(cfg, [foreign])
    with pytest.raises(C.ConfigError) as e:  # the planner's box must be the task's action
        C.validate(C.apply_overrides(cfg, ["evaluate.action_dim=3"]))
    assert e.value.key.startswith("evaluate.action_") and "action_dim" in str(e.value)
    with pytest.raises(C.ConfigError) as e:
        C.validate(C.apply_overrides(cfg, ["evaluate.action_dim=3", "evaluate.action_low=-1",
                                           "evaluate.action_high=1", "evaluate.init_std=0.5"]))
    assert e.value.key == "evaluate.action_dim" and "the task's action size 2" in str(e.value)


def test_an_unknown_task_is_named_with_the_known_ones():
    with pytest.raises(C.ConfigError) as e:
        PR.make_config("cartpole", "tiny")
    assert e.value.key == "task" and "stretch-reach" in str(e.value) and "highway" in str(e.value)


def _literals(path: Path) -> list[tuple[int, str]]:
    """String constants of a module that are not docstrings."""
    tree = ast.parse(path.read_text())
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
            and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    return [(n.lineno, n.value) for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs]


def test_the_experiment_layer_names_no_task():
    """No ``task == ...`` branch and no task name in mqvae_jax/: everything a task decides comes
    from its :class:`envs.task.Task`."""
    names = set(registry.task_names())
    found = []
    for path in sorted((ROOT / "mqvae_jax").rglob("*.py")):
        text = path.read_text()
        found += [f"{path.relative_to(ROOT)}: task ==" for _ in range(text.count("task =="))]
        found += [f"{path.relative_to(ROOT)}:{ln}: {v!r}" for ln, v in _literals(path) if v in names]
    assert not found, found


def test_the_check_finds_a_planted_task_branch(tmp_path):
    planted = tmp_path / "m.py"
    planted.write_text('"""doc naming highway."""\nif cfg.task == "highway":\n    pass\n')
    assert _literals(planted) == [(2, "highway")]
