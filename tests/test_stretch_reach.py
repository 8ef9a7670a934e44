"""stretch-reach env (envs/stretch_reach): task rules, jit/vmap, determinism, rendering, collection."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.stretch_reach import (MAX_STEPS, STEP_KEY, SUCCESS_REWARD, TARGET_OFFSET, Y_RANGE, Z_RANGE, StretchReach,
                                StretchReachGym, collect, evaluate, feedback_action)
from envs.stretch_reach.render import Camera, Renderer, pixel_rays


@pytest.fixture(scope="module")
def env():
    return StretchReach()


_PLACE = {}


def _place(env, state, yz, vyz=(0.0, 0.0)):
    """The same state with the tip moved to ``yz`` at velocity ``vyz`` (kinematics refreshed)."""
    if id(env) not in _PLACE:
        _PLACE[id(env)] = jax.jit(lambda s, p, v: _place_impl(env, s, p, v))
    return _PLACE[id(env)](state, jnp.asarray(yz, jnp.float32), jnp.asarray(vyz, jnp.float32))


def _place_impl(env, state, yz, vyz):
    from mujoco import mjx

    d = state.pipeline_state
    qpos = d.qpos.at[env._arm_q].set(yz[0]).at[env._lift_q].set(yz[1])
    qvel = d.qvel.at[env._arm_v].set(vyz[0]).at[env._lift_v].set(vyz[1])
    d = mjx.kinematics(env.mjx_model, d.replace(qpos=qpos, qvel=qvel))
    return state.replace(pipeline_state=d, obs=env._obs(d))


def test_reward_is_minus_distance_plus_weighted_speed(env):
    s = env.jit_reset_with_target(jax.random.PRNGKey(0), 0.3)
    for a in ([1.0, 1.0], [-0.3, 0.8], [0.5, -1.0]):
        s = env.jit_step(s, jnp.asarray(a))
        vec = np.asarray(s.obs["vec"], np.float64)
        target = np.array([env.options["target_y"], 0.3 + TARGET_OFFSET])
        e = np.linalg.norm(vec[:2] - target)
        v = np.linalg.norm(vec[2:])
        assert v > 1e-3  # the arm is moving, so the speed term matters
        np.testing.assert_allclose(float(s.reward), -(e + 0.3 * v), rtol=1e-5, atol=1e-6)


def test_success_needs_small_error_and_small_speed(env):
    s0 = env.jit_reset_with_target(jax.random.PRNGKey(1), 0.25)
    target = np.asarray(s0.info["target"])
    at_rest = env.jit_step(_place(env, s0, target), jnp.zeros(2))
    assert float(at_rest.reward) >= SUCCESS_REWARD
    assert float(at_rest.info["success"]) == 1.0 and float(at_rest.done) == 1.0
    far = env.jit_step(_place(env, s0, target + np.array([0.0, 0.04])), jnp.zeros(2))
    assert float(far.info["success"]) == 0.0 and float(far.done) == 0.0
    # on target but still moving: 0.3 * v alone exceeds the 0.02 budget
    moving = env.jit_step(_place(env, s0, target - np.array([0.0, 0.05]), (0.0, 0.1)), jnp.array([0.0, 1.0]))
    assert float(moving.metrics["speed"]) > 0.067
    assert float(moving.info["success"]) == 0.0


def test_failure_after_max_steps_without_success(env):
    s = env.jit_reset_with_target(jax.random.PRNGKey(2), 0.4)
    for t in range(MAX_STEPS):
        assert float(s.done) == 0.0, f"ended early at step {t}"
        s = env.jit_step(s, jnp.zeros(2))  # never moves: never succeeds
    assert int(s.info[STEP_KEY]) == MAX_STEPS
    assert float(s.done) == 1.0 and float(s.info["success"]) == 0.0


def test_tip_site_is_the_joint_coordinates_and_stays_in_workspace(env):
    s = env.jit_reset(jax.random.PRNGKey(3))
    for a in [(1.0, 1.0)] * 7 + [(-1.0, -1.0)] * 8:
        s = env.jit_step(s, jnp.asarray(a))
        y, z = np.asarray(s.obs["vec"][:2])
        tip = np.asarray(env.tip_position(s))
        np.testing.assert_allclose(tip[1:], [y, z], atol=1e-5)
        assert Y_RANGE[0] - 1e-3 <= y <= Y_RANGE[1] + 1e-3 and Z_RANGE[0] - 1e-3 <= z <= Z_RANGE[1] + 1e-3
    assert abs(y - Y_RANGE[0]) < 2e-3 and abs(z - Z_RANGE[0]) < 2e-3  # drove into the lower corner


def test_vmap_matches_single_env_and_seeds_are_deterministic(env):
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    actions = jnp.array([[0.2, 1.0], [-1.0, 0.5], [1.0, -0.3]])
    batch = jax.jit(jax.vmap(env.step))(jax.jit(jax.vmap(env.reset))(keys), actions)
    for i in range(3):
        single = env.jit_step(env.jit_reset(keys[i]), actions[i])
        np.testing.assert_array_equal(np.asarray(batch.obs["img"][i]), np.asarray(single.obs["img"]))
        np.testing.assert_allclose(np.asarray(batch.obs["vec"][i]), np.asarray(single.obs["vec"]), atol=1e-6)
        np.testing.assert_allclose(float(batch.reward[i]), float(single.reward), atol=1e-6)
    again = env.jit_step(env.jit_reset(keys[0]), actions[0])
    np.testing.assert_array_equal(np.asarray(again.obs["img"]), np.asarray(batch.obs["img"][0]))
    assert float(again.info["target_z"]) == float(batch.info["target_z"][0])
    assert len({float(t) for t in batch.info["target_z"]}) == 3  # different keys, different targets


def test_feedback_controller_reaches_low_and_high_targets(env):
    for h in (0.15, 0.45):
        s = env.jit_reset_with_target(jax.random.PRNGKey(5), h)
        while float(s.done) == 0.0:
            s = env.jit_step(s, feedback_action(s))
        assert float(s.info["success"]) == 1.0, f"object at {h}: no success"
        assert int(s.info[STEP_KEY]) <= 10, f"object at {h}: took {int(s.info[STEP_KEY])} steps"
    with pytest.raises(ValueError, match="target"):
        feedback_action(jnp.zeros(4))


def test_target_pixel_row_rises_monotonically_with_height(env):
    ids_fn = jax.jit(env.renderer.render_ids)
    obj = [i for i in range(env.mj_model.ngeom) if env.mj_model.geom(i).name == "object"][0]
    tops = []
    for h in np.linspace(0.15, 0.45, 7):
        s = env.jit_reset_with_target(jax.random.PRNGKey(6), h)
        s = _place(env, s, (0.87, 0.0))  # arm parked low and back
        ids, _ = ids_fn(s.pipeline_state.geom_xpos, s.pipeline_state.geom_xmat)
        rows = np.nonzero((np.asarray(ids) == obj).any(1))[0]
        assert rows.size, f"object at {h:.2f} not visible"
        tops.append(rows.min())
    assert all(b < a for a, b in zip(tops, tops[1:])), f"top rows not strictly rising: {tops}"


def test_tip_projection_lands_on_the_gripper_and_agrees_with_mujoco_rays(env):
    import mujoco

    m = env.mj_model
    s = _place(env, env.jit_reset_with_target(jax.random.PRNGKey(7), 0.2), (0.95, 0.35))
    d = s.pipeline_state
    ids, depth = jax.jit(env.renderer.render_ids)(d.geom_xpos, d.geom_xmat)
    ids, depth = np.asarray(ids), np.asarray(depth)
    gripper = {m.geom(n).id for n in ("tip_l", "tip_r", "finger_l", "finger_r", "gripper")}
    for name in ("tip_l", "tip_r"):
        r, c = np.floor(np.asarray(env.renderer.project(d.geom_xpos[m.geom(name).id]))).astype(int)
        assert 0 <= r < 64 and 0 <= c < 64
        assert ids[r, c] in gripper, f"{name} projects to pixel {(r, c)} showing geom {ids[r, c]}"
    # camera model round trip: a point on each pixel's ray projects back to that pixel's centre
    rays = env.renderer.rays
    pts = env.renderer.cam.pos + 1.3 * rays
    rc = np.asarray(env.renderer.project(pts))
    grid = np.stack(np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5, indexing="ij"), -1).reshape(-1, 2)
    np.testing.assert_allclose(rc, grid, atol=1e-3)
    # independent intersection check with MuJoCo's own ray caster on a pixel grid
    md = mujoco.MjData(m)
    md.qpos[:] = np.asarray(d.qpos)
    md.mocap_pos[:] = np.asarray(d.mocap_pos)
    mujoco.mj_forward(m, md)
    geomid = np.zeros(1, np.int32)
    agree = n = 0
    for p in range(0, 64 * 64, 37):
        dist = mujoco.mj_ray(m, md, env.renderer.cam.pos, rays[p].astype(np.float64), None, 1, -1, geomid)
        ref = geomid[0] if dist >= 0 else -1
        n += 1
        agree += int(ref == ids.flat[p])
        if ref == ids.flat[p] and ref >= 0:
            assert abs(dist - depth.flat[p]) < 1e-3
    assert agree / n > 0.98, f"only {agree}/{n} pixels agree with mujoco.mj_ray"


def test_rendering_is_deterministic_and_shows_the_scene(env):
    s = env.jit_reset_with_target(jax.random.PRNGKey(8), 0.3)
    d = s.pipeline_state
    r1 = np.asarray(jax.jit(env.renderer.render)(d.geom_xpos, d.geom_xmat))
    r2 = np.asarray(env.renderer.render(d.geom_xpos, d.geom_xmat))  # un-jitted path
    assert r1.dtype == np.uint8 and r1.shape == (64, 64, 3)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(r1, np.asarray(s.obs["img"]))
    red = (r1[..., 0] > 150) & (r1[..., 1] < 90)  # the object's colour
    assert red.sum() > 10


def test_renderer_refuses_unsupported_geoms():
    import mujoco

    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><camera name="c" pos="0 0 1"/><geom name="can" type="cylinder" size=".1 .1"/>'
        '</worldbody></mujoco>')
    with pytest.raises(ValueError, match="can.*CYLINDER"):
        Renderer(m, "c", 8, 8)
    # MuJoCo camera convention: looks along -z, row 0 is the top (+y), column 0 the left (-x)
    rays = pixel_rays(Camera(np.zeros(3), np.eye(3), 90.0, 2, 2))
    np.testing.assert_allclose(rays[0], np.array([-0.5, 0.5, -1.0]) / np.sqrt(1.5), atol=1e-6)


def test_camera_realism_options_scale_and_perturb_the_frame_only(env):
    cam = StretchReach(exposure=0.5, light_jitter=0.2, sensor_noise=0.03)
    key = jax.random.PRNGKey(8)
    clean, real = env.jit_reset_with_target(key, 0.3), cam.jit_reset_with_target(key, 0.3)
    # same physics and object: the options change the picture only
    np.testing.assert_array_equal(np.asarray(clean.obs["vec"]), np.asarray(real.obs["vec"]))
    assert float(clean.info["object_x"]) == float(real.info["object_x"])
    gain = float(real.info["camera_gain"])
    assert 0.5 * 0.8 <= gain <= 0.5 * 1.2
    d = clean.pipeline_state
    ideal = np.clip(np.asarray(env.renderer.render_float(d.geom_xpos, d.geom_xmat)) * gain, 0, 1) * 255
    resid = np.asarray(real.obs["img"], np.float64) - ideal
    assert abs(resid.mean()) < 1.0 and 0.02 * 255 < resid.std() < 0.04 * 255  # N(0, 0.03^2) noise, quantised
    # a fresh noise draw every frame; a fixed one would be learnable scene content
    a = jnp.zeros(2)
    s1 = cam.jit_step(real, a)
    s2 = cam.jit_step(s1, a)
    diff = np.asarray(s2.obs["img"], np.int32) - np.asarray(s1.obs["img"], np.int32)
    assert np.abs(diff).mean() > 2.0
    # off (the default) is the plain render and keeps no camera state
    assert "camera_gain" not in clean.info


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="target_z_range"):
        StretchReach(target_z_range=(0.2, 0.49))
    with pytest.raises(ValueError, match="unknown options"):
        StretchReach(substep=3)
    with pytest.raises(ValueError, match="light_jitter: must be in"):
        StretchReach(light_jitter=1.5)


def test_gym_wrapper_terminates_on_success_and_truncates_at_max_steps(env):
    g = StretchReachGym(env=env)
    obs, info = g.reset(seed=0, options={"target_z": 0.2})
    assert g.observation_space.contains(obs) and info["steps"] == 0
    target = np.array([env.options["target_y"], 0.2 + TARGET_OFFSET])
    terminated = truncated = False
    while not (terminated or truncated):
        a = np.asarray(feedback_action(obs["vec"], target))
        obs, r, terminated, truncated, info = g.step(a)
    assert terminated and not truncated and r >= SUCCESS_REWARD
    g.reset(seed=1, options={"target_z": 0.4})
    for _ in range(MAX_STEPS):
        obs, r, terminated, truncated, info = g.step(np.zeros(2, np.float32))
    assert truncated and not terminated
    assert g.render().shape == (64, 64, 3)


def test_evaluate_records_each_episode(env):
    class Still:
        resets = 0

        def reset(self):
            self.resets += 1

        def __call__(self, img, vec):
            assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and vec.shape == (4,)
            return np.zeros(2, np.float32), {"iterations": 7}

    pol = Still()
    recs = evaluate(pol, target_heights=(0.2, 0.3), trials=1, seed=0, progress=False, env=env)
    assert pol.resets == 2 and [r["target_z"] for r in recs] == [0.2, 0.3]
    for r in recs:
        assert r["steps"] == MAX_STEPS and r["success"] is False and len(r["rewards"]) == MAX_STEPS
        assert r["mean_iterations"] == 7.0
        np.testing.assert_allclose(r["total_reward"], sum(r["rewards"]))
    with pytest.raises(ValueError, match="target_heights"):
        evaluate(pol, target_heights=(0.5,), env=env, progress=False)


def test_collect_writes_a_valid_deterministic_dataset(tmp_path):
    from mqvae_jax.core.data import load_dataset

    sizes = {"train": 40, "val": 6, "test": 6}
    # the paper's collector (no exploration), so the reward trend below is the controller's
    meta = collect(tmp_path / "a", preset="quick", seed=3, progress=False, batch=8, sizes=sizes, explore_prob=0.0)
    splits, meta_read = load_dataset(tmp_path / "a")
    assert meta_read["collector"]["explore_prob"] == 0.0
    assert meta_read["task"] == "stretch-reach" and meta_read["seed"] == 3 and meta_read["env_version"]
    assert meta_read["sizes"] == sizes and meta["options"]["random_init_prob"] == 0.5
    tr = splits["train"]
    assert tr["vec"].shape == (40, 4) and tr["img"].dtype == np.uint8
    # tuples chain within an episode: x' of one step is x of the next
    same_ep = tr["episode"][1:] == tr["episode"][:-1]
    np.testing.assert_array_equal(tr["next_vec"][:-1][same_ep], tr["vec"][1:][same_ep])
    np.testing.assert_array_equal(tr["next_img"][:-1][same_ep], tr["img"][1:][same_ep])
    # an episode ends with done, and done means success or the step limit
    ends = np.nonzero(tr["done"])[0]
    assert ends.size >= 2
    assert np.all((tr["reward"][ends] >= SUCCESS_REWARD) | (tr["step"][ends] == MAX_STEPS - 1))
    # the noisy controller moves the arm toward the target: reward rises along episodes
    assert np.mean(np.diff(tr["reward"])[same_ep]) > 0
    # the true state: the arm columns are the vector observation, the object is fixed per episode
    assert meta_read["state_names"] == ["y", "z", "vy", "vz", "target_z", "object_dx"]
    np.testing.assert_array_equal(tr["state"][:, :4], tr["vec"])
    np.testing.assert_array_equal(tr["next_state"][:, :4], tr["next_vec"])
    np.testing.assert_array_equal(tr["next_state"][:-1][same_ep], tr["state"][1:][same_ep])
    np.testing.assert_array_equal(tr["state"][1:, 4:][same_ep], tr["state"][:-1, 4:][same_ep])
    assert np.all((tr["state"][:, 4] >= 0.15) & (tr["state"][:, 4] <= 0.45))
    assert np.all(np.abs(tr["state"][:, 5]) <= 0.01) and np.std(tr["state"][:, 5]) > 0
    collect(tmp_path / "b", preset="quick", seed=3, progress=False, batch=8, sizes=sizes, explore_prob=0.0)
    again, _ = load_dataset(tmp_path / "b")
    for k in ("img", "vec", "action", "reward"):
        np.testing.assert_array_equal(again["test"][k], splits["test"][k])
    assert json.loads((tmp_path / "a" / "meta.json").read_text())["preset"] == "quick"


def test_exploring_collector_draws_uniform_actions_at_the_given_rate():
    from envs.stretch_reach.collect import COLLECT_ENV_OPTIONS, make_rollout

    env = StretchReach(**COLLECT_ENV_OPTIONS)
    traj = jax.device_get(make_rollout(env, noise_std=0.0, explore_prob=0.5)(jax.random.split(jax.random.PRNGKey(0), 16)))
    valid = np.asarray(traj["valid"])
    a = np.asarray(traj["action"])[valid]
    fb = np.asarray(feedback_action(jnp.asarray(np.asarray(traj["vec"])[valid]),
                                    jnp.asarray(np.stack([np.full(valid.sum(), env.options["target_y"]),
                                                          np.asarray(traj["state"])[valid][:, 4] + 0.02], 1)),  # state column 4: target_z
                                    v_max=env.options["v_max"]))
    explored = np.any(np.abs(a - fb) > 1e-5, axis=1)
    assert 0.35 < explored.mean() < 0.65, explored.mean()
    # explored actions cover the whole box, not only the controller's saturated corner
    assert np.all(np.abs(a[explored]).max(0) > 0.9) and np.all(np.abs(a[explored].mean(0)) < 0.2)
    with pytest.raises(ValueError, match="explore_prob"):
        collect("/nonexistent", preset="quick", explore_prob=1.5)


def test_random_goal_collector_steers_toward_a_workspace_point_in_the_drawn_episodes_only():
    from envs.stretch_reach.collect import COLLECT_ENV_OPTIONS, make_rollout
    from envs.stretch_reach.env import Y_RANGE, Z_RANGE

    env = StretchReach(**COLLECT_ENV_OPTIONS)
    keys = jax.random.split(jax.random.PRNGKey(1), 32)
    base = jax.device_get(make_rollout(env, noise_std=0.0, explore_prob=0.0)(keys))
    traj = jax.device_get(make_rollout(env, noise_std=0.0, explore_prob=0.0, random_goal_prob=0.5)(keys))
    picked = np.asarray(traj["random_goal"])
    assert 0.2 < picked.mean() < 0.8 and not np.asarray(base["random_goal"]).any()
    goal = np.asarray(traj["goal"])
    target = np.stack([np.full(32, env.options["target_y"]), np.asarray(traj["state"])[:, 0, 4] + 0.02], 1)
    np.testing.assert_allclose(goal[~picked], target[~picked], atol=1e-6)  # the others aim at the target
    assert np.all((goal[picked, 0] >= Y_RANGE[0]) & (goal[picked, 0] <= Y_RANGE[1]))
    assert np.all((goal[picked, 1] >= Z_RANGE[0]) & (goal[picked, 1] <= Z_RANGE[1]))
    # every step's action is the feedback toward the episode's goal (noise and exploration off)
    valid = np.asarray(traj["valid"])
    fb = np.asarray(feedback_action(jnp.asarray(traj["vec"]), jnp.asarray(goal)[:, None, :], v_max=env.options["v_max"]))
    np.testing.assert_allclose(np.asarray(traj["action"])[valid], fb[valid], atol=1e-5)
    # episodes that aim at the target are the paper collector's, unchanged by the option
    for k in ("action", "vec", "reward", "valid"):
        np.testing.assert_array_equal(np.asarray(traj[k])[~picked], np.asarray(base[k])[~picked])
    with pytest.raises(ValueError, match="random_goal_prob"):
        collect("/nonexistent", preset="quick", random_goal_prob=-0.1)
