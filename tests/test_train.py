"""Properties of the training engine (mqvae_jax.vae.train).

One tiny layout (4 seeds, |Z| = 4, 32 train tuples, batch 8 -> 4 steps per epoch, 3
epochs, a NaN planted in seed index 1 at epoch 2, step 1) is compiled once in this process
and once in a 4-device subprocess (started first so both compile at the same time); every
test reuses those runs.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from mqvae_jax.core import data
from mqvae_jax import vae as train
from mqvae_jax.experiment import figures, train_cli
from mqvae_jax.experiment.presets import qvae_preset as preset

QC = preset("highway", "qvae")
TC = train.TrainConfig(epochs=3, batch_size=8, num_seeds=4, seed=7, latent_dim=4, checkpoint_every=1,
                       keep_checkpoints=2, eval_batch_size=8, plant_nan=(1, 2, 1))
NAN_SEED = TC.seed + 1

# Run in a fresh interpreter: XLA_FLAGS must be set before jax creates its CPU backend.
# Run A trains uninterrupted on 4 devices; run B kills its own process with SIGKILL right
# after writing epoch 2's metrics (before that epoch's checkpoint), the worst moment.
SUBPROCESS = textwrap.dedent("""
    import json, os, signal, sys
    import jax
    from mqvae_jax import vae as train
    from mqvae_jax.experiment.presets import qvae_preset as preset
    ds, out_a, out_b, tc = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
    tc = train.TrainConfig.from_dict(tc)
    print(json.dumps({"device_count": jax.device_count()}), flush=True)
    train.train_vae(ds, out_a, preset("highway", "qvae"), tc, progress=False)
    def kill(name, epoch):
        if name == "metrics_written" and epoch == 2:
            os.kill(os.getpid(), signal.SIGKILL)
    train.train_vae(ds, out_b, preset("highway", "qvae"), tc, progress=False, on_event=kill)
""")


def rows_by_key(run_dir):
    rows = train.read_metrics(run_dir)
    keyed = {(r["epoch"], r["seed"]): r for r in rows}
    assert len(keyed) == len(rows), "duplicate (epoch, seed) rows in metrics.jsonl"
    return keyed


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds")
    data.save_dataset(d, {"train": data.synthetic_dataset(32, seed=0), "val": data.synthetic_dataset(12, seed=1),
                          "test": data.synthetic_dataset(8, seed=2)}, {"task": "synthetic"})
    return d


@pytest.fixture(scope="module")
def sharded(dataset_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("sharded")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(
        [sys.executable, "-c", SUBPROCESS, str(dataset_dir), str(root / "a"), str(root / "b"),
         json.dumps(TC.to_dict())],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    state = {"proc": proc, "root": root}

    def wait():
        if "rc" not in state:
            out, err = proc.communicate(timeout=900)
            state.update(rc=proc.returncode, out=out, err=err)
        return state

    yield wait
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def reference(dataset_dir, sharded, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    summary = train.train_vae(dataset_dir, out, QC, TC, progress=False)
    return out, summary


def test_divergence_guard_stops_only_the_poisoned_seed_and_median_uses_the_rest(reference):
    out, summary = reference
    assert summary == json.loads((out / "summary.json").read_text())
    assert "temperature" not in summary  # explicit q values: no temperature rule ran
    (div,) = summary["diverged"]
    assert (div["seed"], div["epoch"], div["step"], div["global_step"]) == (NAN_SEED, 2, 1, 5)
    # NaN planted in the vector input: the encoder output is the first term to blow up.
    assert div["term"] == "z_mean" and "seed 8" in div["message"] and "step 1" in div["message"]

    rows = rows_by_key(out)
    live = [s for s in summary["seeds"] if s != NAN_SEED]
    assert set(rows) == {(e, s) for e in (1, 2, 3) for s in live} | {(1, NAN_SEED)}
    for r in rows.values():
        assert set(train.VAL_METRICS) <= set(r) and "train_loss" in r
        assert all(np.isfinite(v) for v in r.values()), r
        assert 0 <= r["active_dims"] <= TC.latent_dim and -0.01 <= r["hoyer"] <= 1.01
        assert r["img_mse"] < 1.0 and r["kl"] >= 0
    assert rows[(1, NAN_SEED)]["train_steps_ok"] == 4
    # own init and own data order per seed: no two seeds share numbers
    assert len({rows[(1, s)]["train_loss"] for s in summary["seeds"]}) == TC.num_seeds

    # the median is taken over the seeds that finished, by final validation loss
    final = {s: rows[(3, s)]["loss"] for s in live}
    assert summary["median_seed"] == sorted(live, key=final.get)[1]
    assert all(summary["final_val_loss"][str(s)] == final[s] for s in live)

    # the diverged seed keeps its last finite parameters in the checkpoint
    mngr = train.checkpoint_manager(out / "checkpoints", TC.keep_checkpoints)
    assert mngr.all_steps() == [2, 3]  # keep_checkpoints = 2
    import orbax.checkpoint as ocp

    st = mngr.restore(3, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    i = summary["seeds"].index(NAN_SEED)
    assert list(np.asarray(st["alive"])) == [s != NAN_SEED for s in summary["seeds"]]
    assert int(np.asarray(st["steps"])[i]) == 4 + 1  # epoch 1 + step 0 of epoch 2
    assert all(np.isfinite(np.asarray(x)[i]).all() for x in jax.tree.leaves(st["params"]))
    mngr.close()

    cfg = json.loads((out / "config.json").read_text())
    assert train.TrainConfig.from_dict(cfg["train"]) == TC and cfg["label"] == "q-VAE"


def test_median_model_reloads_and_matches_the_engines_validation_numbers(reference, dataset_dir):
    out, summary = reference
    model, params = train.load_vae(out)
    val = data.load_split(dataset_dir / "val.npz")
    z_mean, z_log_std = train.encode_dataset(model, params, val["img"], val["vec"], batch_size=5)
    assert z_mean.shape == z_log_std.shape == (12, TC.latent_dim) and np.isfinite(z_mean).all()
    img, vec = train.reconstruct(model, params, val["img"], val["vec"], batch_size=5)
    assert img.shape == val["img"].shape and vec.shape == val["vec"].shape
    assert 0.0 <= img.min() and img.max() <= 1.0
    # the standalone API reproduces the in-program validation metrics of the median seed
    final = summary["final_val"][str(summary["median_seed"])]
    from mqvae_jax.core import latent

    np.testing.assert_allclose(float(latent.hoyer_sparsity(z_mean)), final["hoyer"], rtol=1e-4)
    assert int(latent.active_mask(z_mean).sum()) == final["active_dims"]
    np.testing.assert_allclose(np.mean((img - val["img"] / 255.0) ** 2), final["img_mse"], rtol=1e-4)
    np.testing.assert_allclose(np.mean((vec - val["vec"]) ** 2), final["vec_mse"], rtol=1e-4)


def test_resume_after_interruption_reproduces_the_uninterrupted_run_bit_for_bit(reference, dataset_dir, tmp_path):
    ref, ref_summary = reference

    class Killed(Exception):
        pass

    def interrupt(name, epoch):  # after epoch 2's metrics, before its checkpoint
        if name == "metrics_written" and epoch == 2:
            raise Killed

    out = tmp_path / "run"
    with pytest.raises(Killed):
        train.train_vae(dataset_dir, out, QC, TC, progress=False, on_event=interrupt)
    assert {r["epoch"] for r in train.read_metrics(out)} == {1, 2}
    summary = train.train_vae(dataset_dir, out, QC, TC, progress=False)
    assert summary["resumed_from_epoch"] == 1
    assert (out / "metrics.jsonl").read_text() == (ref / "metrics.jsonl").read_text()
    for k in ("median_seed", "diverged", "final_val_loss", "final_val"):
        assert summary[k] == ref_summary[k], k
    a, b = train.load_vae(out)[1], train.load_vae(ref)[1]
    assert _same_values(a, b)

    # resuming a finished run trains nothing and reports the same
    again = train.train_vae(dataset_dir, out, QC, TC, progress=False)
    assert again["epochs_run_this_call"] == 0 and again["median_seed"] == ref_summary["median_seed"]

    # a different configuration in the same folder is refused, naming the field
    with pytest.raises(train.CheckpointError, match="beta"):
        train.train_vae(dataset_dir, out, QC.replace(beta=12.0), TC, progress=False)
    # a damaged latest checkpoint: the intact older one is used (epoch 3 trained again, same result)
    for f in (out / "checkpoints" / "3" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    again = train.train_vae(dataset_dir, out, QC, TC, progress=False)
    assert again["resumed_from_epoch"] == 2 and again["final_val_loss"] == ref_summary["final_val_loss"]
    assert (out / "metrics.jsonl").read_text() == (ref / "metrics.jsonl").read_text()
    # with every checkpoint damaged: one CheckpointError naming them
    for step in ("2", "3"):
        for f in (out / "checkpoints" / step / "state").rglob("*"):
            if f.is_file():
                f.write_bytes(b"garbage")
    with pytest.raises(train.CheckpointError, match="no intact checkpoint.*checkpoints/3.*checkpoints/2"):
        train.train_vae(dataset_dir, out, QC, TC, progress=False)
    # a damaged or missing median model too
    for f in (out / "median" / "params").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(train.CheckpointError, match="median"):
        train.load_vae(out)
    with pytest.raises(train.CheckpointError, match="no median model"):
        train.load_vae(tmp_path)


def test_four_device_sharding_matches_one_device_and_survives_sigkill(reference, sharded, dataset_dir):
    ref, ref_summary = reference
    res = sharded()
    assert res["rc"] == -signal.SIGKILL, res["err"][-3000:]
    assert json.loads(res["out"].splitlines()[0])["device_count"] == 4
    a, b = res["root"] / "a", res["root"] / "b"
    summary_a = json.loads((a / "summary.json").read_text())
    assert summary_a["devices"] == 4 and ref_summary["devices"] == 1
    assert summary_a["median_seed"] == ref_summary["median_seed"]
    assert summary_a["diverged"] == ref_summary["diverged"]
    ra, rr = rows_by_key(a), rows_by_key(ref)
    assert ra.keys() == rr.keys()
    for k in rr:  # same program split over devices: equal up to float32 summation order
        for m, v in rr[k].items():
            np.testing.assert_allclose(ra[k][m], v, rtol=2e-5, atol=1e-6, err_msg=f"{k} {m}")

    # run B was SIGKILLed after writing epoch 2's metrics; resume it here on one device
    assert not (b / "summary.json").exists()
    assert sorted({r["epoch"] for r in train.read_metrics(b)}) == [1, 2]
    summary_b = train.train_vae(dataset_dir, b, QC, TC, progress=False)
    assert summary_b["resumed_from_epoch"] == 1 and summary_b["devices"] == 1
    rb = rows_by_key(b)
    assert rb.keys() == rr.keys()
    for k in rr:
        for m, v in rr[k].items():
            np.testing.assert_allclose(rb[k][m], v, rtol=2e-5, atol=1e-6, err_msg=f"{k} {m}")
    assert summary_b["median_seed"] == ref_summary["median_seed"]


def _raw_state(run_dir, step):
    """Checkpoint ``step`` as orbax reads it, without the engine's checks."""
    import orbax.checkpoint as ocp

    mngr = train.checkpoint_manager(run_dir / "checkpoints", TC.keep_checkpoints)
    try:
        return mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    finally:
        mngr.close()


def _same_values(a, b) -> bool:
    """Every leaf of trees ``a`` and ``b`` equal, bit for bit."""
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _alter_silently(run_dir, item, scratch):
    """Checkpoint 3 of ``run_dir`` with one value of ``item`` changed and everything else as saved:
    its ``state`` item rewritten by orbax itself (so it reads back without an error), its ``meta``
    item, with the checksums, untouched. That is what a flipped byte in a compressed chunk does
    (decodes to a wrong value without an error), made deterministic: a search for such a byte
    depends on tensorstore's chunk layout and took minutes on some hosts."""
    import orbax.checkpoint as ocp

    raw = _raw_state(run_dir, 3)
    leaves, treedef = jax.tree_util.tree_flatten(raw[item])
    i = next(j for j, x in enumerate(leaves) if np.issubdtype(np.asarray(x).dtype, np.floating) and np.size(x))
    leaf = np.array(leaves[i])
    leaf.flat[0] += 1.0
    leaves[i] = leaf
    raw[item] = jax.tree_util.tree_unflatten(treedef, leaves)
    mngr = ocp.CheckpointManager(scratch.absolute(), item_names=("state",),
                                 options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False))
    mngr.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave(raw)))
    mngr.wait_until_finished()
    mngr.close()
    target = run_dir / "checkpoints" / "3" / "state"
    shutil.rmtree(target)
    shutil.copytree(scratch / "3" / "state", target)


@pytest.mark.parametrize("item", ["params", "opt_state"])
def test_silently_altered_checkpoint_content_is_detected_and_the_older_checkpoint_used(reference, dataset_dir,
                                                                                       tmp_path, capfd, item):
    ref, ref_summary = reference
    out = tmp_path / "run"
    shutil.copytree(ref, out)
    _alter_silently(out, item, tmp_path / "scratch")
    # the corruption nothing but the checksum notices: orbax reads it, and only ``item`` differs
    truth, got = _raw_state(ref, 3), _raw_state(out, 3)
    assert {k for k in truth if not _same_values(truth[k], got[k])} == {item}
    capfd.readouterr()
    summary = train.train_vae(dataset_dir, out, QC, TC, progress=False)
    err = capfd.readouterr().err
    assert f"checkpoints/3: {item} content does not match the checksum" in err
    assert "resumed from the intact checkpoint of epoch 2" in err
    # epoch 3 trained again from the intact epoch 2: the run ends as the uncorrupted one
    assert summary["resumed_from_epoch"] == 2 and summary["final_val_loss"] == ref_summary["final_val_loss"]
    assert (out / "metrics.jsonl").read_text() == (ref / "metrics.jsonl").read_text()
    assert _same_values(_raw_state(out, 3), _raw_state(ref, 3))


def test_cli_reports_unusable_checkpoints_in_one_line_without_orbax_noise(reference, dataset_dir, tmp_path):
    ref, _ = reference
    out = tmp_path / "run"
    shutil.copytree(ref, out)
    for step in ("2", "3"):  # truncated data files: the case that made orbax print its event-loop errors
        for f in (out / "checkpoints" / step / "state").rglob("d/*"):
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    argv = ["--data", str(dataset_dir), "--out", str(out), "--task", "highway", "--method", "qvae", "--seeds", "4",
            "--epochs", "3", "--seed", "7", "--no-progress"]
    for k in ("batch_size=8", "latent_dim=4", "checkpoint_every=1", "keep_checkpoints=2", "eval_batch_size=8",
              "plant_nan=1,2,1"):
        argv += ["--set", k]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p = subprocess.run([sys.executable, "-m", "mqvae_jax", "train", *argv], env=env, capture_output=True, text=True,
                       timeout=600)
    lines = [x for x in p.stderr.strip().splitlines() if not x.startswith("Failed to import")]  # mujoco's warp notice
    assert p.returncode == 4, p.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("mqvae train: error: ") and "no intact checkpoint" in lines[0]
    assert "Event loop is closed" not in p.stderr and "Traceback" not in p.stderr


def test_the_orbax_noise_filter_drops_unretrieved_tensorstore_errors_and_keeps_other_asyncio_reports(caplog):
    """A failed restore leaves sibling read tasks whose tensorstore errors nobody retrieves;
    asyncio logs each when the task is collected. Only those reports are dropped."""
    import asyncio
    import gc

    from mqvae_jax.vae.checkpoints import quiet_orbax_event_loop_noise

    async def fail(msg):
        raise ValueError(msg)

    def leave_unretrieved(msg):
        loop = asyncio.new_event_loop()
        task = loop.create_task(fail(msg))
        loop.run_until_complete(asyncio.sleep(0))  # the task runs and fails; nobody awaits it
        loop.close()
        del task
        gc.collect()

    quiet_orbax_event_loop_noise()
    leave_unretrieved("OUT_OF_RANGE: Error reading chunk [tensorstore_spec='{\"driver\":\"zarr\"}']")
    assert not [r for r in caplog.records if r.name == "asyncio"]
    leave_unretrieved("a bug elsewhere")
    (rec,) = [r for r in caplog.records if r.name == "asyncio"]
    assert rec.getMessage().startswith("Task exception was never retrieved") and "a bug elsewhere" in str(rec.exc_info[1])


def _bad_dataset(src, dst, split, key, fn):
    shutil.copytree(src, dst)
    arrays = dict(np.load(src / f"{split}.npz"))
    arrays[key] = fn(arrays[key])
    np.savez(dst / f"{split}.npz", **arrays)  # bypasses save_split's validation on purpose
    return dst


@pytest.mark.parametrize("split,key,fn,match", [
    ("train", "vec", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 3, np.nan, a).astype(np.float32),
     "train/vec: .*NaN"),
    ("val", "img", lambda a: a.astype(np.float32), "val/img: dtype must be uint8"),
    ("train", "img", lambda a: a[:, :32], "train/img: shape"),
    ("train", "vec", lambda a: np.full_like(a, np.inf), "train/vec: .*NaN/inf"),
])
def test_bad_dataset_files_are_refused_naming_the_array(dataset_dir, tmp_path, split, key, fn, match):
    bad = _bad_dataset(dataset_dir, tmp_path / "bad", split, key, fn)
    with pytest.raises(data.DatasetError, match=match):
        train.train_vae(bad, tmp_path / "run", QC, TC, progress=False)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_truncated_file_and_bad_configs_are_refused(dataset_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(dataset_dir, bad)
    raw = (bad / "train.npz").read_bytes()
    (bad / "train.npz").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(data.DatasetError, match="train.npz"):
        train.train_vae(bad, tmp_path / "run", QC, TC, progress=False)
    with pytest.raises(ValueError, match="batch_size: 64 exceeds"):
        train.train_vae(dataset_dir, tmp_path / "run", QC, TC.replace(batch_size=64), progress=False)
    with pytest.raises(ValueError, match="plant_nan"):
        TC.replace(plant_nan=(9, 1, 0)).validate()
    with pytest.raises(ValueError, match="num_seeds"):
        TC.replace(num_seeds=0).validate()
    with pytest.raises(ValueError, match="conv_impl"):
        TC.replace(conv_impl="cudnn").validate()
    with pytest.raises(ValueError, match="compute_dtype"):
        TC.replace(compute_dtype="float16").validate()
    # float32 is the default: fingerprints of runs saved before the field existed still match
    res = {"qvae": {}, "model": {}, "dataset": {k: 0 for k in ("n_train", "n_val", "train_fingerprint",
                                                               "val_fingerprint")}}
    old = {k: v for k, v in TC.to_dict().items() if k != "compute_dtype"}
    fp = lambda t: train.run_fingerprint({**res, "train": t})  # noqa: E731
    assert fp(TC.to_dict()) == fp(old) != fp(TC.replace(compute_dtype="bfloat16").to_dict())
    qc, tc = train_cli.apply_overrides(QC, TC, ["beta=20", "latent_dim=30", "q_c=0.99,0.999", "conv_impl=xla"])
    assert qc.beta == 20.0 and tc.latent_dim == 30 and qc.q_c == (0.99, 0.999) and tc.conv_impl == "xla"
    with pytest.raises(ValueError, match="unknown key"):
        train_cli.apply_overrides(QC, TC, ["nope=1"])


def test_learning_curve_plot_and_cli_summary(reference, tmp_path):
    out, _ = reference
    png = tmp_path / "curves.png"
    assert figures.plot_main([str(out), str(out), "--out", str(png), "--labels", "q-VAE,copy"]) == 0
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(train.TrainingError, match="no metric"):
        figures.plot_learning_curves([out], png, metrics=("nope",))


def test_per_seed_loader_returns_the_median_model_for_the_median_seed(reference):
    out, summary = reference
    _, median = train.load_vae(out)
    _, same = train.load_vae(out, seed=summary["median_seed"])
    for a, b in zip(jax.tree.leaves(median), jax.tree.leaves(same)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = next(s for s in summary["seeds"] if s not in (summary["median_seed"], NAN_SEED))
    _, p_other = train.load_vae(out, seed=other)
    assert not _same_values(median, p_other)
    with pytest.raises(train.CheckpointError, match="diverged"):
        train.load_vae(out, seed=NAN_SEED)
    with pytest.raises(train.CheckpointError, match="not a seed"):
        train.load_vae(out, seed=10_000)


def test_vector_standardisation_is_recorded_and_the_loaded_model_uses_it(dataset_dir, tmp_path):
    tc = TC.replace(num_seeds=1, epochs=1, plant_nan=None, vec_standardize=True)
    out = tmp_path / "std"
    summary = train.train_vae(dataset_dir, out, QC, tc, progress=False)
    vec = data.load_split(dataset_dir / "train.npz")["vec"].astype(np.float64)
    loc, scale = json.loads((out / "config.json").read_text())["model"]["vec_norm"]
    np.testing.assert_allclose(loc, vec.mean(0), rtol=1e-6)
    np.testing.assert_allclose(scale, vec.std(0), rtol=1e-6)
    model, params = train.load_vae(out)
    assert model.vec_loc == tuple(loc) and model.vec_scale == tuple(scale)
    _, same = train.load_vae(out, seed=summary["median_seed"])
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(same)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Without the option nothing is recorded, so earlier runs keep their config and fingerprint.
    plain = train.train_vae(dataset_dir, tmp_path / "plain", QC, tc.replace(vec_standardize=False), progress=False)
    assert "vec_norm" not in json.loads((tmp_path / "plain" / "config.json").read_text())["model"]
    assert plain["median_seed"] is not None
