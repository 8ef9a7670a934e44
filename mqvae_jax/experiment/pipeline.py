"""The experiment pipeline: one command from data to the paper's figures.

``mqvae run TASK --preset quick|paper|tiny --out DIR`` runs six stages, each also a
subcommand, each reading and writing its own folder ``DIR/<stage>/`` (layout:
docs/pipeline.md):

1. ``collect``      the task's dataset (:mod:`mqvae_jax.core.data` format)
2. ``train-vae``    VAE / beta-VAE / q-VAE over ``train.num_seeds`` seeds, median model kept
3. ``analyze``      Hoyer sparsity, per-dimension std, the 0.15 mask, reconstructions
4. ``train-world``  world models on masked and unmasked latents; test NLL; H-step predictions
5. ``evaluate``     closed-loop control with the real-time CEM
6. ``report``       ``report.md`` and PNG figures

A stage that completes writes ``DIR/<stage>/stage.json`` holding the hash of the config
sections it reads (:func:`mqvae_jax.experiment.config.stage_hash`), the fingerprints of its inputs (the
upstream stages' ``stage.json``), and a manifest (size + sha256) of its output files. On a
rerun a stage is skipped when its config hash and input fingerprints are unchanged and its
outputs are still there; ``--force`` (all stages) or ``--force STAGE`` reruns. A stage whose
config changed starts from an empty folder; one that was interrupted with the same config
keeps its folder (VAE training resumes from its checkpoints).

Python API: :func:`run_pipeline`, :func:`run_stage`, :func:`stage_status`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.experiment.layout import (
    STAGE_FILE, dataset_dir, method_dirs, read_json, read_stage, world_name, world_seed_dir,
)
from mqvae_jax.experiment.config import (
    PRESET_NAMES,
    STAGES,
    TASKS,
    ConfigError,
    RunConfig,
    apply_overrides,
    make_config,
    save_config,
    stage_config,
    stage_hash,
    to_dict,
    validate,
)

ATTEMPT_FILE = "attempt.json"
CONFIG_FILE = "config.json"

#: Upstream stages each stage reads (its inputs). ``report`` reads whichever are complete.
STAGE_DEPS: dict[str, tuple[str, ...]] = {
    "collect": (),
    "train-vae": ("collect",),
    "analyze": ("collect", "train-vae"),
    "train-world": ("collect", "train-vae", "analyze"),
    "evaluate": ("train-vae", "analyze", "train-world"),
    "report": (),
}
OPTIONAL_DEPS = {"report": ("collect", "train-vae", "analyze", "train-world", "evaluate")}


class StageError(RuntimeError):
    """A stage cannot run (a missing upstream stage, a bad artifact)."""


@dataclasses.dataclass
class StageContext:
    """What a stage function gets: the config, the run folder and its own folder."""

    cfg: RunConfig
    root: Path
    stage: str
    progress: bool = True

    @property
    def dir(self) -> Path:
        return self.root / self.stage

    def path(self, stage: str) -> Path:
        return self.root / stage

    def log(self, msg: str):
        if self.progress:
            print(f"[{self.stage}] {msg}", file=sys.stderr, flush=True)


@dataclasses.dataclass
class StageResult:
    stage: str
    skipped: bool
    record: dict


# --------------------------------------------------------------------------- compilation cache


def enable_compilation_cache(path=None) -> str | None:
    """Keep XLA compilations on disk across processes.

    Compiling the VAE's training program takes tens of seconds per method on a 2-core CPU,
    far more than a tiny or quick run trains; with the cache a rerun (or the notebook after
    the tests) reuses it. The cache is keyed on the program, the compile options and the
    JAX version, so numbers do not change. ``MQVAE_JAX_CACHE=0`` turns it off,
    ``MQVAE_JAX_CACHE=DIR`` moves it (default ``~/.cache/mqvae-jax/xla``); a cache dir
    already configured in JAX is left alone. Returns the dir in use, or ``None``.
    """
    import jax

    env = os.environ.get("MQVAE_JAX_CACHE")
    if env == "0":
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = env or os.path.join(base, "mqvae-jax", "xla")
    jax.config.update("jax_compilation_cache_dir", str(path))
    try:  # a compile before this call may have initialised the cache as disabled
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        pass
    return str(path)


# --------------------------------------------------------------------------- hashing / records


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def output_manifest(folder: Path) -> dict:
    """``{relative path: {size, sha256}}`` of every file under ``folder`` but the stage's own
    bookkeeping files."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name not in (STAGE_FILE, ATTEMPT_FILE) and not p.name.endswith(".tmp"):
            rel = p.relative_to(folder).as_posix()
            out[rel] = {"size": p.stat().st_size, "sha256": _sha256_file(p)}
    return out


def _fingerprint(config_hash: str, inputs: Mapping, outputs: Mapping) -> str:
    blob = json.dumps({"config": config_hash, "inputs": dict(inputs),
                       "outputs": {k: v["sha256"] for k, v in outputs.items()}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _outputs_present(folder: Path, manifest: Mapping) -> bool:
    for rel, info in manifest.items():
        p = folder / rel
        if not p.is_file() or p.stat().st_size != info["size"]:
            return False
    return True


def _environment() -> dict:
    import jax

    return {"python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "machine": platform.machine(),
            "node": platform.node(), "cpus": os.cpu_count()}


def stage_status(root, cfg: RunConfig, stage: str) -> tuple[str, dict]:
    """``(status, inputs)``: status ``"done"`` (skippable), ``"stale"`` (config or an input
    changed, or outputs missing), ``"new"`` (never completed) or ``"blocked"`` (an upstream
    stage is not complete). ``inputs`` maps upstream stage -> fingerprint."""
    root = Path(root)
    inputs = {}
    for dep in STAGE_DEPS[stage]:
        rec = read_stage(root, dep)
        if rec is None:
            return "blocked", {"missing": dep}
        inputs[dep] = rec["fingerprint"]
    for dep in OPTIONAL_DEPS.get(stage, ()):
        rec = read_stage(root, dep)
        if rec is not None:
            inputs[dep] = rec["fingerprint"]
    rec = read_stage(root, stage)
    if rec is None:
        return "new", inputs
    if rec.get("config_hash") != stage_hash(cfg, stage) or rec.get("inputs") != inputs:
        return "stale", inputs
    if not _outputs_present(root / stage, rec.get("outputs", {})):
        return "stale", inputs
    return "done", inputs


def run_stage(name: str, cfg: RunConfig, root, force: bool = False, progress: bool = True) -> StageResult:
    """Run (or skip) one stage. Raises :class:`StageError` when an upstream stage is missing."""
    if name not in STAGE_FUNCS:
        raise ConfigError("stage", f"unknown stage {name!r}; expected one of {list(STAGES)}")
    root = Path(root)
    enable_compilation_cache()
    status, inputs = stage_status(root, cfg, name)
    if status == "blocked":
        dep = inputs["missing"]
        raise StageError(f"stage {name!r} needs stage {dep!r} first: run `mqvae {dep} --out {root}` "
                         f"(or `mqvae run {cfg.task} --preset {cfg.preset} --out {root}`)")
    if status == "done" and not force:
        rec = read_stage(root, name)
        if progress:
            print(f"[{name}] up to date (config {rec['config_hash']}), skipped; --force {name} reruns",
                  file=sys.stderr, flush=True)
        return StageResult(name, True, rec)

    folder = root / name
    h = stage_hash(cfg, name)
    attempt = folder / ATTEMPT_FILE
    keep = (not force and attempt.exists() and read_json(attempt).get("config_hash") == h
            and read_json(attempt).get("inputs") == inputs and not (folder / STAGE_FILE).exists())
    if folder.exists() and not keep:
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / STAGE_FILE).exists():
        (folder / STAGE_FILE).unlink()
    _write_json(attempt, {"config_hash": h, "inputs": inputs, "started": time.time()})

    ctx = StageContext(cfg=cfg, root=root, stage=name, progress=progress)
    ctx.log("resuming in the existing folder (same config)" if keep else "running")
    t0 = time.time()
    summary = STAGE_FUNCS[name](ctx) or {}
    wall = time.time() - t0
    outputs = output_manifest(folder)
    rec = {
        "stage": name,
        "config_hash": h,
        "config": stage_config(cfg, name),
        "inputs": inputs,
        "outputs": outputs,
        "fingerprint": _fingerprint(h, inputs, outputs),
        "started": t0,
        "finished": time.time(),
        "wall_s": wall,
        "summary": summary,
        "environment": _environment(),
        "command": " ".join(sys.argv),
    }
    _write_json(folder / STAGE_FILE, rec)
    attempt.unlink(missing_ok=True)
    ctx.log(f"done in {wall:.1f} s")
    return StageResult(name, False, rec)


def run_pipeline(cfg: RunConfig, root, stages: Sequence[str] | None = None, force: Sequence[str] | bool = (),
                 progress: bool = True, overrides: Sequence[str] = ()) -> dict[str, StageResult]:
    """Run ``stages`` (default: all six) in order, skipping those that are up to date.

    ``force``: ``True`` reruns every stage; a list reruns the named ones (their downstream
    stages rerun when the forced stage's outputs change). Returns ``{stage: StageResult}``.
    """
    cfg = validate(cfg)
    root = Path(root)
    stages = list(STAGES) if stages is None else list(stages)
    for s in stages:
        if s not in STAGES:
            raise ConfigError("stages", f"unknown stage {s!r}; expected some of {list(STAGES)}")
    stages = [s for s in STAGES if s in stages]  # pipeline order
    forced = set(STAGES) if force is True else set(force or ())
    for s in forced:
        if s not in STAGES:
            raise ConfigError("force", f"unknown stage {s!r}; expected some of {list(STAGES)}")
    root.mkdir(parents=True, exist_ok=True)
    save_config(cfg, root / CONFIG_FILE, task=cfg.task, preset=cfg.preset, overrides=list(overrides))
    results = {}
    t0 = time.time()
    for i, s in enumerate(stages):
        if progress:
            print(f"== stage {i + 1}/{len(stages)}: {s} ({time.time() - t0:.0f} s elapsed)", file=sys.stderr, flush=True)
        results[s] = run_stage(s, cfg, root, force=s in forced, progress=progress)
    if progress:
        print(f"== pipeline finished in {time.time() - t0:.0f} s; report: {root / 'report' / 'report.md'}",
              file=sys.stderr, flush=True)
    return results


# --------------------------------------------------------------------------- task modules


def task_module(task: str):
    """``envs.stretch_reach`` or ``envs.highway`` (imported lazily: mujoco / highway-env)."""
    name = {"stretch-reach": "envs.stretch_reach", "highway": "envs.highway"}.get(task)
    if name is None:
        raise ConfigError("task", f"unknown task {task!r}; expected one of {list(TASKS)}")
    return importlib.import_module(name)


# --------------------------------------------------------------------------- stage 1: collect


def stage_collect(ctx: StageContext) -> dict:
    env = task_module(ctx.cfg.task)
    out = ctx.dir / "dataset"
    c = ctx.cfg.collect
    kw = {"sizes": dict(zip(("train", "val", "test"), (int(n) for n in c.sizes)))} if c.sizes else {}
    if ctx.cfg.task == "stretch-reach":
        kw["explore_prob"] = float(c.explore_prob)
    else:
        kw["workers"] = int(c.workers)
    env.collect(out, preset=c.preset, seed=c.seed, progress=ctx.progress, **kw)
    from mqvae_jax.core.data import load_meta

    meta = load_meta(out)
    return {"sizes": meta.get("sizes"), "env_version": meta.get("env_version"), "preset": meta.get("preset")}


# --------------------------------------------------------------------------- stage 2: train-vae


def _train_dataset(ctx: StageContext) -> Path:
    """The dataset the VAEs train on: the collected one, or a seeded subsample of its
    training split when ``train.max_train`` is set (CPU presets)."""
    from mqvae_jax.core.data import load_dataset, save_dataset

    src = dataset_dir(ctx.root)
    n_max = ctx.cfg.train.max_train
    if n_max <= 0:
        return src
    splits, meta = load_dataset(src)
    n = splits["train"]["img"].shape[0]
    if n <= n_max:
        return src
    rng = np.random.default_rng(ctx.cfg.seed)
    idx = np.sort(rng.choice(n, size=n_max, replace=False))
    sub = dict(splits)
    sub["train"] = {k: v[idx] for k, v in splits["train"].items()}
    dst = ctx.dir / "train_subset"
    save_dataset(dst, sub, {**meta, "subsample_of": str(src), "subsample_train": int(n_max)})
    ctx.log(f"training split subsampled {n} -> {n_max} tuples (train.max_train)")
    return dst


def train_config_for(cfg: RunConfig, method_index: int = 0):
    """The :class:`mqvae_jax.vae.train.TrainConfig` of the run (one per method, seeds offset)."""
    from mqvae_jax.vae import train as train_mod

    t = cfg.train
    fields = {f.name for f in dataclasses.fields(train_mod.TrainConfig)}
    kw = dict(epochs=t.epochs, batch_size=t.batch_size, learning_rate=t.learning_rate, num_seeds=t.num_seeds,
              seed=cfg.seed + 1000 * method_index, latent_dim=t.latent_dim, k_dof=t.k_dof,
              checkpoint_every=t.checkpoint_every, keep_checkpoints=t.keep_checkpoints,
              compute_dtype=t.compute_dtype)
    return train_mod.TrainConfig(**{k: v for k, v in kw.items() if k in fields})


def stage_train_vae(ctx: StageContext) -> dict:
    from mqvae_jax.vae import train as train_mod

    data = _train_dataset(ctx)
    out = {}
    for i, m in enumerate(ctx.cfg.train.methods):
        ctx.log(f"method {m} ({i + 1}/{len(ctx.cfg.train.methods)}): {ctx.cfg.train.num_seeds} seeds x "
                f"{ctx.cfg.train.epochs} epochs")
        summary = train_mod.train_vae(data, ctx.dir / m, ctx.cfg.qvae_config(m), train_config_for(ctx.cfg, i),
                                      resume=True, progress=ctx.progress)
        out[m] = {k: summary.get(k) for k in ("median_seed", "diverged", "final", "median_value", "seeds")
                  if k in summary}
    return out


# --------------------------------------------------------------------------- stage 3: analyze


def _encode_split(model, params, split: Mapping, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    from mqvae_jax.vae import train as train_mod

    z, _ = train_mod.encode_dataset(model, params, split["img"], split["vec"], batch_size=batch_size)
    zn, _ = train_mod.encode_dataset(model, params, split["next_img"], split["next_vec"], batch_size=batch_size)
    return np.asarray(z, np.float32), np.asarray(zn, np.float32)


def stage_analyze(ctx: StageContext) -> dict:
    from mqvae_jax.core import latent
    from mqvae_jax.vae import train as train_mod
    from mqvae_jax.core.data import SPLITS, load_dataset

    a = ctx.cfg.analyze
    splits, _ = load_dataset(dataset_dir(ctx.root))
    rng = np.random.default_rng(ctx.cfg.seed + 7)
    test = splits["test"]
    recon_idx = np.sort(rng.choice(test["img"].shape[0], size=min(a.num_recon, test["img"].shape[0]), replace=False))
    out = {}
    for m, mdir in _iter(method_dirs(ctx.root, ctx.cfg).items(), ctx.progress, "analyze"):
        model, params = train_mod.load_vae(mdir)
        lat = {}
        for s in SPLITS:
            lat[f"{s}_z_mean"], lat[f"{s}_next_z_mean"] = _encode_split(model, params, splits[s], a.batch_size)
        z = lat[f"{a.split}_z_mean"]
        std = np.asarray(latent.dimension_std(z))
        mask = std > a.threshold
        order = np.argsort(-std, kind="stable")
        hoyer = {s: float(latent.hoyer_sparsity(lat[f"{s}_z_mean"])) for s in SPLITS}
        # Reconstruction error on the whole test split: the paper's "same level of reconstruction".
        rimg, rvec = _reconstruct_batched(train_mod, model, params, test["img"], test["vec"], a.batch_size)
        img01 = test["img"].astype(np.float32) / 255.0
        mse_img = float(np.mean((rimg - img01) ** 2))
        mse_vec = float(np.mean((rvec - test["vec"]) ** 2))
        folder = ctx.dir / m
        folder.mkdir(parents=True, exist_ok=True)
        np.savez(folder / "latents.npz", **lat, z_fill=z.mean(axis=0).astype(np.float32))
        np.savez(folder / "recon.npz", index=recon_idx, img=test["img"][recon_idx], vec=test["vec"][recon_idx],
                 recon_img=(np.clip(rimg[recon_idx], 0, 1) * 255).round().astype(np.uint8),
                 recon_vec=rvec[recon_idx].astype(np.float32))
        rec = {"method": m, "split": a.split, "threshold": a.threshold, "latent_dim": int(z.shape[1]),
               "std": std.tolist(), "order": order.tolist(), "mask": mask.tolist(), "n_active": int(mask.sum()),
               "hoyer": hoyer, "recon_mse_img": mse_img, "recon_mse_vec": mse_vec}
        _write_json(folder / "analysis.json", rec)
        out[m] = {"n_active": rec["n_active"], "hoyer": hoyer[a.split], "recon_mse_img": mse_img,
                  "recon_mse_vec": mse_vec}
        ctx.log(f"{m}: {rec['n_active']}/{rec['latent_dim']} active dims (std > {a.threshold}), "
                f"Hoyer {hoyer[a.split]:.3f}")
    return out


def _reconstruct_batched(train_mod, model, params, img, vec, batch_size):
    parts_i, parts_v = [], []
    for i in range(0, img.shape[0], batch_size):
        ri, rv = train_mod.reconstruct(model, params, img[i:i + batch_size], vec[i:i + batch_size])
        parts_i.append(np.asarray(ri, np.float32))
        parts_v.append(np.asarray(rv, np.float32))
    return np.concatenate(parts_i), np.concatenate(parts_v)


def load_analysis(root, method: str) -> tuple[dict, dict]:
    """``(analysis.json, latents.npz as dict)`` of ``method``."""
    folder = Path(root) / "analyze" / method
    with np.load(folder / "latents.npz") as f:
        lat = {k: f[k] for k in f.files}
    return read_json(folder / "analysis.json"), lat


# --------------------------------------------------------------------------- stage 4: train-world


def world_model_config(cfg: RunConfig, index: int = 0, seed_index: int = 0):
    """World-model config of combination ``index``, world-model seed ``seed_index``."""
    from mqvae_jax.world import WorldModelConfig

    w = cfg.world
    return WorldModelConfig(dyn_hidden=tuple(w.dyn_hidden), rew_hidden=tuple(w.rew_hidden), dyn_lr=w.dyn_lr,
                            rew_lr=w.rew_lr, batch_size=w.batch_size, epochs=w.epochs,
                            seed=cfg.seed + 100 + index + 1000 * seed_index, predict_delta=w.predict_delta)


def _window_starts(split: Mapping, horizon: int) -> np.ndarray:
    """Indices ``i`` whose tuples ``i .. i+H-1`` are consecutive steps of one episode."""
    ep, st = split["episode"], split["step"]
    n = ep.shape[0]
    if n < horizon:
        return np.zeros((0,), np.int64)
    ok = np.ones(n - horizon + 1, bool)
    for h in range(1, horizon):
        ok &= (ep[h:n - horizon + 1 + h] == ep[: n - horizon + 1]) & (st[h:n - horizon + 1 + h] == st[: n - horizon + 1] + h)
    return np.flatnonzero(ok)


def stage_train_world(ctx: StageContext) -> dict:
    import jax

    from mqvae_jax.vae import train as train_mod
    from mqvae_jax import world as wmod
    from mqvae_jax.core.data import load_dataset

    cfg, w = ctx.cfg, ctx.cfg.world
    splits, _ = load_dataset(dataset_dir(ctx.root))
    test = splits["test"]
    starts = _window_starts(test, w.horizon)
    rng = np.random.default_rng(cfg.seed + 11)
    pred_starts = np.sort(rng.choice(starts, size=min(w.num_pred, len(starts)), replace=False)) if len(starts) else starts
    out = {}
    jobs = [(m, k) for m in cfg.train.methods for k in w.maskings]
    for j, (m, k) in enumerate(_iter(jobs, ctx.progress, "world models")):
        info, lat = load_analysis(ctx.root, m)
        mask = np.asarray(info["mask"], bool) if k == "masked" else None
        if mask is not None and not mask.any():
            # A fully collapsed latent space leaves no state; record it instead of failing the run.
            ctx.log(f"{m}/{k}: no active dimension (all std <= {info['threshold']}); world model skipped")
            out[world_name(m, k)] = {"skipped": "no active latent dimension"}
            continue
        data = {s: wmod.latent_transitions(lat[f"{s}_z_mean"], lat[f"{s}_next_z_mean"], splits[s]["action"],
                                           splits[s]["reward"], mask) for s in ("train", "val", "test")}
        folder = ctx.dir / world_name(m, k)
        seeds, trained = [], []
        for si in range(w.num_seeds):
            wcfg_i = world_model_config(cfg, j, si)
            wm_i, hist = wmod.train_world_model(data["train"], data["val"], wcfg_i,
                                                key=jax.random.PRNGKey(wcfg_i.seed), progress=ctx.progress,
                                                mask=mask, latent_dim=lat["train_z_mean"].shape[1])
            sdir = world_seed_dir(folder, si)
            sdir.mkdir(parents=True, exist_ok=True)
            wmod.save_world_model(sdir / "world_model.npz", wm_i)
            _write_json(sdir / "history.json", hist)
            nll_i = {key: np.asarray(v) for key, v in wmod.nll(wm_i, data["test"]).items()}
            seeds.append({"seed_index": si, "seed": wcfg_i.seed, "dir": str(sdir.relative_to(folder)),
                          "test_nll_dyn_mean": float(np.mean(nll_i["dyn"])),
                          "test_nll_rew_mean": float(np.mean(nll_i["rew"]))})
            trained.append((wcfg_i, wm_i, nll_i))
        # The figures' data and the summary describe seed 0.
        wcfg, wm, nll = trained[0]
        # One-step reward prediction on the test split (Fig. exp_reward).
        r_mean, _ = wm.reward(data["test"]["s"], data["test"]["a"])
        # H-step open-loop predictions from test windows, decoded by the VAE (Fig. exp_pred).
        model, params = train_mod.load_vae(Path(ctx.root) / "train-vae" / m)
        pred = _open_loop_predictions(wmod, wm, model, params, test, lat, mask, pred_starts, w.horizon)
        np.savez(folder / "test_eval.npz", nll_dyn=nll["dyn"], nll_rew=nll["rew"],
                 reward_pred=np.asarray(r_mean, np.float32), reward_true=data["test"]["r"], **pred)
        sizes = {"params": wmod.param_count(wm), "io": wmod.layer_sizes(wm), "state_dim": wm.state_dim}
        rec = {"method": m, "masking": k, "state_dim": int(wm.state_dim), **sizes,
               "test_nll_dyn_mean": float(np.mean(nll["dyn"])), "test_nll_dyn_max": float(np.max(nll["dyn"])),
               "test_nll_rew_mean": float(np.mean(nll["rew"])), "test_nll_rew_max": float(np.max(nll["rew"])),
               "config": wcfg.to_dict(), "world_seeds": seeds}
        _write_json(folder / "summary.json", rec)
        out[world_name(m, k)] = {key: rec[key] for key in ("state_dim", "params", "test_nll_dyn_mean", "test_nll_rew_mean")}
        ctx.log(f"{m}/{k}: S={wm.state_dim}, params {rec['params']['total']}, test NLL dyn "
                f"{rec['test_nll_dyn_mean']:.3f} rew {rec['test_nll_rew_mean']:.3f}")
    return out


def _open_loop_predictions(wmod, wm, model, params, test, lat, mask, starts, horizon) -> dict:
    """For each start ``i``: true observations ``x_i .. x_{i+H}``, decoded predictions from
    ``s_i`` under the recorded actions, and predicted vs true rewards."""
    if len(starts) == 0:
        return {"pred_start": np.zeros((0,), np.int64)}
    z = lat["test_z_mean"]
    fill = lat["z_fill"]
    true_img, true_vec, pred_img, pred_vec, pred_rew, true_rew = [], [], [], [], [], []
    for i in starts:
        idx = np.arange(i, i + horizon)
        s0 = z[i][mask] if mask is not None else z[i]
        states, rewards = wmod.open_loop(wm, s0, test["action"][idx])
        dec = wmod.decode_states(model, params, wm, states, fill=fill)
        true_img.append(np.concatenate([test["img"][i:i + 1], test["next_img"][idx]]))
        true_vec.append(np.concatenate([test["vec"][i:i + 1], test["next_vec"][idx]]))
        pred_img.append((np.clip(np.asarray(dec["img"]), 0, 1) * 255).round().astype(np.uint8))
        pred_vec.append(np.asarray(dec["vec"], np.float32))
        pred_rew.append(np.asarray(rewards, np.float32))
        true_rew.append(test["reward"][idx])
    return {"pred_start": np.asarray(starts), "pred_true_img": np.stack(true_img), "pred_true_vec": np.stack(true_vec),
            "pred_img": np.stack(pred_img), "pred_vec": np.stack(pred_vec), "pred_reward": np.stack(pred_rew),
            "pred_true_reward": np.stack(true_rew)}


# --------------------------------------------------------------------------- stage 5: evaluate


def cem_config_for(cfg: RunConfig):
    from mqvae_jax.plan.cem import CEMConfig

    e = cfg.evaluate
    return CEMConfig(horizon=e.horizon, max_iterations=e.max_iterations, action_dim=2, action_low=-1.0,
                     action_high=1.0, num_candidates=e.num_candidates, elite_ratio=e.elite_ratio,
                     smoothing=e.smoothing, init_std=e.init_std)


def world_seeds(root, method: str, masking: str) -> list[dict]:
    """The world-model seeds that ``train-world`` wrote for ``method`` / ``masking`` (from its
    summary; a run from before world-model seeds has seed 0 only)."""
    folder = Path(root) / "train-world" / world_name(method, masking)
    summ = read_json(folder / "summary.json") if (folder / "summary.json").exists() else {}
    return summ.get("world_seeds") or [{"seed_index": 0, "dir": "."}]


def make_policy(cfg: RunConfig, root, method: str, masking: str, world_seed: int = 0):
    """The closed-loop policy of ``method`` / ``masking``: encoder -> (mask) -> real-time CEM
    on the learned world model (world-model seed ``world_seed``)."""
    from mqvae_jax.vae import train as train_mod
    from mqvae_jax.plan.policy import LatentCEMPolicy
    from mqvae_jax.world import load_world_model

    root = Path(root)
    model, params = train_mod.load_vae(root / "train-vae" / method)
    info = read_json(root / "analyze" / method / "analysis.json")
    mask = np.asarray(info["mask"], bool) if masking == "masked" else None
    folder = world_seed_dir(root / "train-world" / world_name(method, masking), world_seed)
    wm = load_world_model(folder / "world_model.npz")
    return LatentCEMPolicy(model, params, mask, wm, cem_config_for(cfg), budget_s=cfg.evaluate.budget_s,
                           cpu_constrained=cfg.evaluate.cpu_constrained)


def normalize_record(r: Mapping) -> dict:
    """One episode record in the pipeline's vocabulary, whatever the task module called it:
    ``steps``, ``total_reward``, ``mean_reward``, ``mean_iterations``, ``success`` (reached
    the target / survived every step) and ``target_z`` (stretch-reach)."""
    out = dict(r)
    steps = int(r["steps"])
    total = r.get("total_reward", r.get("reward"))
    if isinstance(total, (list, tuple)):
        total = float(np.sum(total))
    rewards = r.get("rewards")
    if total is None and rewards is not None:
        total = float(np.sum(rewards))
    out["total_reward"] = None if total is None else float(total)
    if r.get("mean_reward") is None and out["total_reward"] is not None:
        out["mean_reward"] = out["total_reward"] / max(steps, 1)
    it = r.get("mean_iterations")
    if it is None and r.get("iterations"):
        it = float(np.mean(r["iterations"]))
    out["mean_iterations"] = None if it is None else float(it)
    if "success" not in r and "survived" in r:
        out["success"] = bool(r["survived"])
    out["steps"] = steps
    return out


def episode_summary(records: Sequence[Mapping]) -> dict:
    """Means over episodes (``records`` normalised by :func:`normalize_record`)."""
    def mean_of(key):
        vals = [float(r[key]) for r in records if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    out = {"episodes": len(records), "mean_steps": mean_of("steps"), "mean_total_reward": mean_of("total_reward"),
           "mean_reward": mean_of("mean_reward"), "mean_iterations": mean_of("mean_iterations")}
    if records and "success" in records[0]:
        out["success_rate"] = float(np.mean([bool(r["success"]) for r in records]))
        ok = [float(r["steps"]) for r in records if r["success"]]
        out["mean_steps_success"] = float(np.mean(ok)) if ok else None
    return out


def stage_evaluate(ctx: StageContext) -> dict:
    import jax

    cfg, e = ctx.cfg, ctx.cfg.evaluate
    env = task_module(cfg.task)
    done_worlds = {p.name for p in (ctx.path("train-world")).iterdir() if (p / "world_model.npz").exists()}
    # One env for every combo (its jitted step compiles once).
    sim = env.StretchReach(max_steps=e.max_steps) if cfg.task == "stretch-reach" else None
    out = {"mode": "cpu-constrained" if e.cpu_constrained else f"native ({jax.default_backend()})",
           "budget_s": e.budget_s, "backend": jax.default_backend(), "combos": {}}
    for j, (m, k) in enumerate(cfg.combos()):
        name = world_name(m, k)
        if name not in done_worlds:
            ctx.log(f"{name}: no world model (see train-world), not evaluated")
            out["combos"][name] = {"skipped": "no world model"}
            continue
        ctx.log(f"{name} ({j + 1}/{len(cfg.combos())})")
        # One seed for every combo and world model: all of them face the same targets / scenes.
        seed = cfg.seed + 500
        records, per_seed = [], []
        for ws in world_seeds(ctx.root, m, k):
            policy = make_policy(cfg, ctx.root, m, k, world_seed=int(ws["seed_index"]))
            if cfg.task == "stretch-reach":
                recs = env.evaluate(policy, target_heights=tuple(e.target_heights), trials=e.trials, seed=seed,
                                    progress=ctx.progress, env=sim)
            else:
                recs = env.evaluate(policy, episodes=e.episodes, seed=seed, max_steps=e.max_steps,
                                    progress=ctx.progress)
            recs = [{**normalize_record(r), "world_seed": int(ws["seed_index"])} for r in recs]
            per_seed.append({"world_seed": int(ws["seed_index"]), **episode_summary(recs)})
            records += recs
        folder = ctx.dir / name
        folder.mkdir(parents=True, exist_ok=True)
        _write_json(folder / "episodes.json", {"method": m, "masking": k, "seed": seed, "records": records})
        summ = episode_summary(records)
        summ["world_seeds"] = len(per_seed)
        summ["per_world_seed"] = per_seed
        if cfg.task == "stretch-reach":
            summ["per_height"] = {
                f"{h:.2f}": episode_summary([r for r in records if abs(float(r["target_z"]) - h) < 1e-6])
                for h in e.target_heights}
        out["combos"][name] = summ
        ctx.log(f"{name}: {json.dumps(summ, default=_json_default)[:300]}")
    _write_json(ctx.dir / "summary.json", out)
    return out


# --------------------------------------------------------------------------- stage 6: report


def stage_report(ctx: StageContext) -> dict:
    from mqvae_jax.experiment import report

    return report.write_report(ctx.root, ctx.dir, ctx.cfg, progress=ctx.progress)


STAGE_FUNCS: dict[str, Callable[[StageContext], dict]] = {
    "collect": stage_collect,
    "train-vae": stage_train_vae,
    "analyze": stage_analyze,
    "train-world": stage_train_world,
    "evaluate": stage_evaluate,
    "report": stage_report,
}


def _iter(items, progress: bool, desc: str):
    items = list(items)
    if not progress:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, desc=desc, unit="item", leave=False)


# --------------------------------------------------------------------------- CLI


def _parser(prog: str, stage: str | None) -> argparse.ArgumentParser:
    what = "the whole pipeline" if stage is None else f"stage {stage!r} of the pipeline"
    p = argparse.ArgumentParser(prog=prog, description=f"Run {what}. Layout of --out: docs/pipeline.md.")
    p.add_argument("task", nargs="?" if stage else None, choices=TASKS,
                   help="task; a stage run may omit it to reuse the task/preset/overrides saved in OUT/config.json")
    p.add_argument("--preset", choices=PRESET_NAMES, default=None,
                   help="settings preset (default quick; tiny is for tests)")
    p.add_argument("--out", default=None, help="run folder (default runs/<task>-<preset>)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.epochs=5 (repeatable)")
    if stage is None:
        p.add_argument("--force", action="append", nargs="?", const="all", default=[], metavar="STAGE",
                       help="rerun even if up to date: all stages, or the named one (repeatable)")
        p.add_argument("--stages", default=None, help="comma list of stages to run (default all)")
    else:
        p.add_argument("--force", action="store_true", help="rerun even if up to date")
    p.add_argument("--no-progress", action="store_true", help="no progress bars / stage messages")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    return p


def resolve_config(task: str | None, preset: str | None, overrides: Sequence[str], out: str | None):
    """``(cfg, out_dir, overrides)`` from CLI arguments; a stage run without ``task`` reuses
    ``OUT/config.json``."""
    if task is None:
        if out is None:
            raise ConfigError("task", "give TASK, or --out of an existing run to reuse its config")
        saved = Path(out) / CONFIG_FILE
        if not saved.exists():
            raise ConfigError("task", f"no TASK given and {saved} does not exist")
        d = read_json(saved)
        task, preset = d["task"], preset or d["preset"]
        base_overrides = list(d.get("overrides", []))
        overrides = base_overrides + list(overrides) if preset == d["preset"] else list(overrides)
    preset = preset or "quick"
    cfg = validate(apply_overrides(make_config(task, preset), overrides))
    out_dir = Path(out) if out else Path("runs") / f"{task}-{preset}"
    return cfg, out_dir, list(overrides)


def _main(argv, stage: str | None) -> int:
    prog = "mqvae run" if stage is None else f"mqvae {stage}"
    args = _parser(prog, stage).parse_args(argv)
    try:
        cfg, out, overrides = resolve_config(args.task, args.preset, args.overrides, args.out)
        if args.print_config:
            print(json.dumps(to_dict(cfg), indent=2))
            return 0
        progress = not args.no_progress
        if stage is None:
            stages = None if args.stages is None else [s.strip() for s in args.stages.split(",") if s.strip()]
            force = True if "all" in args.force else list(args.force)
            run_pipeline(cfg, out, stages=stages, force=force, progress=progress, overrides=overrides)
        else:
            out.mkdir(parents=True, exist_ok=True)
            save_config(cfg, out / CONFIG_FILE, task=cfg.task, preset=cfg.preset, overrides=overrides)
            run_stage(stage, cfg, out, force=args.force, progress=progress)
    except (ConfigError, StageError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    return 0


def run_main(argv=None) -> int:
    """``mqvae run TASK --preset P --out DIR [--set k=v] [--force [STAGE]] [--stages a,b]``."""
    return _main(sys.argv[1:] if argv is None else argv, None)


def collect_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "collect")


def train_vae_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "train-vae")


def analyze_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "analyze")


def train_world_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "train-world")


def evaluate_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "evaluate")


def report_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "report")
