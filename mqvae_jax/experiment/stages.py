"""The six stages of a run, each a function of a :class:`StageContext` returning its summary.

``collect`` (the task's dataset), ``train-vae`` (every method's seeds, median model),
``analyze`` (sparsity, per-dimension std, the mask, reconstructions), ``train-world`` (world
models on masked and unmasked latents), ``evaluate`` (closed-loop control) and ``report``.
:mod:`mqvae_jax.experiment.pipeline` runs them, records them and decides what to skip; each
stage writes only inside its own folder (docs/pipeline.md lists the artifacts).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
from tqdm.auto import tqdm

from mqvae_jax.core.data import load_dataset, save_dataset
from mqvae_jax.experiment import report
from mqvae_jax.experiment.analysis import load_analysis, stage_analyze  # noqa: F401  (stage 3)
from mqvae_jax.experiment.artifacts import load_dataset_meta, load_train_summary, load_world_summary
from mqvae_jax.experiment.config import RunConfig, run_seed
from mqvae_jax.experiment.context import StageContext, StageError, progress_items  # noqa: F401
from mqvae_jax.experiment.errors import ConfigError
from mqvae_jax.experiment.evaluation import (  # noqa: F401  (stage 5 and its helpers)
    episode_summary, iteration_stats, make_policy, planner_budget_s, replay_counts, stage_evaluate, world_seeds,
)
from mqvae_jax.experiment.layout import dataset_dir, world_name
from mqvae_jax.experiment.parallel import job_workers, run_jobs
from mqvae_jax.experiment.world_stage import (  # noqa: F401  (stage 4 and its helpers)
    stage_train_world, train_world_job, window_starts, world_model_config,
)
from mqvae_jax import vae
from mqvae_jax.vae import read_metrics


# --------------------------------------------------------------------------- stage 1: collect


def stage_collect(ctx: StageContext) -> dict:
    """The task's dataset (:meth:`envs.task.Task.collect`), with the true state beside each tuple."""
    out = ctx.dir / "dataset"
    ctx.task.collect(out, ctx.cfg.collect, seed=run_seed(ctx.cfg, "collect"), progress=ctx.progress)
    meta = load_dataset_meta(out)
    return {"sizes": meta.get("sizes"), "env_version": meta.get("env_version"), "preset": meta.get("preset")}


# --------------------------------------------------------------------------- stage 2: train-vae


def _train_dataset(ctx: StageContext) -> Path:
    """The dataset the VAEs train on: the collected one, or a seeded subsample of its
    training split when ``train.max_train`` is set (CPU presets)."""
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
    """The :class:`mqvae_jax.vae.config.TrainConfig` the engine runs for the ``method_index``-th
    method: the run's train section, that method's base seed, the run's mask threshold."""
    return cfg.train.layer(seed=run_seed(cfg, "vae", method_index=method_index),
                           active_threshold=cfg.analyze.threshold)


def stage_train_vae(ctx: StageContext) -> dict:
    """Every method's seeds trained (resumed from their checkpoints), the methods in
    ``train.workers`` processes side by side (:mod:`mqvae_jax.experiment.parallel`)."""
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
    summary = vae.train_vae(dataset, out_dir, qvae_config, train_config, resume=True, progress=progress)
    return {k: summary.get(k) for k in ("median_seed", "diverged", "seeds") if k in summary}


class _epoch_bar:
    """A bar over the epochs of every method training in workers, read from their
    ``metrics.jsonl`` (each row names its epoch) when polled."""

    def __init__(self, ctx: StageContext, dirs, epochs: int):
        self.ctx, self.dirs, self.epochs, self.bar = ctx, list(dirs), epochs, None

    def __enter__(self):
        if self.ctx.progress:
            self.bar = tqdm(total=self.epochs * len(self.dirs), desc=f"train-vae ({len(self.dirs)} methods)",
                            unit="epoch", dynamic_ncols=True)
        return self.poll

    def poll(self) -> None:
        if self.bar is not None:  # read_metrics drops a line still being written
            self.bar.n = sum(max((r["epoch"] for r in read_metrics(d)), default=0) for d in self.dirs)
            self.bar.refresh()

    def __exit__(self, *exc):
        if self.bar is not None:
            self.poll()
            self.bar.close()


# --------------------------------------------------------------------------- output checks
#
# A stage is complete only when its outputs are valid: the pipeline runs the stage's check on
# its folder before recording ``stage.json``; a non-empty list of problems fails the stage
# (nothing is recorded, the previous complete outputs stay, a rerun retries it).


def check_train_vae(ctx: StageContext) -> list[str]:
    """Every method has a median model (not every seed diverged) and unique metrics rows."""
    problems = []
    for m in ctx.cfg.train.methods:
        folder = ctx.dir / m
        summ = folder / "summary.json"
        if not summ.exists():
            problems.append(f"{m}: no summary.json")
            continue
        rec = load_train_summary(summ)
        if rec.get("median_seed") is None or not (folder / "median" / "model.json").exists():
            causes = "; ".join(f"seed {d['seed']}: {d.get('cause') or d.get('message')}" for d in rec["diverged"])
            problems.append(f"{m}: every seed diverged, no median model ({causes or 'no seed finished'}; "
                            f"lower train.learning_rate, now {ctx.cfg.train.learning_rate:g})")
        keys = [(r.get("epoch"), r.get("seed")) for r in read_metrics(folder)]
        if len(set(keys)) != len(keys):
            problems.append(f"{m}: metrics.jsonl has {len(keys) - len(set(keys))} duplicate (epoch, seed) rows")
    return problems


def check_train_world(ctx: StageContext) -> list[str]:
    """Every trained world-model seed (on every VAE seed of the closed loop) finished without
    diverging, with a finite test NLL below :func:`mqvae_jax.world.divergence_bound`."""
    problems = []
    for m in ctx.cfg.train.methods:
        for k in ctx.cfg.world.maskings:
            folder = ctx.dir / world_name(m, k)
            if not (folder / "summary.json").exists():
                continue  # skipped (no active latent dimension), recorded in the stage summary
            combo = load_world_summary(folder / "summary.json", optional=False)
            units = combo.get("vae_units") or [{"vae_seed": None, "world_seeds": combo.get("world_seeds", [])}]
            for u in units:
                where = world_name(m, k) + (f" VAE seed {u['vae_seed']}" if len(units) > 1 else "")
                problems += _world_seed_problems(where, u.get("world_seeds") or [])
    return problems


def _world_seed_problems(combo: str, seeds) -> list[str]:
    problems = []
    for ws in seeds:
        name = f"{combo} seed {ws['seed_index']}"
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
        if not (dataset_dir(root) / "meta.json").exists():
            return  # the stage itself reports the missing dataset
        sizes = load_dataset_meta(dataset_dir(root)).get("sizes") or {}
        n = sizes.get("train")
        if n is not None:
            if cfg.train.max_train > 0:
                n = min(n, cfg.train.max_train)
            if cfg.train.batch_size > n:
                raise ConfigError("train.batch_size", f"{cfg.train.batch_size} exceeds the {n} training tuples "
                                                      f"({dataset_dir(root) / 'meta.json'}); at most {n}")


# --------------------------------------------------------------------------- stage 6: report


def stage_report(ctx: StageContext) -> dict:
    return report.write_report(ctx.root, ctx.dir, ctx.cfg, progress=ctx.progress)


STAGE_FUNCS: dict[str, Callable[[StageContext], dict]] = {
    "collect": stage_collect,
    "train-vae": stage_train_vae,
    "analyze": stage_analyze,
    "train-world": stage_train_world,
    "evaluate": stage_evaluate,
    "report": stage_report,
}
