"""Run folders that cannot be corrupted: a busy folder refused (the lock itself: tests/test_lock.py),
atomic and verified outputs, stages that are complete only when their outputs are valid, and
one-line errors with an exit code per kind.

The fast tests use stub stages or no training at all; the module fixture ``vae_run`` trains the
tiny preset's q-VAE once (real train-vae stage on a synthetic dataset) and the tests around it
reuse that folder."""

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mqvae_jax import vae
from mqvae_jax.core import data
from mqvae_jax.experiment import config as C
from mqvae_jax.experiment import errors as E
from mqvae_jax.experiment import layout as L
from mqvae_jax.experiment import lock as LK
from mqvae_jax.experiment import pipeline as P
from mqvae_jax.experiment import presets as PR
from mqvae_jax.experiment import stages as S
from mqvae_jax.experiment import train_cli

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
ONE_METHOD = ["--set", "train.methods=qvae", "--set", "evaluate.combos=qvae:masked"]


def _mqvae(*args, timeout=300):
    """``python -m mqvae_jax ARGS`` in a fresh process: ``(rc, stdout, stderr)``."""
    p = subprocess.run([sys.executable, "-m", "mqvae_jax", *args], env=ENV, capture_output=True, text=True,
                       timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def _synthetic_dataset(folder, n_train=64):
    data.save_dataset(folder, {"train": data.synthetic_dataset(n_train, vec_dim=4, seed=0),
                               "val": data.synthetic_dataset(16, vec_dim=4, seed=1),
                               "test": data.synthetic_dataset(24, vec_dim=4, seed=2)}, {"task": "synthetic"})


def _fake_collect(ctx):
    _synthetic_dataset(ctx.dir / "dataset")
    return {}


def _cfg(*overrides):
    return C.validate(C.apply_overrides(PR.make_config("stretch-reach", "tiny"), list(overrides)))


def _tree_state(folder: Path) -> dict:
    """``{relative path: (size, sha256)}`` of every file under ``folder``."""
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, P._sha256_file(p))
            for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- atomic writes


def test_atomic_writes_respect_the_umask_and_keep_an_existing_mode(tmp_path):
    old = os.umask(0o027)
    try:
        data.atomic_write_text(tmp_path / "a.json", "{}")
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640  # mkstemp alone: 0600
        os.chmod(tmp_path / "a.json", 0o604)
        data.atomic_write_text(tmp_path / "a.json", "[]")
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o604
    finally:
        os.umask(old)


def test_a_killed_writer_leaves_a_temp_file_that_the_next_dataset_write_removes(tmp_path):
    folder = tmp_path / "dataset"
    folder.mkdir()
    # a writer SIGKILLed inside atomic_write (as a collect killed while saving a split)
    code = textwrap.dedent(f"""
        import time
        from mqvae_jax.core import data
        data.atomic_write({str(folder / 'train.npz')!r}, lambda tmp: time.sleep(60))
    """)
    child = subprocess.Popen([sys.executable, "-c", code], env=ENV)
    for _ in range(600):
        if list(folder.glob(".*.tmp")):
            break
        time.sleep(0.05)
    (left,) = list(folder.glob(".*.tmp"))
    assert left.stat().st_size == 0 and f".{child.pid}." in left.name
    # a live writer's temporary file is not touched
    assert data.remove_stale_temp_files(folder) == [] and left.exists()
    child.send_signal(signal.SIGKILL)
    child.wait()
    _synthetic_dataset(folder)  # the next run's save removes the dead writer's leftover
    assert not left.exists() and not list(folder.glob(".*.tmp"))
    data.load_dataset(folder)


# --------------------------------------------------------------------------- one-line errors


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds")
    _synthetic_dataset(d, n_train=32)
    return d


def _bad_copy(src, dst, how):
    shutil.copytree(src, dst)
    if how == "missing meta.json":
        (dst / "meta.json").unlink()
        return dst
    if how == "truncated":
        raw = (dst / "train.npz").read_bytes()
        (dst / "train.npz").write_bytes(raw[: len(raw) // 3])
        return dst
    arrays = dict(np.load(src / "train.npz"))
    if how == "NaN":
        arrays["vec"][3, 1] = np.nan
    elif how == "dtype":
        arrays["img"] = arrays["img"].astype(np.float32)
    elif how == "shape":
        arrays["img"] = arrays["img"][:, :32]
    np.savez(dst / "train.npz", **arrays)  # bypasses save_split's validation on purpose
    return dst


@pytest.mark.parametrize("how, match", [("NaN", "train/vec: 1 NaN/inf"), ("dtype", "train/img: dtype must be uint8"),
                                        ("shape", "train/img: shape"), ("truncated", "train.npz: not a readable"),
                                        ("missing meta.json", "meta.json: file not found")])
def test_each_bad_dataset_is_one_line_with_the_dataset_exit_code(dataset_dir, tmp_path, capsys, how, match):
    bad = _bad_copy(dataset_dir, tmp_path / "bad", how)
    argv = ["--data", str(bad), "--out", str(tmp_path / "run"), "--task", "highway", "--method", "qvae",
            "--seeds", "2", "--epochs", "1", "--set", "batch_size=8", "--set", "latent_dim=4", "--no-progress"]
    rc = train_cli.cli_main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == E.EXIT_CODES["dataset"] == 3
    assert len(err.splitlines()) == 1 and err.startswith("mqvae train: error: ") and match in err, err
    assert "Traceback" not in err and not (tmp_path / "run").exists()  # refused: no empty --out left
    with pytest.raises(data.DatasetError, match=match):  # --debug: the exception itself
        train_cli.cli_main(argv + ["--debug"])


def test_train_cli_with_every_seed_diverged_exits_with_the_training_code_in_one_line(dataset_dir, tmp_path, capsys):
    argv = ["--data", str(dataset_dir), "--out", str(tmp_path / "run"), "--task", "highway", "--method", "qvae",
            "--seeds", "2", "--epochs", "1", "--set", "batch_size=8", "--set", "latent_dim=4",
            "--set", "learning_rate=1e8", "--no-progress"]
    rc = train_cli.cli_main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == E.EXIT_CODES["training"] == 5, err
    # the divergence guard's per-seed reports come first (progress, not errors); the error is one line
    errors = [ln for ln in err.splitlines() if ln.startswith("mqvae train: error: ")]
    assert len(errors) == 1 and err.splitlines()[-1] == errors[0] and "every seed diverged" in errors[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "run" / "median").exists()  # no model pretends to be the median


def test_config_errors_name_the_key_in_one_line(tmp_path, capsys):
    base = ["--data", str(tmp_path), "--out", str(tmp_path / "run"), "--task", "highway", "--method", "qvae"]
    assert train_cli.cli_main(base + ["--set", "learning_rate=1e-3,2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "mqvae train: error: learning_rate: expected a number, got '1e-3,2'"
    assert train_cli.cli_main(base + ["--set", "q=1.5"]) == 2  # a sparsity-condition / range error
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mqvae train: error: q")
    assert not (tmp_path / "run").exists()

    run = ["stretch-reach", "--preset", "tiny", "--no-progress"]
    assert P.run_main(run + ["--out", str(tmp_path / "r"), "--set", "train.learning_rate=1e-3,2"]) == 2
    assert "train.learning_rate: expected a number" in capsys.readouterr().err
    assert P.run_main(run + ["--out", str(tmp_path / "r"), "--set", "methods.qvae.q_c=0.95"]) == 2
    err = capsys.readouterr().err
    assert "methods.qvae.q_c: needs one entry per observation class" in err and "zeta" not in err
    (tmp_path / "afile").write_text("x")
    assert P.run_main(run + ["--out", str(tmp_path / "afile")]) == 2
    assert capsys.readouterr().err.strip() == f"mqvae run: error: --out: {tmp_path / 'afile'} is a file, not a run folder"
    assert P.analyze_main(["--out", str(tmp_path / "afile")]) == 2
    assert "is a file, not a run folder" in capsys.readouterr().err
    assert train_cli.cli_main(["--data", str(tmp_path), "--out", str(tmp_path / "afile"), "--task", "highway",
                               "--method", "qvae"]) == 2
    assert "is a file, not a run folder" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_exit_codes_are_distinct_per_kind():
    from mqvae_jax.core.losses import SparsityConditionError
    from mqvae_jax.world import WorldModelError

    kinds = {E.error_kind(e) for e in (C.ConfigError("a", "b"), SparsityConditionError("q", "x"), ValueError("x"))}
    assert kinds == {"config"}
    cases = {data.DatasetError("x"): "dataset", vae.CheckpointError("x"): "checkpoint",
             vae.CorruptCheckpointError("x"): "checkpoint", WorldModelError("x"): "checkpoint",
             vae.TrainingError("x"): "training", S.StageError("x"): "stage", LK.LockError("x"): "locked"}
    assert {E.error_kind(e) for e in cases} == set(cases.values())
    assert all(E.error_kind(e) == k for e, k in cases.items())
    assert len(set(E.EXIT_CODES.values())) == len(E.EXIT_CODES)
    assert E.error_kind(KeyError("a bug")) is None  # not ours: the traceback stays


# --------------------------------------------------------------------------- stages: swap, verify, fingerprint


@pytest.fixture
def stub_run(tmp_path, monkeypatch):
    """A pipeline whose collect writes a real dataset and whose other stages are stubs."""
    calls = {s: 0 for s in C.STAGES}

    def make(stage):
        def fn(ctx):
            calls[stage] += 1
            if stage == "collect":
                return _fake_collect(ctx)
            (ctx.dir / "out.json").write_text(json.dumps({"stage": stage, "cfg": C.stage_config(ctx.cfg, stage)}))
            return {}
        return fn

    monkeypatch.setattr(P, "STAGE_FUNCS", {s: make(s) for s in C.STAGES})
    monkeypatch.setattr(P, "STAGE_CHECKS", {})
    P.run_pipeline(_cfg(), tmp_path, progress=False)
    return tmp_path, calls


def test_a_same_size_byte_flip_in_the_dataset_makes_collect_stale(stub_run):
    root, calls = stub_run
    f = root / "collect" / "dataset" / "train.npz"
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    f.write_bytes(bytes(raw))
    status, info = P.stage_status(root, _cfg(), "collect")
    assert status == "stale" and "changed content" in info["why"]
    res = P.run_pipeline(_cfg(), root, progress=False)
    assert not res["collect"].skipped and calls["collect"] == 2
    data.load_dataset(root / "collect" / "dataset")


def test_a_bad_config_on_a_finished_run_deletes_nothing(stub_run, capsys):
    root, calls = stub_run
    before = _tree_state(root / "train-vae")
    rc = P.run_main(["stretch-reach", "--preset", "tiny", "--out", str(root), "--no-progress", "--stages", "train-vae",
                     "--set", "train.batch_size=100000"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mqvae run: error: train.batch_size: 100000 exceeds the 64 training tuples"), err
    assert _tree_state(root / "train-vae") == before and calls["train-vae"] == 1
    assert not P.partial_dir(root, "train-vae").exists()


def test_a_failing_rerun_keeps_the_previous_complete_outputs(stub_run):
    root, calls = stub_run
    before = _tree_state(root / "analyze")

    def crash(ctx):
        (ctx.dir / "out.json").write_text("half")
        raise RuntimeError("killed mid-stage")

    P.STAGE_FUNCS["analyze"] = crash
    with pytest.raises(RuntimeError, match="killed mid-stage"):
        P.run_stage("analyze", _cfg("analyze.threshold=0.2"), root, progress=False)
    assert _tree_state(root / "analyze") == before  # the complete outputs are untouched
    assert (P.partial_dir(root, "analyze") / "out.json").read_text() == "half"
    # a swap killed between its two renames is finished or undone on the next run
    os.replace(root / "analyze", root / ".analyze.old")
    P._recover(root, "analyze")
    assert _tree_state(root / "analyze") == before and not (root / ".analyze.old").exists()


def test_content_fingerprints_ignore_serialisation_and_timings(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
    np.savez(a / "x.npz", w=np.arange(5.0))
    np.savez_compressed(b / "x.npz", w=np.arange(5.0))  # other bytes, the same array
    assert P._sha256_file(a / "x.npz") != P._sha256_file(b / "x.npz")
    (a / "summary.json").write_text(json.dumps({"median_seed": 1, "train_wall_s": 3.2, "images_per_s": 100}))
    (b / "summary.json").write_text(json.dumps({"images_per_s": 7, "median_seed": 1, "train_wall_s": 9.9}, indent=2))
    assert P.content_manifest(a) == P.content_manifest(b)
    np.savez(b / "x.npz", w=np.arange(5.0) + 1e-7)
    assert P.content_manifest(a)["x.npz"] != P.content_manifest(b)["x.npz"]
    (b / "summary.json").write_text(json.dumps({"median_seed": 2}))
    assert P.content_manifest(a)["summary.json"] != P.content_manifest(b)["summary.json"]


# --------------------------------------------------------------------------- real training


@pytest.fixture(scope="module")
def vae_run(tmp_path_factory):
    """The tiny preset's q-VAE (2 seeds, 2 epochs, a checkpoint per epoch) trained through the real
    train-vae stage by ``mqvae run`` in this process, while a second ``mqvae run`` on the same
    folder is started (in its own process) during epoch 1."""
    root = tmp_path_factory.mktemp("vae_run")
    mp = pytest.MonkeyPatch()
    mp.setitem(P.STAGE_FUNCS, "collect", _fake_collect)
    second = {}
    real_train = vae.train_vae

    def train_and_race(*args, **kw):
        def on_event(name, epoch):
            if name == "metrics_written" and epoch == 1 and not second:
                second["result"] = _mqvae("run", "stretch-reach", "--preset", "tiny", "--out", str(root),
                                          "--no-progress", "--stages", "collect,train-vae", *ONE_METHOD,
                                          "--set", "train.epochs=2")
                second["config"] = (root / "config.json").read_text()
        return real_train(*args, on_event=on_event, **kw)

    mp.setattr(vae, "train_vae", train_and_race)
    argv = ["stretch-reach", "--preset", "tiny", "--out", str(root), "--no-progress", "--stages", "collect,train-vae",
            *ONE_METHOD, "--set", "train.epochs=2"]
    config_before = {}
    real_save = P.save_config

    def save_config(cfg, path, **kw):
        real_save(cfg, path, **kw)
        config_before.setdefault("text", Path(path).read_text())

    mp.setattr(P, "save_config", save_config)
    try:
        rc = P.run_main(argv)
    finally:
        mp.undo()
    return {"root": root, "rc": rc, "second": second, "config": config_before["text"], "argv": argv}


def test_a_second_run_on_a_busy_folder_is_refused_and_the_first_is_intact(vae_run):
    root = vae_run["root"]
    rc2, _, err2 = vae_run["second"]["result"]
    assert rc2 == E.EXIT_CODES["locked"], err2
    (line,) = [x for x in err2.strip().splitlines() if not x.startswith("Failed to import")]  # mujoco's warp notice
    assert line.startswith("mqvae run: error: ") and f"in use by pid {os.getpid()}" in line
    assert vae_run["second"]["config"] == vae_run["config"]  # the refused run wrote nothing
    assert vae_run["rc"] == 0
    cfg = _cfg("train.methods=qvae", "evaluate.combos=qvae:masked", "train.epochs=2")
    assert P.stage_status(root, cfg, "train-vae")[0] == "done"
    rows = vae.read_metrics(root / "train-vae" / "qvae")
    keys = [(r["epoch"], r["seed"]) for r in rows]
    assert len(keys) == len(set(keys)) == cfg.train.epochs * cfg.train.num_seeds
    assert not list(root.rglob("*.tmp")) and not P.partial_dir(root, "train-vae").exists()
    assert not (root / LK.LOCK_NAME).exists()
    vae.load_vae(root / "train-vae" / "qvae")


def test_force_rerun_with_identical_outputs_does_not_rerun_downstream(vae_run, monkeypatch):
    root = vae_run["root"]
    cfg = _cfg("train.methods=qvae", "evaluate.combos=qvae:masked", "train.epochs=2")
    calls = []

    def analyze_stub(ctx):
        calls.append(1)
        (ctx.dir / "out.json").write_text("analysis")

    monkeypatch.setitem(P.STAGE_FUNCS, "analyze", analyze_stub)
    P.run_pipeline(cfg, root, stages=["train-vae", "analyze"], progress=False)
    assert calls == [1]
    first = P.read_stage(root, "train-vae")
    res = P.run_pipeline(cfg, root, stages=["train-vae", "analyze"], force=["train-vae"], progress=False)
    assert not res["train-vae"].skipped and res["train-vae"].record["finished"] > first["finished"]
    # orbax wrote new files (new timestamps), the content is the same: analyze stays valid
    assert res["train-vae"].record["fingerprint"] == first["fingerprint"]
    assert res["analyze"].skipped and calls == [1]


def test_every_seed_diverging_fails_the_stage_and_a_rerun_retries_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(P.STAGE_FUNCS, "collect", _fake_collect)
    argv = ["stretch-reach", "--preset", "tiny", "--out", str(tmp_path), "--no-progress", *ONE_METHOD,
            "--set", "train.learning_rate=1e8"]
    assert P.run_main(argv + ["--stages", "collect,train-vae"]) == E.EXIT_CODES["stage"]
    err = capsys.readouterr().err
    (line,) = [x for x in err.splitlines() if x.startswith("mqvae run: error: ")]
    assert line.startswith("mqvae run: error: stage 'train-vae' failed, not marked done: qvae: every seed diverged, "
                           "no median model (seed 0: ") and line.endswith("; lower train.learning_rate, now 1e+08)")
    summary = json.loads((P.partial_dir(tmp_path, "train-vae") / "qvae" / "summary.json").read_text())
    # each seed counts as diverged with its cause: the guard's trip, or (here: the guard never
    # fired) a NaN / inf validation loss
    assert sorted(d["seed"] for d in summary["diverged"]) == summary["seeds"] == [0, 1]
    for d in summary["diverged"]:
        assert f"seed {d['seed']}: {d['cause']}" in line
        assert d["cause"].startswith("guard tripped on a non-finite ") or d["cause"] in ("NaN validation loss",
                                                                                        "inf validation loss")
    assert "NaN or Inf" not in err  # tensorboardX's warning per logged NaN: silenced without --debug
    assert P.read_stage(tmp_path, "train-vae") is None and not (tmp_path / "train-vae").exists()
    assert P.run_main(argv + ["--stages", "collect,train-vae"]) == E.EXIT_CODES["stage"]  # retried, not skipped
    assert "failed, not marked done" in capsys.readouterr().err
    assert P.run_main(argv + ["--stages", "analyze"]) == E.EXIT_CODES["stage"]
    assert "needs stage 'train-vae' first" in capsys.readouterr().err


def test_world_model_divergence_guard_stops_training_and_fails_the_check(tmp_path):
    from mqvae_jax import world as W

    rng = np.random.default_rng(0)
    z = rng.normal(size=(64, 3)).astype(np.float32)
    a = rng.uniform(-1, 1, size=(64, 2)).astype(np.float32)
    d = W.latent_transitions(z, np.tanh(z + 0.1 * a[:, :1]), a, -np.abs(z[:, 0]))
    cfg_of = lambda lr: W.WorldModelConfig(epochs=20, batch_size=16, dyn_lr=lr, dyn_hidden=(8,), rew_hidden=(8,))  # noqa: E731
    good, hist = W.train_world_model(d, d, cfg_of(1e-3), progress=False)
    assert hist["diverged_epoch"] is None
    bound = W.divergence_bound(good)
    assert np.mean(W.nll(good, d)["dyn"]) < bound["dyn"] == pytest.approx(3 * 0.5 * np.exp(14.0))
    # a learning rate of 1e12 stays finite (the guard does not fire) but its NLL is far above the bound
    huge, hist = W.train_world_model(d, d, cfg_of(1e12), progress=False)
    assert hist["diverged_epoch"] is None and np.mean(W.nll(huge, d)["dyn"]) > bound["dyn"]
    # 1e20 overflows: the guard records the epoch and the model keeps finite parameters
    bad, hist = W.train_world_model(d, d, cfg_of(1e20), progress=False)
    div = hist["diverged_epoch"]
    assert div is not None and div < 19
    import jax

    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(bad.dyn_params))

    # the stage check reads what train-world wrote: a diverged seed or an NLL above the bound fails it
    cfg = _cfg("train.methods=qvae", "evaluate.combos=qvae:masked", "world.maskings=masked")
    ctx = S.StageContext(cfg=cfg, root=tmp_path, stage="train-world", progress=False)
    folder = tmp_path / "train-world" / "qvae_masked"
    folder.mkdir(parents=True)
    seed = {"seed_index": 0, "test_nll_dyn_mean": 2.0, "test_nll_rew_mean": 1.0, "nll_bound": bound,
            "diverged_epoch": None}
    (folder / "summary.json").write_text(json.dumps({"world_seeds": [seed]}))
    assert S.check_train_world(ctx) == []
    (folder / "summary.json").write_text(json.dumps({"world_seeds": [{**seed, "test_nll_dyn_mean": 1e31}]}))
    assert "above the divergence bound" in S.check_train_world(ctx)[0]
    (folder / "summary.json").write_text(json.dumps({"world_seeds": [{**seed, "diverged_epoch": div}]}))
    assert f"diverged at epoch {div}" in S.check_train_world(ctx)[0]


# --------------------------------------------------------------------------- stages never mix configs
#
# The fixture ``finished_run`` is one finished ``mqvae run stretch-reach --preset tiny`` (real
# stages) per test session; each test below works on a copy of it (tests/test_export.py too).

TINY = ["stretch-reach", "--preset", "tiny"]
_FINISHED: dict[str, Path] = {}


def build_finished_run(tmp_path_factory) -> Path:
    """The session's finished tiny run, made on first use (a fixture of each module that asks)."""
    if "root" not in _FINISHED:
        root = tmp_path_factory.mktemp("finished_run") / "RUN"
        assert P.run_main([*TINY, "--out", str(root), "--no-progress"]) == 0
        _FINISHED["root"] = root
    return _FINISHED["root"]


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    return build_finished_run(tmp_path_factory)


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _err(capsys) -> str:
    """The command's error line (mujoco's optional-import notice left out)."""
    lines = [x for x in capsys.readouterr().err.strip().splitlines() if not x.startswith("Failed to import")]
    assert len(lines) == 1, lines
    return lines[0]


def _no_partial(root: Path) -> bool:
    return not list(root.glob(".*.partial")) and not (root / LK.LOCK_NAME).exists()


def test_a_stage_refuses_an_upstream_stage_built_with_another_config(finished_run, tmp_path, capsys):
    x = _copy_run(finished_run, tmp_path / "X")
    # the config a failed `mqvae run --set train.learning_rate=1e6` leaves in config.json (the
    # failing training itself: test_every_seed_diverging_fails_the_stage_and_a_rerun_retries_it)
    assert P.run_main([*TINY, "--out", str(x), "--no-progress", "--set", "train.learning_rate=1e6",
                       "--stages", "collect"]) == 0
    before = _tree_state(x / "analyze")
    assert P.analyze_main(["--out", str(x), "--no-progress", "--set", "analyze.threshold=0.2"]) == 6
    assert _err(capsys) == (
        f"mqvae analyze: error: stage 'analyze' needs stage 'train-vae' of {x} up to date: it was built with another "
        "config (train.learning_rate: 0.0001 there, 1000000.0 now); `mqvae run stretch-reach --preset tiny --out "
        f"{x} --set train.learning_rate=1000000.0 --set analyze.threshold=0.2 --stages train-vae` reruns it")
    assert _tree_state(x / "analyze") == before and _no_partial(x)  # nothing recomputed from the lr 1e-4 models


def test_a_skipped_chain_never_reports_upstream_outputs_of_another_config(finished_run, tmp_path, capsys):
    x = _copy_run(finished_run, tmp_path / "X")
    before, config = _tree_state(x), (x / "config.json").read_bytes()
    rc = P.run_main([*TINY, "--out", str(x), "--no-progress", "--set", "train.epochs=2",
                     "--stages", "analyze,train-world,evaluate,report"])
    assert rc == 6
    assert _err(capsys) == (
        f"mqvae run: error: stage 'analyze' needs stage 'train-vae' of {x} up to date: it was built with another "
        f"config (train.epochs: 1 there, 2 now); `mqvae run stretch-reach --preset tiny --out {x} --set "
        "train.epochs=2 --stages train-vae` reruns it")
    # refused before anything was written: config.json and the report still say epochs 1
    assert _tree_state(x) == before and (x / "config.json").read_bytes() == config
    # the report alone is refused too: it is never made from a stage its config does not match
    assert P.report_main(["--out", str(x), "--no-progress", "--set", "world.epochs=1"]) == 6
    assert "stage 'report' needs stage 'train-world'" in _err(capsys)
    assert _tree_state(x) == before and _no_partial(x)


def _flip_byte(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))


def _bad_sizes(path: Path) -> None:
    meta = json.loads(path.read_text())
    meta["sizes"]["train"] = "abc"
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, rel, argv, why", [
    (_flip_byte, "analyze/qvae/latents.npz", ["run", *TINY, "--stages", "train-world"], "changed content (sha256)"),
    (lambda p: p.write_text("garbage{{"), "analyze/qvae/analysis.json", ["train-world", "--force"], "changed size"),
    (_bad_sizes, "collect/dataset/meta.json", ["train-vae", "--force"], "changed size")])
def test_a_stage_checks_the_upstream_files_it_reads(finished_run, tmp_path, capsys, edit, rel, argv, why):
    x = _copy_run(finished_run, tmp_path / "X")
    edit(x / rel)
    before = _tree_state(x)
    cmd, rest = argv[0], argv[1:]
    main = {"run": P.run_main, "train-world": P.train_world_main, "train-vae": P.train_vae_main}[cmd]
    assert main([*rest, "--out", str(x), "--no-progress"]) == E.EXIT_CODES["stage"]
    dep = rel.split("/")[0]
    line = _err(capsys)
    assert line.startswith(f"mqvae {cmd}: error: stage ") and f"needs stage {dep!r} of {x} up to date: " in line
    assert f"{x / rel} {why}; `mqvae run stretch-reach --preset tiny --out {x} --stages {dep}` reruns it" in line
    assert _tree_state(x) == before and _no_partial(x)


def test_the_loaders_name_the_file_in_the_projects_error(finished_run, tmp_path):
    from mqvae_jax.experiment import artifacts as A

    x = _copy_run(finished_run, tmp_path / "X")
    _flip_byte(x / "analyze" / "qvae" / "latents.npz")
    with pytest.raises(E.StageError, match=r"latents.npz: not a readable .npz file \(.*\); rerun the stage"):
        A.load_latents(x / "analyze" / "qvae" / "latents.npz")
    (x / "analyze" / "qvae" / "analysis.json").write_text("garbage{{")
    with pytest.raises(E.StageError, match=r"analysis.json: not valid JSON \(Expecting value: line 1 column 1"):
        A.load_analysis_record(x / "analyze" / "qvae" / "analysis.json")
    (x / "analyze" / "qvae" / "analysis.json").write_text(json.dumps({"mask": [True, "no"], "threshold": 0.15}))
    with pytest.raises(E.StageError, match=r"analysis.json: mask\[1\]: expected true or false, got 'no'"):
        A.load_analysis_record(x / "analyze" / "qvae" / "analysis.json")
    (x / "train-vae" / "qvae" / "summary.json").write_text(json.dumps({"median_seed": "1"}))
    with pytest.raises(E.StageError, match=r"summary.json: median_seed: expected an integer or null, got '1'"):
        L.median_seed(x, "qvae")
    _bad_sizes(x / "collect" / "dataset" / "meta.json")
    with pytest.raises(data.DatasetError, match=r"meta.json: sizes.train: expected an integer, got 'abc'"):
        S.preflight(_cfg(), x, "train-vae")  # what train-vae's preflight reads, without a TypeError


def _edit_config(path: Path, fn) -> None:
    d = json.loads(path.read_text())
    d = fn(d)
    path.write_text(json.dumps(d))


def _set_max_steps(d):
    d["config"]["evaluate"]["max_steps"] = 7
    return d


def _obsolete_key(d):
    d["config"]["collect"]["obsolete_knob"] = 3
    return d


@pytest.mark.parametrize("fn, message", [
    (lambda d: {k: v for k, v in d.items() if k != "task"},
     "no 'task' key; the file was altered: give TASK and --preset, or delete the run folder"),
    (lambda d: [1, 2], "expected a JSON object with task, preset, overrides and config, got list"),
    (lambda d: {**d, "task": "nope"}, "task: unknown task 'nope'"),
    (lambda d: {**d, "preset": "huge"}, "preset: unknown preset 'huge'"),
    (_set_max_steps, ("config.evaluate.max_steps is 7 but preset tiny with its overrides gives 3; the file is not "
                      "read for settings: pass the change with --set (`mqvae run stretch-reach --preset tiny --out "
                      "{x} --set evaluate.max_steps=7`), or delete the run folder")),
    (_obsolete_key, "config.collect.obsolete_knob: a key task stretch-reach no longer has; delete it from the file")])
def test_a_hand_edited_config_json_is_refused_never_rewritten(finished_run, tmp_path, capsys, fn, message):
    x = _copy_run(finished_run, tmp_path / "X")
    _edit_config(x / "config.json", fn)
    before = _tree_state(x)
    assert P.evaluate_main(["--out", str(x), "--no-progress"]) == E.EXIT_CODES["config"]
    assert _err(capsys).startswith(f"mqvae evaluate: error: {x / 'config.json'}: {message.format(x=x)}")
    assert _tree_state(x) == before and _no_partial(x)


def test_an_old_config_json_still_loads(finished_run, tmp_path, capsys):
    x = _copy_run(finished_run, tmp_path / "X")
    # a key the task's section no longer has, at the value every run had (config.LEGACY_KEYS)
    _edit_config(x / "config.json", lambda d: {**d, "config": {**d["config"], "collect": {
        **d["config"]["collect"], "workers": 0}}})
    cfg, out, overrides = P.resolve_config(None, None, [], str(x))
    assert cfg == _cfg() and overrides == [] and out == x
    assert P.evaluate_main(["--out", str(x), "--no-progress"]) == 0


def _read_only(folder: Path):
    """Make ``folder`` refuse new files, also to root (mode bits, else the immutable attribute);
    returns the undo, or None when neither works here."""
    folder.mkdir()
    os.chmod(folder, 0o555)
    if not _writable(folder):
        return lambda: os.chmod(folder, 0o755)
    chattr = subprocess.run(["chattr", "+i", str(folder)], capture_output=True, check=False)
    if chattr.returncode == 0 and not _writable(folder):
        return lambda: (subprocess.run(["chattr", "-i", str(folder)], check=True), os.chmod(folder, 0o755))
    os.chmod(folder, 0o755)
    return None


def _writable(folder: Path) -> bool:
    try:
        (folder / "probe").write_text("x")
    except OSError:
        return False
    (folder / "probe").unlink()
    return True


def test_an_unwritable_out_is_one_line_before_anything_is_created(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert P.run_main([*TINY, "--out", str(tmp_path / "f" / "sub"), "--no-progress"]) == E.EXIT_CODES["config"]
    assert _err(capsys) == f"mqvae run: error: --out: {tmp_path / 'f' / 'sub'} is under {tmp_path / 'f'}, a file"
    ro = tmp_path / "ro"
    undo = _read_only(ro)
    if undo is None:
        pytest.skip("cannot make a folder read-only here")
    try:
        assert P.run_main([*TINY, "--out", str(ro / "run"), "--no-progress"]) == E.EXIT_CODES["config"]
        line = _err(capsys)
        assert line.startswith(f"mqvae run: error: --out: {ro / 'run'}: cannot write there (its folder {ro} exists): ")
        assert line.endswith("; choose another --out or make it writable") and list(ro.iterdir()) == []
    finally:
        undo()


def test_a_refused_command_leaves_no_folder(dataset_dir, tmp_path, capsys):
    out = tmp_path / "new" / "run"
    assert P.run_main([*TINY, "--out", str(out), "--stages", "collect,nope"]) == E.EXIT_CODES["config"]
    assert "stages: unknown stage 'nope'" in _err(capsys)
    assert P.run_main([*TINY, "--out", str(out), "--set", "train.epochs=1e23"]) == E.EXIT_CODES["config"]
    assert _err(capsys) == "mqvae run: error: train.epochs: expected an int, got '1e23'"
    assert P.run_main([*TINY, "--out", str(out), "--set", f"train.epochs={10 ** 23}"]) == E.EXIT_CODES["config"]
    assert "train.epochs: must be an integer in [1, 1,000,000]" in _err(capsys)
    assert not (tmp_path / "new").exists()
    bad = _bad_copy(dataset_dir, tmp_path / "bad", "shape")  # refused after the lock created --out
    argv = ["--data", str(bad), "--out", str(out), "--task", "highway", "--method", "qvae", "--seeds", "2",
            "--epochs", "1", "--set", "batch_size=8", "--set", "latent_dim=4", "--no-progress"]
    assert train_cli.cli_main(argv) == E.EXIT_CODES["dataset"]
    assert "train/img: shape" in _err(capsys) and not (tmp_path / "new").exists()


def test_stage_json_output_paths_must_stay_inside_the_stage_folder(finished_run, tmp_path, capsys):
    x = _copy_run(finished_run, tmp_path / "X")
    rec = json.loads((x / "analyze" / "stage.json").read_text())
    rec["outputs"]["../../../../etc/hostname"] = {"size": 5, "sha256": "0" * 64}
    (x / "analyze" / "stage.json").write_text(json.dumps(rec))
    before = _tree_state(x)
    for main, argv in ((P.run_main, [*TINY, "--stages", "analyze"]), (P.run_main, [*TINY, "--stages", "train-world"]),
                       (P.report_main, [])):
        assert main([*argv, "--out", str(x), "--no-progress"]) == E.EXIT_CODES["stage"]
        assert _err(capsys).endswith(
            f"error: {x / 'analyze' / 'stage.json'}: output entry '../../../../etc/hostname' is not a relative path "
            f"inside analyze/; `mqvae analyze --out {x} --force` reruns the stage")
    assert _tree_state(x) == before and _no_partial(x)
    assert P.analyze_main(["--out", str(x), "--no-progress", "--force"]) == 0  # the fix the line names
    assert not any(".." in k for k in json.loads((x / "analyze" / "stage.json").read_text())["outputs"])
    assert P.stage_status(x, _cfg(), "analyze")[0] == "done"
