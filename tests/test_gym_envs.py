"""The tasks as gymnasium and brax environments: module-prefixed ids that work in a fresh
interpreter, gymnasium's checker passing without warnings, observations inside the declared
spaces, one info structure from reset and step, docs/envs.md listing what the envs return, and
brax's episode wrapper counting each step once."""

import importlib.util
import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs.stretch_reach as sr

from _examples import example

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "envs.md"
HAS_HIGHWAY = importlib.util.find_spec("highway_env") is not None
needs_highway = pytest.mark.skipif(not HAS_HIGHWAY, reason="highway-env is not installed (pip install highway-env)")

# task -> (documented module-prefixed id, its entry point, small kwargs that keep episodes short)
ENVS = {
    "stretch-reach": ("envs.stretch_reach:mqvae/StretchReach-v0", "envs.stretch_reach.gym_wrapper:StretchReachGym",
                      {"max_steps": 3}),
    "highway": ("envs.highway:mqvae/Highway-v0", "envs.highway.gym_wrapper:HighwayGym",
                {"vehicles_count": 2, "max_steps": 3}),
}
TASKS = ["stretch-reach", pytest.param("highway", marks=needs_highway)]

# Run in a child interpreter: nothing of envs is imported before gymnasium.make, and any warning
# (gymnasium's "Overriding environment ... already in registry" among them) is an error.
FRESH = """
import importlib, json, sys, warnings
warnings.simplefilter("error")
import gymnasium
env_id, kwargs = sys.argv[1], json.loads(sys.argv[2])
assert not [m for m in sys.modules if m == "envs" or m.startswith("envs.")], "not a fresh interpreter"
env = gymnasium.make(env_id, **kwargs)
obs, info = env.reset(seed=0)
assert env.observation_space.contains(obs)
obs, *_ = env.step(env.action_space.sample())
assert env.observation_space.contains(obs)
module = env_id.partition(":")[0]
importlib.reload(sys.modules[module])  # the registering module imported a second time
again = gymnasium.make(env_id, **kwargs)  # the id still resolves to the same env
print(json.dumps({"id": again.spec.id, "entry_point": gymnasium.spec(again.spec.id).entry_point,
                  "imported": sorted(m for m in sys.modules if m.startswith("envs."))}))
"""


def _run_fresh(args, tmp_path):
    """``python -c`` from an empty folder (so only the installed or PYTHONPATH'd ``envs`` is found)."""
    path = [str(ROOT), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    proc = subprocess.run([sys.executable, "-c", *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout


@pytest.mark.parametrize("task", TASKS)
def test_module_prefixed_id_makes_the_env_in_a_fresh_interpreter_and_reimport_is_silent(task, tmp_path):
    env_id, entry_point, kwargs = ENVS[task]
    out = json.loads(_run_fresh([FRESH, env_id, json.dumps(kwargs)], tmp_path).strip().splitlines()[-1])
    assert out["id"] == env_id.partition(":")[2]
    assert out["entry_point"] == entry_point
    assert env_id.partition(":")[0] in out["imported"]


def _checked(env_id, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        env = gymnasium.make(env_id, **kwargs)
        check_env(env.unwrapped)  # render checks included: neither env needs a display
        # make() adds gymnasium's passive checker: a reset and a step through it warn on nothing either
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
    return env


def test_stretch_reach_gym_id_passes_the_env_checker_with_bounded_spaces():
    env = _checked(ENVS["stretch-reach"][0])
    vec = env.observation_space["vec"]
    assert np.all(np.isfinite(vec.low)) and np.all(np.isfinite(vec.high))
    # the positions are bounded by the arm's joint ranges (the workspace plus 1 cm)
    np.testing.assert_allclose(vec.low[:2], [sr.Y_RANGE[0] - 0.01, sr.Z_RANGE[0] - 0.01], atol=1e-6)
    np.testing.assert_allclose(vec.high[:2], [sr.Y_RANGE[1] + 0.01, sr.Z_RANGE[1] + 0.01], atol=1e-6)
    env.close()


@needs_highway
def test_highway_gym_id_passes_the_env_checker():
    env = _checked(ENVS["highway"][0], vehicles_count=2, max_steps=5)
    assert np.all(np.isfinite(env.observation_space["vec"].high))
    env.close()


@pytest.fixture(scope="module", params=TASKS)
def rollout(request):
    """Short episodes with sampled actions and the action space's corners, through every episode
    end: ``(task, env, [(kind, obs, info, action or None)])``."""
    env_id, _, kwargs = ENVS[request.param]
    env = gymnasium.make(env_id, **kwargs)
    env.action_space.seed(0)
    obs, info = env.reset(seed=0)
    records = [("reset", obs, info, None)]
    space = env.action_space
    actions = [space.low, space.high] + [space.sample() for _ in range(6)]
    for a in actions:
        obs, _, terminated, truncated, info = env.step(a)
        records.append(("step", obs, info, a))
        if terminated or truncated:
            obs, info = env.reset()
            records.append(("reset", obs, info, None))
    yield request.param, env, records
    env.close()


def test_reset_and_step_return_one_info_structure(rollout):
    task, _, records = rollout
    kinds = [k for k, *_ in records]
    assert kinds.count("reset") >= 2, f"{task}: no episode ended, so no reset after a step was seen"
    structure = {k: type(v) for k, v in records[0][2].items()}
    for kind, _, info, _ in records:
        assert {k: type(v) for k, v in info.items()} == structure, f"{task} {kind}: {info}"
    assert records[0][2]["steps"] == 0


def test_observations_and_actions_lie_in_the_declared_spaces(rollout):
    task, env, records = rollout
    obs_space = env.observation_space
    for kind, obs, _, action in records:
        assert obs_space.contains(obs), f"{task} {kind}: {obs['vec']}"
        for key, box in obs_space.spaces.items():  # exact dtype and shape, not only castable
            assert obs[key].dtype == box.dtype and obs[key].shape == box.shape, (task, kind, key)
        if action is not None:
            assert env.action_space.contains(action)


def _doc_section(env_id: str) -> str:
    """The part of docs/envs.md under the heading that names the env's id."""
    sections = re.split(r"^## ", DOC.read_text(), flags=re.M)
    hits = [s for s in sections if env_id.partition(":")[2] in s.splitlines()[0]]
    assert len(hits) == 1, f"docs/envs.md: one '## ...' heading must name {env_id}"
    return hits[0]


def test_docs_list_the_module_prefixed_ids_and_every_key_the_envs_return(rollout):
    task, env, records = rollout
    env_id = ENVS[task][0]
    assert f"`{env_id}`" in DOC.read_text()
    section = _doc_section(env_id)
    for key in env.observation_space.spaces:
        assert f"observation `{key}" in section, f"docs/envs.md {task}: observation {key!r} undocumented"
    for key in records[0][2]:
        assert f"info `{key}`" in section, f"docs/envs.md {task}: info {key!r} undocumented"


@pytest.mark.slow
def test_the_documented_usage_example_runs_in_a_fresh_interpreter(tmp_path):
    """The README's gymnasium example, the same text as docs/envs.md's, run where nothing was imported."""
    text = example("envs")
    assert text == example("envs", "docs/envs.md"), "README.md and docs/envs.md show different env examples"
    _run_fresh([text + "\nassert s.obs['img'].shape == (8, 64, 64, 3) and s.done.shape == (8,)\n"], tmp_path)


def test_stretch_reach_vec_stays_inside_its_bounds_under_extreme_actions():
    base = sr.StretchReach(random_init_prob=1.0, max_steps=12)
    low, high = base.vec_bounds()

    def episode(key):
        s = base.reset(key)

        def body(s, k):  # bang-bang commands: the fastest the servos are ever asked to go
            s2 = base.step(s, jnp.sign(jax.random.uniform(k, (2,), minval=-1.0, maxval=1.0)))
            return s2, s2.obs["vec"]

        return jax.lax.scan(body, s, jax.random.split(key, 12))[1]

    vec = np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), 16))).reshape(-1, 4)
    assert np.all(vec >= low) and np.all(vec <= high)
    # the bounds are not vacuous: the velocities reach the servos' command range
    assert np.abs(vec[:, 3]).max() > 0.9 * high[3] / 2


@pytest.mark.skipif(not sr.HAS_BRAX, reason="brax not installed")
def test_brax_episode_wrapper_ends_episodes_at_the_configured_length():
    from brax.envs.base import State as BraxState
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

    env = VmapWrapper(EpisodeWrapper(sr.StretchReach(), 5, 1))
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    assert isinstance(state, BraxState)
    step = jax.jit(env.step)
    done = []
    for _ in range(6):
        state = step(state, jnp.zeros((2, 2)))  # no motion: no success, only the wrapper ends it
        done.append(np.asarray(state.done).tolist())
    assert done[:4] == [[0.0, 0.0]] * 4 and done[4] == [1.0, 1.0], done
    assert np.asarray(state.info["steps"]).tolist() == [6.0, 6.0]
    assert np.asarray(state.info[sr.STEP_KEY]).tolist() == [6, 6]
