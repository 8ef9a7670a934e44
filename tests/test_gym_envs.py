"""The tasks as gymnasium and brax environments: registered ids that pass gymnasium's checker
without warnings, bounded observation spaces, and brax's episode wrapper counting each step once."""

import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs.stretch_reach as sr


def _checked(env_id, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        env = gymnasium.make(env_id, **kwargs)
        check_env(env.unwrapped)
        # make() adds gymnasium's passive checker: a reset and a step through it warn on nothing either
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
    return env


def test_stretch_reach_gym_id_passes_the_env_checker_with_bounded_spaces():
    env = _checked("mqvae/StretchReach-v0")
    vec = env.observation_space["vec"]
    assert np.all(np.isfinite(vec.low)) and np.all(np.isfinite(vec.high))
    # the positions are bounded by the arm's joint ranges (the workspace plus 1 cm)
    np.testing.assert_allclose(vec.low[:2], [sr.Y_RANGE[0] - 0.01, sr.Z_RANGE[0] - 0.01], atol=1e-6)
    np.testing.assert_allclose(vec.high[:2], [sr.Y_RANGE[1] + 0.01, sr.Z_RANGE[1] + 0.01], atol=1e-6)
    env.close()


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


def test_highway_gym_id_passes_the_env_checker():
    pytest.importorskip("highway_env")
    import envs.highway  # noqa: F401 -- registers the id

    env = _checked("mqvae/Highway-v0", vehicles_count=2, max_steps=5)
    assert np.all(np.isfinite(env.observation_space["vec"].high))
    env.close()
