"""The six stages of a run, each a function of a :class:`StageContext` returning its summary.

``collect`` (the task's dataset), ``train-vae`` (every method's seeds, median model),
``analyze`` (sparsity, per-dimension std, the mask, reconstructions), ``train-world`` (world
models on masked and unmasked latents), ``evaluate`` (closed-loop control) and ``report``.
:mod:`mqvae_jax.experiment.pipeline` runs them, records them and decides what to skip; each
stage writes only inside its own folder (docs/pipeline.md lists the artifacts).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from mqvae_jax.experiment.config import ConfigError, RunConfig, run_seed
from mqvae_jax.experiment.layout import (
    dataset_dir, method_dirs, read_json, world_name, write_json,
)


from mqvae_jax.experiment.context import StageContext, StageError, progress_items, task_module  # noqa: E402,F401


# --------------------------------------------------------------------------- stage 1: collect


def stage_collect(ctx: StageContext) -> dict:
    env = task_module(ctx.cfg.task)
    out = ctx.dir / "dataset"
    c = ctx.cfg.collect
    kw = {"sizes": dict(zip(("train", "val", "test"), (int(n) for n in c.sizes)))} if c.sizes else {}
    if ctx.cfg.task == "stretch-reach":
        kw["explore_prob"] = float(c.explore_prob)
        kw["random_goal_prob"] = float(c.random_goal_prob)
        kw["env_options"] = c.env_options()
    else:
        kw["workers"] = int(c.workers)
    env.collect(out, preset=c.preset, seed=run_seed(ctx.cfg, "collect"), progress=ctx.progress, **kw)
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
    rng = np.random.default_rng(run_seed(ctx.cfg, "subsample"))
    idx = np.sort(rng.choice(n, size=n_max, replace=False))
    sub = dict(splits)
    sub["train"] = {k: v[idx] for k, v in splits["train"].items()}
    dst = ctx.dir / "train_subset"
    save_dataset(dst, sub, {**meta, "subsample_of": str(src), "subsample_train": int(n_max)})
    ctx.log(f"training split subsampled {n} -> {n_max} tuples (train.max_train)")
    return dst


def train_config_for(cfg: RunConfig, method_index: int = 0):
    """The :class:`mqvae_jax.vae.train.TrainConfig` of the run (one per method, seeds offset)."""
    from mqvae_jax import vae as train_mod

    t = cfg.train
    fields = {f.name for f in dataclasses.fields(train_mod.TrainConfig)}
    kw = dict(epochs=t.epochs, batch_size=t.batch_size, learning_rate=t.learning_rate, num_seeds=t.num_seeds,
              seed=run_seed(cfg, "vae", method_index=method_index), latent_dim=t.latent_dim, k_dof=t.k_dof,
              checkpoint_every=t.checkpoint_every, keep_checkpoints=t.keep_checkpoints,
              compute_dtype=t.compute_dtype, vec_standardize=t.vec_standardize)
    return train_mod.TrainConfig(**{k: v for k, v in kw.items() if k in fields})


def stage_train_vae(ctx: StageContext) -> dict:
    """Every method's seeds trained (resumed from their checkpoints), the methods in
    ``train.workers`` processes side by side (:mod:`mqvae_jax.experiment.parallel`)."""
    from mqvae_jax.experiment.parallel import job_workers, run_jobs

    data = _train_dataset(ctx)
    t = ctx.cfg.train
    jobs = [(data, ctx.dir / m, ctx.cfg.qvae_config(m), train_config_for(ctx.cfg, i)) for i, m in enumerate(t.methods)]
    workers = job_workers(t.workers, len(jobs), log=ctx.log)
    if workers <= 1:
        for i, m in enumerate(t.methods):
            ctx.log(f"method {m} ({i + 1}/{len(t.methods)}): {t.num_seeds} seeds x {t.epochs} epochs in one program; "
                    "its first epoch includes compiling it (about a minute on a 2-core CPU, less when the "
                    "compilation cache has it)")
        summaries = [train_vae_job(*job, progress=ctx.progress) for job in jobs]
    else:
        ctx.log(f"methods {', '.join(t.methods)}: {t.num_seeds} seeds x {t.epochs} epochs each, {workers} processes "
                "side by side (train.workers); the first epochs include compiling")
        with _epoch_bar(ctx, [ctx.dir / m for m in t.methods], t.epochs) as poll:
            summaries = run_jobs(train_vae_job, jobs, workers, poll=poll)
    return dict(zip(t.methods, summaries))


def train_vae_job(dataset, out_dir, qvae_config, train_config, progress: bool = False) -> dict:
    """One method's :func:`mqvae_jax.vae.train_vae` (resumed), its entry of the stage summary
    (module level: a worker process runs it)."""
    from mqvae_jax import vae as train_mod

    summary = train_mod.train_vae(dataset, out_dir, qvae_config, train_config, resume=True, progress=progress)
    return {k: summary.get(k) for k in ("median_seed", "diverged", "seeds") if k in summary}


class _epoch_bar:
    """A bar over the epochs of every method training in workers, read from their
    ``metrics.jsonl`` (each row names its epoch) when polled."""

    def __init__(self, ctx: StageContext, dirs, epochs: int):
        self.ctx, self.dirs, self.epochs, self.bar = ctx, list(dirs), epochs, None

    def __enter__(self):
        if self.ctx.progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.epochs * len(self.dirs), desc=f"train-vae ({len(self.dirs)} methods)",
                            unit="epoch", dynamic_ncols=True)
        return self.poll

    def poll(self) -> None:
        if self.bar is not None:
            from mqvae_jax.vae import read_metrics  # a line still being written is dropped

            self.bar.n = sum(max((r["epoch"] for r in read_metrics(d)), default=0) for d in self.dirs)
            self.bar.refresh()

    def __exit__(self, *exc):
        if self.bar is not None:
            self.poll()
            self.bar.close()


# --------------------------------------------------------------------------- stage 3: analyze


def _encode_split(model, params, split: Mapping, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    from mqvae_jax import vae as train_mod

    z, _ = train_mod.encode_dataset(model, params, split["img"], split["vec"], batch_size=batch_size)
    zn, _ = train_mod.encode_dataset(model, params, split["next_img"], split["next_vec"], batch_size=batch_size)
    return np.asarray(z, np.float32), np.asarray(zn, np.float32)


def stage_analyze(ctx: StageContext) -> dict:
    from mqvae_jax.core import latent
    from mqvae_jax import vae as train_mod
    from mqvae_jax.core.data import SPLITS, load_dataset

    a = ctx.cfg.analyze
    splits, meta = load_dataset(dataset_dir(ctx.root))
    rng = np.random.default_rng(run_seed(ctx.cfg, "analyze"))
    test = splits["test"]
    recon_idx = np.sort(rng.choice(test["img"].shape[0], size=min(a.num_recon, test["img"].shape[0]), replace=False))
    from mqvae_jax.core.data import state_names
    from mqvae_jax.experiment import probes

    names = state_names(meta)
    probing = bool(a.probe and names and "state" in splits[a.split])
    out = {}
    if probing and a.minimal_steps:
        minimal = probes.minimal_realization(ctx, splits, names)
        write_json(ctx.dir / "minimal.json", minimal)
        out["minimal"] = {k: minimal[k] for k in ("minimal", "dimension", "max_loss")}
    for m, mdir in progress_items(method_dirs(ctx.root, ctx.cfg).items(), ctx.progress, "analyze"):
        model, params = train_mod.load_vae(mdir)
        lat = {}
        for s in SPLITS:
            lat[f"{s}_z_mean"], lat[f"{s}_next_z_mean"] = _encode_split(model, params, splits[s], a.batch_size)
        z = lat[f"{a.split}_z_mean"]
        std = np.asarray(latent.dimension_std(z))
        mask = np.asarray(latent.active_mask(z, a.threshold))
        order = np.argsort(-std, kind="stable")
        hoyer = {s: float(latent.hoyer_sparsity(lat[f"{s}_z_mean"])) for s in SPLITS}
        # Reconstruction error on the whole test split: the paper's "same level of reconstruction".
        rimg, rvec = train_mod.reconstruct(model, params, test["img"], test["vec"], a.batch_size)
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
        if probing:
            rec["probe"] = probes.method_probes(ctx, m, mdir, splits, names, z, a.split)
        write_json(folder / "analysis.json", rec)
        out[m] = {"n_active": rec["n_active"], "hoyer": hoyer[a.split], "recon_mse_img": mse_img,
                  "recon_mse_vec": mse_vec}
        ctx.log(f"{m}: {rec['n_active']}/{rec['latent_dim']} active dims (std > {a.threshold}), "
                f"Hoyer {hoyer[a.split]:.3f}")
    return out


def load_analysis(root, method: str) -> tuple[dict, dict]:
    """``(analysis.json, latents.npz as dict)`` of ``method``."""
    folder = Path(root) / "analyze" / method
    with np.load(folder / "latents.npz") as f:
        lat = {k: f[k] for k in f.files}
    return read_json(folder / "analysis.json"), lat


# --------------------------------------------------------------------------- stage 4: train-world

from mqvae_jax.experiment.world_stage import (  # noqa: E402,F401  (the train-world stage and its helpers)
    stage_train_world, train_world_job, window_starts, world_model_config,
)


# --------------------------------------------------------------------------- output checks
#
# A stage is complete only when its outputs are valid: the pipeline runs the stage's check on
# its folder before recording ``stage.json``; a non-empty list of problems fails the stage
# (nothing is recorded, the previous complete outputs stay, a rerun retries it).


def check_train_vae(ctx: StageContext) -> list[str]:
    """Every method has a median model (not every seed diverged) and unique metrics rows."""
    from mqvae_jax import vae as train_mod

    problems = []
    for m in ctx.cfg.train.methods:
        folder = ctx.dir / m
        summ = folder / "summary.json"
        if not summ.exists():
            problems.append(f"{m}: no summary.json")
            continue
        rec = read_json(summ)
        if rec.get("median_seed") is None or not (folder / "median" / "model.json").exists():
            where = "; ".join(d["message"] for d in rec.get("diverged", [])[:3])
            problems.append(f"{m}: every seed diverged, no median model ({where})")
        keys = [(r.get("epoch"), r.get("seed")) for r in train_mod.read_metrics(folder)]
        if len(set(keys)) != len(keys):
            problems.append(f"{m}: metrics.jsonl has {len(keys) - len(set(keys))} duplicate (epoch, seed) rows")
    return problems


def check_train_world(ctx: StageContext) -> list[str]:
    """Every trained world-model seed finished without diverging, with a finite test NLL below
    :func:`mqvae_jax.world.divergence_bound`."""
    problems = []
    for m in ctx.cfg.train.methods:
        for k in ctx.cfg.world.maskings:
            summ = ctx.dir / world_name(m, k) / "summary.json"
            if not summ.exists():
                continue  # skipped (no active latent dimension), recorded in the stage summary
            for ws in read_json(summ).get("world_seeds", []):
                name = f"{world_name(m, k)} seed {ws['seed_index']}"
                if ws.get("diverged_epoch") is not None:
                    problems.append(f"{name}: diverged at epoch {ws['diverged_epoch']} (non-finite loss, gradient "
                                    f"or update; lower world.dyn_lr / world.rew_lr)")
                    continue
                bound = ws.get("nll_bound") or {}
                # every member of an ensemble on its own (its mean could hide one member)
                for where, rec in [(name, ws)] + [(f"{name} member {mb['member']}", mb) for mb in ws.get("members", [])]:
                    for part in ("dyn", "rew"):
                        v = rec[f"test_nll_{part}_mean"]
                        b = bound.get(part, float("inf"))
                        if not (np.isfinite(v) and v <= b):
                            problems.append(f"{where}: test NLL ({part}) {v:.4g} is not finite or above the "
                                            f"divergence bound {b:.4g} (lower world.{part}_lr)")
    return problems


STAGE_CHECKS: dict[str, Callable[[StageContext], list[str]]] = {
    "train-vae": check_train_vae,
    "train-world": check_train_world,
}


def preflight(cfg: RunConfig, root, stage: str) -> None:
    """Config rules that depend on upstream outputs, checked before the stage's folder is
    touched: raises :class:`ConfigError` naming the key."""
    if stage == "train-vae":
        from mqvae_jax.core.data import load_meta

        if not (dataset_dir(root) / "meta.json").exists():
            return  # the stage itself reports the missing dataset
        sizes = load_meta(dataset_dir(root)).get("sizes") or {}
        n = sizes.get("train")
        if n is not None:
            if cfg.train.max_train > 0:
                n = min(n, cfg.train.max_train)
            if cfg.train.batch_size > n:
                raise ConfigError("train.batch_size", f"{cfg.train.batch_size} exceeds the {n} training tuples "
                                                      f"({dataset_dir(root) / 'meta.json'}); at most {n}")


# --------------------------------------------------------------------------- stage 6: report


def stage_report(ctx: StageContext) -> dict:
    from mqvae_jax.experiment import report

    return report.write_report(ctx.root, ctx.dir, ctx.cfg, progress=ctx.progress)


from mqvae_jax.experiment.evaluation import (  # noqa: E402,F401  (the evaluate stage and its helpers)
    cem_config_for, episode_summary, iteration_stats, make_policy, normalize_record, planner_budget_s, replay_counts,
    stage_evaluate, world_seeds,
)

STAGE_FUNCS: dict[str, Callable[[StageContext], dict]] = {
    "collect": stage_collect,
    "train-vae": stage_train_vae,
    "analyze": stage_analyze,
    "train-world": stage_train_world,
    "evaluate": stage_evaluate,
    "report": stage_report,
}
