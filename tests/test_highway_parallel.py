"""Parallel highway collection: same tuples as the serial collector, resumable after a kill;
the ego state features; the ``collect.workers`` option."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import presets as PR

ROOT = Path(__file__).resolve().parents[1]
# small and fast: 4 cars, 8-step episodes, K = 32 with 2 iterations, one episode per chunk
OPTS = dict(sizes={"train": 40, "val": 8, "test": 8}, chunk_episodes=1, max_steps=8, num_candidates=32,
            iterations=2, vehicles_count=4)
SEED = 1


def _load(folder):
    from envs.highway.collect import load_arrays

    return {s: load_arrays(Path(folder) / f"{s}.npz") for s in ("train", "val", "test")}


def _assert_same(a, b, what):
    for s in a:
        assert set(a[s]) == set(b[s]), (what, s)
        for k in a[s]:
            assert a[s][k].dtype == b[s][k].dtype and a[s][k].shape == b[s][k].shape, (what, s, k)
            np.testing.assert_array_equal(a[s][k], b[s][k], err_msg=f"{what}: {s}/{k}")


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    pytest.importorskip("highway_env")
    from envs.highway import collect

    # the persistent compilation cache, as the pipeline uses it: the workers and the killed
    # subprocess then load the expert's plan instead of compiling it again
    from mqvae_jax.experiment.pipeline import enable_compilation_cache

    enable_compilation_cache()
    out = tmp_path_factory.mktemp("serial")
    meta = collect(out, preset="quick", seed=SEED, progress=False, workers=1, **OPTS)
    assert meta["collection"]["planner"] == "serial"
    return out, _load(out), meta


def _children(pid: int) -> list[int]:
    out = []
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        out += [int(x) for x in f.read_text().split()]
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_parallel_collection_killed_midway_resumes_to_the_serial_tuples(serial, tmp_path):
    """A parallel collection (the workers plan their own episodes) is SIGKILLed after two
    chunks; its worker processes exit by themselves. A rerun with the other planner (the
    parent plans every worker's step in one vmapped call) completes it. Every split equals the
    serial collection tuple for tuple, so no episode is lost or duplicated, the chunks of both
    planners are the serial ones, and neither ``workers`` nor ``planner`` is pinned."""
    import jax

    _, ref, ref_meta = serial
    out = tmp_path / "par"
    code = (f"from envs.highway import collect; collect({str(out)!r}, preset='quick', seed={SEED}, progress=False, "
            f"workers=2, planner='workers', **{OPTS!r})")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if jax.config.jax_compilation_cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = str(jax.config.jax_compilation_cache_dir)
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    chunks = out / "chunks"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if len(list(chunks.glob("train-*.npz"))) >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    kids = _children(proc.pid)  # every worker is up once chunks are written
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "meta.json").exists(), "the collection finished before it was killed"
    before = {p.name for p in chunks.glob("*.npz")}
    assert len(before) >= 2
    # the workers (and multiprocessing's resource tracker) notice the closed pipe and exit
    assert len(kids) >= 2
    deadline = time.time() + 30
    while any(_alive(k) for k in kids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids), "worker processes outlived the killed collection"
    from envs.highway import collect

    meta = collect(out, preset="quick", seed=SEED, progress=False, workers=2, planner="batched", **OPTS)
    assert meta["collection"]["workers"] == 2 and meta["collection"]["planner"] == "batched"
    assert 0 < meta["collection"]["new_tuples"] < sum(ref_meta["sizes"].values()) + 8 * len(before)
    _assert_same(ref, _load(out), "parallel, killed, resumed")
    assert meta["stats"] == ref_meta["stats"]


def test_dataset_state_arrays(serial):
    """``state`` rows are the ego's situation: its speed is |vec| (highway-env's velocity), the
    next state of step t is the state of step t + 1, names are in meta.json."""
    from envs.highway.truestate import GAP_FILL, STATE_NAMES

    out, ref, meta = serial
    assert meta["state_names"] == list(STATE_NAMES) and len(STATE_NAMES) == 15
    tr = ref["train"]
    assert tr["state"].dtype == np.float32 and tr["state"].shape == (len(tr["reward"]), 15)
    np.testing.assert_allclose(tr["state"][:, 0], np.linalg.norm(tr["vec"], axis=1), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(tr["next_state"][:, 0], np.linalg.norm(tr["next_vec"], axis=1), rtol=1e-5, atol=1e-4)
    same = tr["episode"][1:] == tr["episode"][:-1]
    np.testing.assert_array_equal(tr["next_state"][:-1][same], tr["state"][1:][same])
    gaps = tr["state"][:, [STATE_NAMES.index(n) for n in STATE_NAMES if n.startswith("gap_")]]
    assert (gaps >= 0).all() and (gaps <= GAP_FILL).all() and (gaps < GAP_FILL).any()
    # the pipeline's loader still reads the split (it ignores the optional arrays)
    from mqvae_jax.core.data import load_dataset

    data, _ = load_dataset(out)
    np.testing.assert_array_equal(data["train"]["action"], tr["action"])


def test_ego_features_on_a_constructed_road():
    """Gaps and relative speeds of the nearest car per lane and side, with the fill values."""
    import jax.numpy as jnp

    from envs.highway import kinematics as K
    from envs.highway import truestate as T

    cars = [  # x, y, speed, valid
        (130.0, 4.0, 20.0, True),    # ahead, same lane (1): gap 30, rel -5
        (160.0, 4.2, 30.0, True),    # farther ahead in the same lane: not the nearest
        (90.0, 5.0, 27.0, True),     # behind, same lane: gap 10, rel +2
        (105.0, 0.4, 22.0, True),    # ahead, left lane (0): gap 5, rel -3
        (250.0, 8.0, 25.0, True),    # ahead, right lane (2), beyond GAP_FILL: missing
        (101.0, 8.0, 25.0, False),   # padding slot: ignored
    ]
    n = len(cars)
    st = K.from_vector(np.zeros(K.state_size(n), np.float32)).replace(
        ego_x=jnp.float32(100.0), ego_y=jnp.float32(4.5), ego_heading=jnp.float32(0.0), ego_speed=jnp.float32(25.0),
        x=jnp.array([c[0] for c in cars], jnp.float32), y=jnp.array([c[1] for c in cars], jnp.float32),
        speed=jnp.array([c[2] for c in cars], jnp.float32), valid=jnp.array([c[3] for c in cars]))
    f = dict(zip(T.STATE_NAMES, T.ego_features(np.asarray(K.to_vector(st)))))
    assert f["ego_speed"] == 25.0 and f["ego_lane_offset"] == pytest.approx(0.5)
    assert (f["gap_ahead_same"], f["rel_speed_ahead_same"]) == (30.0, -5.0)
    assert (f["gap_behind_same"], f["rel_speed_behind_same"]) == (10.0, 2.0)
    assert (f["gap_ahead_left"], f["rel_speed_ahead_left"]) == (5.0, -3.0)
    assert (f["gap_behind_left"], f["rel_speed_behind_left"]) == (T.GAP_FILL, T.REL_SPEED_FILL)
    assert (f["gap_ahead_right"], f["rel_speed_ahead_right"]) == (T.GAP_FILL, T.REL_SPEED_FILL)
    assert (f["gap_behind_right"], f["rel_speed_behind_right"]) == (T.GAP_FILL, T.REL_SPEED_FILL)
    # ego in lane 0: there is no left lane
    f0 = dict(zip(T.STATE_NAMES, T.ego_features(np.asarray(K.to_vector(st.replace(ego_y=jnp.float32(0.0)))))))
    assert f0["gap_ahead_left"] == T.GAP_FILL and f0["gap_behind_left"] == T.GAP_FILL
    assert f0["gap_ahead_same"] == 5.0  # the car at y = 0.4 is now in the ego's lane


def test_state_arrays_are_validated(tmp_path):
    from envs.highway.collect import save_arrays
    from mqvae_jax.core.data import DatasetError, synthetic_dataset

    d = synthetic_dataset(6)
    with pytest.raises(DatasetError, match="state: missing"):
        save_arrays(tmp_path / "x.npz", d)
    d["state"] = d["next_state"] = np.zeros((6, 15), np.float32)
    save_arrays(tmp_path / "x.npz", d)
    d["next_state"] = np.zeros((6, 15), np.float64)
    with pytest.raises(DatasetError, match="next_state: dtype"):
        save_arrays(tmp_path / "x.npz", d)
    d["next_state"] = np.full((6, 15), np.nan, np.float32)
    with pytest.raises(DatasetError, match="next_state: 90 NaN"):
        save_arrays(tmp_path / "x.npz", d)


def test_collect_workers_option_is_not_in_the_stage_hash():
    base = PR.make_config("highway", "paper")
    other = C.apply_overrides(PR.make_config("highway", "paper"), ["collect.workers=16"])
    assert other.collect.workers == 16
    assert C.stage_hash(base, "collect") == C.stage_hash(other, "collect")
    assert C.stage_hash(base, "collect") != C.stage_hash(
        C.apply_overrides(PR.make_config("highway", "paper"), ["collect.seed=3"]), "collect")
    with pytest.raises(C.ConfigError, match="collect.workers"):
        C.validate(C.apply_overrides(PR.make_config("highway", "paper"), ["collect.workers=-1"]))
    # stretch-reach's collect section is its own and has no workers
    with pytest.raises(C.ConfigError, match="collect.workers: unknown key; expected one of"):
        C.validate(C.apply_overrides(PR.make_config("stretch-reach", "quick"), ["collect.workers=2"]))
