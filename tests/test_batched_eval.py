"""Many episodes at once: the batched CEM / latent policy against the serial ones, and the
parallel highway evaluation against the serial evaluation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax.experiment.presets import cem_config, world_config
from mqvae_jax.plan import cem as P
from mqvae_jax.plan.batched import BatchedCEM, BatchedLatentPolicy
from mqvae_jax.plan.realtime import RealtimeCEM


def toy_step(s, a):
    s2 = 0.9 * s + 0.1 * jnp.concatenate([a, a[:1]])
    return s2, -jnp.sum(jnp.square(s2 - 0.5))


def _raw(states):
    """The state's leaves as numpy arrays (keys as their raw data)."""
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(states)]


@pytest.mark.parametrize("vectorize", ["vmap", "map"])
def test_each_slot_follows_the_serial_driver_with_its_own_counts_resets_and_idle_steps(vectorize):
    cfg = P.CEMConfig(horizon=4, max_iterations=5, action_dim=2, num_candidates=256, elite_ratio=0.05)
    B = 3
    serial = [RealtimeCEM(toy_step, cfg, budget_s=10.0, key=7) for _ in range(B)]
    batched = BatchedCEM(toy_step, cfg, B, key=7, vectorize=vectorize)
    rng = np.random.default_rng(0)
    # slot 2 idle at first (its first plan is then a fresh one), slot 1 restarted after step 1
    schedule = [[2, 3, 0], [5, 1, 4], [1, 4, 2], [3, 3, 3]]
    for t, counts in enumerate(schedule):
        s0 = rng.normal(size=(B, 3)).astype(np.float32)
        before = _raw(batched.states)
        got, info = batched.act(s0, counts)
        assert got.shape == (B, 2) and info["best_score"].shape == (B,)
        for b in range(B):
            if counts[b] == 0:  # an idle slot is left exactly as it was
                for x, y in zip(_raw(batched.states), before):
                    np.testing.assert_array_equal(x[b], y[b])
                continue
            want, _ = serial[b].act(s0[b], iterations=counts[b])
            np.testing.assert_allclose(got[b], want, rtol=1e-5, atol=1e-6)
        if t == 1:
            batched.reset(1)
            serial[1].reset()


def test_counts_outside_0_to_max_iterations_or_of_the_wrong_length_are_refused():
    cfg = P.CEMConfig(horizon=3, max_iterations=4, action_dim=2, num_candidates=64)
    b = BatchedCEM(toy_step, cfg, 2)
    s0 = np.zeros((2, 3), np.float32)
    for bad, match in (([1, 5], "max_iterations"), ([-1, 1], "max_iterations"), ([1, 1, 1], "one per slot")):
        with pytest.raises(ValueError, match=match):
            b.act(s0, bad)
    with pytest.raises(ValueError, match="vectorize"):
        BatchedCEM(toy_step, cfg, 2, vectorize="pmap")


def _tiny_policy_parts():
    from mqvae_jax import world as W

    from test_planning import tiny_encoder  # tests/ is on sys.path (pytest prepend import mode)

    vae, params = tiny_encoder()
    mask = np.array([True, False, True, False, False, True])
    wm = W.init_world_model(3, 2, world_config("stretch-reach"), jax.random.PRNGKey(2), mask=mask)
    return vae, params, wm


def test_the_batched_latent_policy_encodes_and_plans_each_observation_as_the_serial_policy_does():
    from mqvae_jax.plan.policy import LatentCEMPolicy

    vae, params, wm = _tiny_policy_parts()
    cfg = cem_config("stretch-reach", num_candidates=128, max_iterations=3)
    rng = np.random.default_rng(1)
    imgs = rng.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    vecs = rng.normal(size=(2, 2)).astype(np.float32)
    batched = BatchedLatentPolicy(vae, params, wm, cfg, batch=2, cpu_constrained=True)
    serial = LatentCEMPolicy(vae, params, wm, cfg, 1.0, cpu_constrained=True)
    s = np.asarray(batched.encode(imgs, vecs))
    for b in range(2):  # the masked encoder mean of each observation
        np.testing.assert_allclose(s[b], serial.encode(imgs[b], vecs[b]), rtol=1e-5, atol=1e-6)
    # each slot's plan: the serial real-time driver's, on the same rollout, for the same counts
    planners = [RealtimeCEM(serial.planner.model_fn, cfg, budget_s=1.0) for _ in range(2)]
    for step in range(2):
        got, _ = batched.act(imgs, vecs, [2, 3])
        for b, n in enumerate((2, 3)):
            want, info = planners[b].act(s[b], iterations=n)
            assert info["iterations"] == n
            np.testing.assert_allclose(got[b], want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="imgs_uint8"):
        batched.encode(imgs[:1], vecs[:1])


class _VecPolicy:
    """A deterministic stand-in planner: the action is a function of the observation and the count."""

    @staticmethod
    def action(img, vec, n):
        return np.array([np.tanh(0.3 * n - float(img.mean()) / 128.0), np.tanh(0.05 * float(vec[1]))], np.float32)


class _Serial(_VecPolicy):
    def __init__(self, counts):
        self.counts, self.ep, self.t = counts, -1, 0

    def reset(self):
        self.ep, self.t = self.ep + 1, 0

    def __call__(self, img, vec):
        n = self.counts(self.ep, self.t)
        self.t += 1
        return self.action(img, vec, n), {"iterations": n}


class _Batched(_VecPolicy):
    def __init__(self, batch):
        self.batch, self.resets = batch, []

    def reset(self, slot):
        self.resets.append(slot)

    def act(self, imgs, vecs, counts):
        assert imgs.shape == (self.batch, 64, 64, 3) and imgs.dtype == np.uint8
        return np.stack([self.action(i, v, n) for i, v, n in zip(imgs, vecs, counts)]), {}


@pytest.mark.parametrize("workers", [0, 2])
def test_parallel_evaluation_runs_the_serial_episodes_record_for_record(workers):
    pytest.importorskip("highway_env")
    from envs.highway import evaluate, evaluate_parallel

    counts = lambda ep, t: 1 + (3 * ep + t) % 4  # noqa: E731
    serial = evaluate(_Serial(counts), 5, seed=3, max_steps=8, progress=False)
    pol = _Batched(2)
    par = evaluate_parallel(pol, 5, counts, seed=3, max_steps=8, workers=workers, progress=False)
    assert len(pol.resets) == 5  # one reset per episode, in the slot it ran in
    keys = ("seed", "steps", "reward", "crashed", "offroad", "survived", "iterations")
    assert [{k: r[k] for k in keys} for r in par] == [{k: r[k] for k in keys} for r in serial]
    assert [r["episode"] for r in par] == list(range(5)) and all(r["parallel_episodes"] == 2 for r in par)


@pytest.mark.parametrize("task, sets, key", [
    ("highway", ["evaluate.parallel_episodes=4"], "evaluate.parallel_episodes"),  # budget mode
    ("stretch-reach", ["evaluate.parallel_episodes=4", "evaluate.iterations_mode=fixed",
                       "evaluate.fixed_iterations=2", "evaluate.env_workers=2"], "evaluate.env_workers"),  # vmapped
    ("highway", ["evaluate.parallel_episodes=0"], "evaluate.parallel_episodes"),
    ("highway", ["evaluate.env_workers=2"], "evaluate.env_workers"),  # one episode at a time
    ("highway", ["evaluate.iterations_mode=calibrate"], "evaluate.calibration_episodes"),
    ("highway", ["evaluate.iterations_mode=calibrate", "evaluate.calibration_episodes=4"],
     "evaluate.calibration_episodes"),  # more than the quick preset's 3 episodes
    ("highway", ["evaluate.calibration_episodes=2"], "evaluate.calibration_episodes"),  # budget mode
    ("stretch-reach", ["evaluate.iterations_mode=calibrate", "evaluate.calibration_episodes=7"],
     "evaluate.calibration_episodes"),  # the quick preset's 3 heights x 2 trials
    ("highway", ["evaluate.parallel_episodes=4", "evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=2",
                 "evaluate.env_workers=-1"], "evaluate.env_workers"),
    ("highway", ["evaluate.plan_devices=0"], "evaluate.plan_devices"),
    ("highway", ["evaluate.plan_devices=3"], "evaluate.plan_devices"),  # 3 does not divide K = 10,000
    ("highway", ["evaluate.plan_devices=2", "evaluate.parallel_episodes=4", "evaluate.iterations_mode=fixed",
                 "evaluate.fixed_iterations=2"], "evaluate.plan_devices"),  # no episode planned alone
    ("highway", ["world.ensemble_size=3", "evaluate.propagation=ts_inf", "evaluate.plan_devices=2"],
     "evaluate.plan_devices"),  # 5,000 candidates per device over 3 TS-inf members
])
def test_parallel_episode_settings_are_checked_naming_the_key(task, sets, key):
    from mqvae_jax.experiment import config as C
    from mqvae_jax.experiment import presets as PR

    with pytest.raises(C.ConfigError) as e:
        C.validate(C.apply_overrides(PR.make_config(task, "quick"), sets))
    assert e.value.key == key


def test_parallel_episodes_enter_the_evaluate_hash_and_the_simulator_processes_do_not():
    from mqvae_jax.experiment import config as C
    from mqvae_jax.experiment import presets as PR

    base = PR.make_config("highway", "quick")
    fixed = C.apply_overrides(base, ["evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=3"])
    par = C.apply_overrides(fixed, ["evaluate.parallel_episodes=8"])
    par_w = C.validate(C.apply_overrides(par, ["evaluate.env_workers=4"]))
    assert "parallel_episodes" not in C.stage_config(base, "evaluate")["evaluate"]
    assert C.stage_hash(par, "evaluate") != C.stage_hash(fixed, "evaluate")
    assert C.stage_hash(par_w, "evaluate") == C.stage_hash(par, "evaluate")
    # the plan split: out of the hash at its default (old runs keep theirs), in it otherwise
    split = C.validate(C.apply_overrides(base, ["evaluate.plan_devices=2"]))
    assert "plan_devices" not in C.stage_config(base, "evaluate")["evaluate"]
    assert C.stage_hash(split, "evaluate") != C.stage_hash(base, "evaluate")


def _evaluate_with(root, monkeypatch, cfg, task, batched):
    """The evaluate stage of ``cfg`` on stand-ins: ``task`` for the task module, one world-model
    seed per combo (an empty file), the policy of a combo its name, the batched one
    ``batched(method, masking, cpu_constrained)``."""
    from mqvae_jax.experiment import evaluation as EV
    from mqvae_jax.experiment.context import StageContext
    from mqvae_jax.experiment.layout import world_name

    for m, k in cfg.combos():
        (root / "train-world" / world_name(m, k)).mkdir(parents=True)
        (root / "train-world" / world_name(m, k) / "world_model.npz").write_bytes(b"")
    from _fakes import fake_task, use_task

    use_task(monkeypatch, fake_task(task))
    monkeypatch.setattr(EV, "vae_units", lambda r, m, k: [{"vae_seed": 0, "dir": ".",
                                                          "world_seeds": [{"seed_index": 0, "dir": "."}]}])
    monkeypatch.setattr(EV, "make_policy", lambda c, r, m, k, world_seed=0, vae_seed=None: world_name(m, k))
    monkeypatch.setattr(EV, "make_batched_policy", lambda c, r, m, k, world_seed=0, cpu_constrained=None,
                        vae_seed=None: batched(m, k, cpu_constrained))
    return EV.stage_evaluate(StageContext(cfg=cfg, root=root, stage="evaluate", progress=False, workdir=root / "ev"))


def test_the_evaluate_stage_runs_highway_in_parallel_with_the_fixed_counts(tmp_path, monkeypatch):
    from mqvae_jax.experiment import config as C
    from mqvae_jax.experiment import presets as PR
    from mqvae_jax.experiment.layout import world_name

    cfg = C.validate(C.apply_overrides(PR.make_config("highway", "tiny"), [
        "evaluate.parallel_episodes=3", "evaluate.iterations_mode=fixed", "evaluate.fixed_iterations=2",
        "evaluate.episodes=4", "evaluate.env_workers=2"]))
    calls = []

    class FakeTask:
        @staticmethod
        def evaluate(*a, **k):
            raise AssertionError("the serial evaluation ran")

        @staticmethod
        def evaluate_parallel(policy, episodes, counts, seed, max_steps, workers, progress, first):
            calls.append((policy, episodes, workers))
            return [{"steps": 2, "reward": 1.0, "survived": False, "seed": i,
                     "iterations": [counts(i, t) for t in range(2)]} for i in range(first, first + episodes)]

    out = _evaluate_with(tmp_path, monkeypatch, cfg, FakeTask, batched=lambda m, k, cpu: (world_name(m, k), 3))
    assert out["parallel_episodes"] == 3
    assert [c[1:] for c in calls] == [(4, 2)] * len(cfg.combos())
    for summ in out["combos"].values():
        assert summ["episodes"] == 4 and summ["iterations_per_step"]["histogram"] == {"2": 8}


def test_the_calibrated_count_is_the_rounded_median_of_the_budgeted_steps_within_bounds():
    from mqvae_jax.experiment.evaluation import calibrated_iterations

    assert calibrated_iterations([{"iterations": [3, 4, 4]}, {"iterations": [9]}], 10) == 4
    assert calibrated_iterations([{"iterations": [3, 4]}], 10) == 4  # median 3.5, half up
    assert calibrated_iterations([{"iterations": [2, 3]}, {"iterations": [1, 1]}], 10) == 2  # 1.5 -> 2
    assert calibrated_iterations([{"iterations": [12, 12]}], 10) == 10


@pytest.mark.parametrize("parallel", [1, 2])
def test_calibrate_runs_budgeted_episodes_first_then_the_rest_at_their_median_count(tmp_path, monkeypatch, parallel):
    from mqvae_jax.experiment import config as C
    from mqvae_jax.experiment import presets as PR
    from mqvae_jax.experiment.layout import world_name

    cfg = C.validate(C.apply_overrides(PR.make_config("highway", "tiny"), [
        f"evaluate.parallel_episodes={parallel}", "evaluate.iterations_mode=calibrate",
        "evaluate.calibration_episodes=2", "evaluate.episodes=5", "evaluate.max_iterations=10"]))
    seen = []

    class FakeTask:
        @staticmethod
        def evaluate(policy, episodes, seed, max_steps, progress, first=0):
            seen.append(("serial", type(policy).__name__, first, episodes))
            out = []
            for i in range(first, first + episodes):
                its = [3, 4, 5] if first == 0 else [policy.counts(i, t) for t in range(3)]  # budgeted, then given
                out.append({"steps": 3, "reward": 0.5, "survived": False, "seed": i, "iterations": its})
            return out

        @staticmethod
        def evaluate_parallel(policy, episodes, counts, seed, max_steps, workers, progress, first):
            seen.append(("parallel", policy[1], first, episodes))
            return [{"steps": 3, "reward": 0.5, "survived": False, "seed": i,
                     "iterations": [counts(i, t) for t in range(3)]} for i in range(first, first + episodes)]

    out = _evaluate_with(tmp_path, monkeypatch, cfg, FakeTask, batched=lambda m, k, cpu: (world_name(m, k), cpu))
    rest = ("parallel", False, 2, 3) if parallel > 1 else ("serial", "StepIterations", 2, 3)
    assert seen == [("serial", "str", 0, 2), rest] * len(cfg.combos())
    for summ in out["combos"].values():
        assert summ["per_world_seed"][0]["calibrated_iterations"] == 4
        assert summ["calibration"]["episodes"] == 2 and summ["calibration"]["iterations_per_step"]["median"] == 4
        assert summ["episodes"] == 5 and summ["iterations_per_step"]["histogram"] == {"3": 2, "4": 11, "5": 2}
