"""highway-env task: adapter, JAX kinematics vs highway-env, expert, collection, evaluation."""

import json

import numpy as np
import pytest

pytest.importorskip("highway_env")

from envs.highway import (  # noqa: E402
    ExpertPolicy, RandomPolicy, collect, episode_seed, evaluate, make_env, resize_frame, summarize,
)
from envs.highway import kinematics as K  # noqa: E402
from mqvae_jax.core.data import DatasetError, load_dataset  # noqa: E402

# Tolerances documented in docs/highway.md (measured errors are ~3e-5 m, float32 rounding)
EGO_TOL_M = 1e-3              # ego, 1 and 10 steps
OTHERS_1_TOL_M = 1e-3         # other cars keeping their lane decision, 1 step
OTHERS_10_MEAN_TOL_M = 0.05   # same, 10 steps, mean (a leader's new lane decision perturbs IDM)
REWARD_TOL = 1e-4


@pytest.fixture(scope="module")
def env():
    e = make_env(seed=0)
    yield e
    e.close()


def test_observation_shapes_and_dtypes(env):
    obs = env.reset(0)
    assert obs["img"].shape == (64, 64, 3) and obs["img"].dtype == np.uint8
    assert obs["vec"].shape == (2,) and obs["vec"].dtype == np.float32
    assert obs["img"].std() > 5, "rendered frame is blank (SDL_VIDEODRIVER=dummy gives black frames)"
    assert env.render_frame().shape == (150, 300, 3)
    obs2, r, term, trunc, info = env.step(np.array([0.0, 0.0]))
    assert obs2["img"].shape == (64, 64, 3) and obs2["img"].dtype == np.uint8
    assert obs2["vec"].dtype == np.float32 and isinstance(r, float) and 0.0 <= r <= 1.0
    assert not term and not trunc and set(info) >= {"crashed", "offroad"}
    # the velocity observation is highway-env's ego velocity
    np.testing.assert_allclose(obs2["vec"], env.env.vehicle.velocity, rtol=1e-6)


def test_resize_frame_contract():
    frame = np.random.default_rng(0).integers(0, 256, (150, 300, 3), dtype=np.uint8)
    out = resize_frame(frame)
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8
    flat = np.full((150, 300, 3), 77, np.uint8)
    assert np.all(resize_frame(flat) == 77)
    with pytest.raises(ValueError, match="frame: dtype"):
        resize_frame(frame.astype(np.float32))
    with pytest.raises(ValueError, match="frame: shape"):
        resize_frame(frame[..., :2])


def _roll(env, seed, n=15):
    obs = env.reset(seed)
    rng = np.random.default_rng(1)
    imgs, vecs, rews = [obs["img"]], [obs["vec"]], []
    for _ in range(n):
        obs, r, term, trunc, _ = env.step(rng.uniform(-0.2, 0.2, 2))
        imgs.append(obs["img"]); vecs.append(obs["vec"]); rews.append(r)
        if term or trunc:
            break
    return np.stack(imgs), np.stack(vecs), np.array(rews)


def test_same_seed_same_episode_across_instances_and_resets(env):
    other = make_env()
    a = _roll(env, 5)
    b = _roll(other, 5)
    _roll(env, 6)  # an unrelated episode in between must not leak into the next seeded one
    c = _roll(env, 5)
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    d = _roll(env, 7)
    assert not np.array_equal(a[0][0], d[0][0]), "different seeds gave the same scene"
    other.close()


def test_episode_seeds_are_distinct_and_checked():
    seeds = {episode_seed(0, p, i) for p in ("train", "val", "test", "eval") for i in range(50)}
    assert len(seeds) == 200
    assert episode_seed(3, "train", 4) == episode_seed(3, "train", 4)
    with pytest.raises(ValueError, match="purpose"):
        episode_seed(0, "bogus", 0)


def test_state_vector_roundtrip(env):
    env.reset(2)
    st = env.true_state()
    vec = K.to_vector(st)
    assert vec.shape == (K.state_size(10),)
    back = K.from_vector(vec)
    for k in ("ego_x", "y", "target_y", "valid", "crashed", "done"):
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(st, k)))
    with pytest.raises(ValueError, match="7 \\+ 9 N"):
        K.from_vector(vec[:-1])


def test_jax_kinematics_agrees_with_highway_env(env):
    r = K.validate_against_env(env, seed=0, steps=25, horizon=10)
    assert r["windows"] >= 5
    assert r["ego_1"]["max"] < EGO_TOL_M and r["ego_h"]["max"] < EGO_TOL_M
    assert r["others_1_lane_keeping"]["max"] < OTHERS_1_TOL_M
    assert r["others_h_lane_keeping"]["mean"] < OTHERS_10_MEAN_TOL_M
    assert r["reward_1_max_abs_error"] < REWARD_TOL


def test_model_predicts_the_collision_step(env):
    """Ego at 30 m/s closes on a 15 m/s car 20 m ahead: the model must crash at the env's step."""
    env.reset(0)
    hw = env.env
    ego = hw.vehicle
    car = [v for v in hw.road.vehicles if v is not ego][0]
    ego.heading, ego.speed = 0.0, 30.0
    car.position = ego.position + np.array([20.0, 0.0])
    car.heading, car.speed, car.target_speed = 0.0, 15.0, 15.0
    car.enable_lane_change = False
    for v in (ego, car):
        v.on_state_update()
    car.target_lane_index = car.lane_index
    s0 = env.true_state()
    env_crash = None
    for t in range(30):
        _, _, term, _, info = env.step(np.zeros(2))
        if term:
            assert info["crashed"]
            env_crash = t
            break
    assert env_crash is not None
    cfg = K.ModelConfig.from_env_config(env.config)
    states, rewards = K.rollout(cfg, s0, np.zeros((30, 2), np.float32))
    model_crash = int(np.argmax(np.asarray(states.done)))
    assert bool(states.done[model_crash]) and model_crash == env_crash
    assert np.all(np.asarray(rewards)[model_crash + 1:] == 0.0)


def test_model_flags_leaving_the_road():
    cfg = K.ModelConfig()
    st = K.from_vector(np.zeros(K.state_size(1), np.float32)).replace(
        ego_x=np.float32(100.0), ego_y=np.float32(12.0), ego_speed=np.float32(25.0))
    st = st.replace(valid=np.zeros(1, bool), x=np.full(1, -1e4, np.float32))
    states, rewards = K.rollout(cfg, st, np.tile(np.array([0.0, 1.0], np.float32), (5, 1)))
    assert bool(states.done[-1]) and float(rewards[-1]) == 0.0
    assert float(rewards[0]) > 0.5  # still on the road (y <= 14) after the first step


def test_expert_survives_clearly_longer_than_random():
    env = make_env(max_steps=40)
    expert = ExpertPolicy(env, num_candidates=200, iterations=3, seed=0)
    ex = evaluate(expert, 2, seed=0, max_steps=40, env=env, progress=False)
    rnd = evaluate(RandomPolicy(seed=0), 4, seed=0, max_steps=40, env=env, progress=False)
    ex_steps = np.mean([r["steps"] for r in ex])
    rnd_steps = np.mean([r["steps"] for r in rnd])
    assert ex_steps >= 2 * rnd_steps and ex_steps >= 35, (ex_steps, rnd_steps)
    assert all(r["iterations"] == [3] * r["steps"] for r in ex)
    s = summarize(ex)
    assert s["episodes"] == 2 and s["iterations_mean"] == 3
    env.close()


def test_evaluate_records(env):
    class Stub:
        def reset(self):
            self.n = 0

        def __call__(self, img, vec):
            assert img.shape == (64, 64, 3) and vec.shape == (2,)
            self.n += 1
            return np.zeros(2, np.float32), {"iterations": self.n, "elapsed_s": 0.01}

    recs = evaluate(Stub(), 2, seed=1, max_steps=6, env=env, progress=False)
    assert len(recs) == 2 and recs[0]["seed"] != recs[1]["seed"]
    for r in recs:
        assert 1 <= r["steps"] <= 6 and r["iterations"] == list(range(1, r["steps"] + 1))
        assert set(r) >= {"steps", "reward", "crashed", "offroad", "survived"}
    with pytest.raises(ValueError, match="max_steps"):
        evaluate(Stub(), 1, max_steps=201, env=env, progress=False)


def test_collect_is_resumable_and_deterministic(tmp_path):
    # the serial path (workers=1); the parallel one is tested in test_highway_parallel.py
    opts = dict(sizes={"train": 12, "val": 4, "test": 4}, chunk_episodes=1, max_steps=6,
                num_candidates=32, iterations=1, vehicles_count=4, workers=1)
    meta = collect(tmp_path / "a", preset="quick", seed=1, progress=False, **opts)
    assert meta["task"] == "highway" and meta["sizes"] == {"train": 12, "val": 4, "test": 4}
    data, m = load_dataset(tmp_path / "a")
    assert m["env_version"] and m["options"]["noise_std"] == 1.0 and m["preset"] == "quick"
    tr = data["train"]
    assert tr["img"].shape == (12, 64, 64, 3) and tr["vec"].shape == (12, 2) and tr["action"].shape == (12, 2)
    assert np.abs(tr["action"]).max() <= 1.0
    # consecutive tuples of an episode chain: next observation of t is the observation of t + 1
    same = (tr["episode"][1:] == tr["episode"][:-1])
    np.testing.assert_array_equal(tr["next_vec"][:-1][same], tr["vec"][1:][same])
    # kill midway: drop the dataset and all but the first train chunk, then resume
    chunks = sorted((tmp_path / "a" / "chunks").glob("*.npz"))
    assert len(chunks) >= 3
    for p in chunks:
        if not p.name.startswith("train-00000"):
            p.unlink()
    (tmp_path / "a" / "meta.json").unlink()
    collect(tmp_path / "a", preset="quick", seed=1, progress=False, **opts)
    again, _ = load_dataset(tmp_path / "a")
    for s in data:
        for k in data[s]:
            np.testing.assert_array_equal(data[s][k], again[s][k], err_msg=f"{s}/{k}")
    with pytest.raises(DatasetError, match="different options"):
        collect(tmp_path / "a", preset="quick", seed=2, progress=False, **opts)
    cfg = json.loads((tmp_path / "a" / "chunks" / "config.json").read_text())
    assert cfg["options"]["seed"] == 1


def test_collect_rejects_bad_options(tmp_path):
    with pytest.raises(ValueError, match="preset"):
        collect(tmp_path, preset="huge")
    with pytest.raises(ValueError, match="unknown"):
        collect(tmp_path, preset="quick", bogus=1)
    with pytest.raises(ValueError, match="sizes.val"):
        collect(tmp_path, preset="quick", sizes={"train": 1, "val": 0, "test": 1})
    with pytest.raises(ValueError, match="workers: must be >= 1"):
        collect(tmp_path, preset="quick", workers=-2)
    with pytest.raises(ValueError, match="planner: must be one of"):
        collect(tmp_path, preset="quick", workers=2, planner="gpu")


def test_env_config_rules():
    with pytest.raises(ValueError, match="policy_frequency"):
        make_env(policy_frequency=5)
    with pytest.raises(ValueError, match="simulation_frequency"):
        make_env(simulation_frequency=15)
