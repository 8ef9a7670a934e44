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
    dataset_dir, method_dirs, read_json, world_name, world_seed_dir, write_json,
)


from mqvae_jax.experiment.context import StageContext, StageError, task_module  # noqa: E402,F401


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
    from mqvae_jax import vae as train_mod

    data = _train_dataset(ctx)
    out = {}
    for i, m in enumerate(ctx.cfg.train.methods):
        ctx.log(f"method {m} ({i + 1}/{len(ctx.cfg.train.methods)}): {ctx.cfg.train.num_seeds} seeds x "
                f"{ctx.cfg.train.epochs} epochs in one program; its first epoch includes compiling it "
                "(about a minute on a 2-core CPU, less when the compilation cache has it)")
        summary = train_mod.train_vae(data, ctx.dir / m, ctx.cfg.qvae_config(m), train_config_for(ctx.cfg, i),
                                      resume=True, progress=ctx.progress)
        out[m] = {k: summary.get(k) for k in ("median_seed", "diverged", "seeds")
                  if k in summary}
    return out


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
    for m, mdir in _iter(method_dirs(ctx.root, ctx.cfg).items(), ctx.progress, "analyze"):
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


def world_model_config(cfg: RunConfig, index: int = 0, seed_index: int = 0):
    """World-model config of combination ``index``, world-model seed ``seed_index``."""
    from mqvae_jax.world import WorldModelConfig

    w = cfg.world
    return WorldModelConfig(dyn_hidden=tuple(w.dyn_hidden), rew_hidden=tuple(w.rew_hidden), dyn_lr=w.dyn_lr,
                            rew_lr=w.rew_lr, batch_size=w.batch_size, epochs=w.epochs,
                            seed=run_seed(cfg, "world", combo_index=index, world_seed=seed_index), predict_delta=w.predict_delta,
                            standardize_input=w.standardize_input, nll_beta=w.nll_beta)


def window_starts(split: Mapping, horizon: int) -> np.ndarray:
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
    """World models of every method x masking: every seed trained and saved, seed 0 evaluated."""
    from mqvae_jax.core.data import load_dataset

    splits, _ = load_dataset(dataset_dir(ctx.root))
    pred_starts = _prediction_starts(ctx.cfg, splits["test"])
    out = {}
    jobs = [(m, k) for m in ctx.cfg.train.methods for k in ctx.cfg.world.maskings]
    for j, (m, k) in enumerate(_iter(jobs, ctx.progress, "world models")):
        out[world_name(m, k)] = _train_world_combo(ctx, j, m, k, splits, pred_starts)
    return out


def _prediction_starts(cfg: RunConfig, test: Mapping) -> np.ndarray:
    """The test windows of the open-loop predictions (Fig. exp_pred), the same for every combination."""
    w = cfg.world
    starts = window_starts(test, w.horizon)
    rng = np.random.default_rng(run_seed(cfg, "windows"))
    return np.sort(rng.choice(starts, size=min(w.num_pred, len(starts)), replace=False)) if len(starts) else starts


def _train_world_combo(ctx: StageContext, j: int, m: str, k: str, splits: Mapping, pred_starts) -> dict:
    """Combination ``j`` (method ``m``, masking ``k``): its world models trained, saved and
    evaluated; returns its entry of the stage's summary."""
    from mqvae_jax import world as wmod

    info, lat = load_analysis(ctx.root, m)
    mask = np.asarray(info["mask"], bool) if k == "masked" else None
    if mask is not None and not mask.any():
        # A fully collapsed latent space leaves no state; record it instead of failing the run.
        ctx.log(f"{m}/{k}: no active dimension (all std <= {info['threshold']}); world model skipped")
        return {"skipped": "no active latent dimension"}
    data = {s: wmod.latent_transitions(lat[f"{s}_z_mean"], lat[f"{s}_next_z_mean"], splits[s]["action"],
                                       splits[s]["reward"], mask) for s in ("train", "val", "test")}
    folder = ctx.dir / world_name(m, k)
    seeds, trained = _train_world_seeds(ctx, j, f"{m}/{k}", data, mask, lat, folder)
    # The figures' data and the summary describe seed 0 (its member 0 for an ensemble).
    wcfg, wm, nll = trained[0]
    _save_test_eval(ctx, m, wm, nll, data["test"], splits["test"], lat, mask, pred_starts, folder)
    sizes = {"params": wmod.param_count(wm), "io": wmod.layer_sizes(wm), "state_dim": wm.state_dim}
    rec = {"method": m, "masking": k, "state_dim": int(wm.state_dim), **sizes,
           "test_nll_dyn_mean": float(np.mean(nll["dyn"])), "test_nll_dyn_max": float(np.max(nll["dyn"])),
           "test_nll_rew_mean": float(np.mean(nll["rew"])), "test_nll_rew_max": float(np.max(nll["rew"])),
           "config": wcfg.to_dict(), "world_seeds": seeds}
    if ctx.cfg.world.ensemble_size > 1:
        rec["ensemble_size"] = ctx.cfg.world.ensemble_size  # params / io / the figures are one member's
    write_json(folder / "summary.json", rec)
    ctx.log(f"{m}/{k}: S={wm.state_dim}, params {rec['params']['total']}, test NLL dyn "
            f"{rec['test_nll_dyn_mean']:.3f} rew {rec['test_nll_rew_mean']:.3f}")
    return {key: rec[key] for key in ("state_dim", "params", "test_nll_dyn_mean", "test_nll_rew_mean")}


def _train_world_seeds(ctx: StageContext, j: int, name: str, data: Mapping, mask, lat: Mapping, folder: Path):
    """Every world-model seed of combination ``j`` trained and saved: ``(seed records,
    [(config, model, test NLL)] of each seed's first member)``."""
    import jax

    from mqvae_jax import world as wmod

    cfg, w = ctx.cfg, ctx.cfg.world
    seeds, trained = [], []
    # Every world-model seed of the combination (and, with world.ensemble_size > 1, every
    # member of its ensemble) in one vmapped program; with one model per seed each equals a
    # model trained alone with its seed (world.training.train_world_models).
    E = w.ensemble_size
    wcfgs = [world_model_config(cfg, j, si) for si in range(w.num_seeds)]
    wms, hists = wmod.train_world_ensembles(data["train"], data["val"], wcfgs[0],
                                            [jax.random.PRNGKey(c.seed) for c in wcfgs], E,
                                            progress=ctx.progress, mask=mask,
                                            latent_dim=lat["train_z_mean"].shape[1])
    for si, (wcfg_i, wm_i, hist) in enumerate(zip(wcfgs, wms, hists)):
        rec_i, member0 = _save_world_seed(ctx, folder, si, wcfg_i, wm_i, hist, data["test"], name)
        seeds.append(rec_i)
        trained.append(member0)
    return seeds, trained


def _save_world_seed(ctx: StageContext, folder: Path, si: int, wcfg_i, wm_i, hist, test: Mapping, name: str):
    """Seed ``si``'s model file, history, NLL curves and test NLL: ``(its record, (config,
    first member, its test NLL))``; a diverged member is logged."""
    from mqvae_jax import world as wmod
    from mqvae_jax.core.events import write_curves

    E = ctx.cfg.world.ensemble_size
    sdir = world_seed_dir(folder, si)
    sdir.mkdir(parents=True, exist_ok=True)
    wmod.save_world_model(sdir / "world_model.npz", wm_i)  # an ensemble: one file of E members
    members = wm_i.members() if E > 1 else [wm_i]
    member_hists = hist if E > 1 else [hist]
    write_json(sdir / "history.json", {"members": hist} if E > 1 else hist)
    write_curves(sdir / "tensorboard", {(f"member{e}/" if E > 1 else "") + f"{part}/nll_{net}": h[f"{part}_{net}"]
                                        for e, h in enumerate(member_hists)
                                        for part in ("train", "val") for net in ("dyn", "rew")})
    nlls = [{key: np.asarray(v) for key, v in wmod.nll(mem, test).items()} for mem in members]
    dead = [(e, h["diverged_epoch"]) for e, h in enumerate(member_hists) if h["diverged_epoch"] is not None]
    rec_i = {"seed_index": si, "seed": wcfg_i.seed, "dir": str(sdir.relative_to(folder)),
             # an ensemble's: the mean over its members of each member's mean test NLL
             "test_nll_dyn_mean": float(np.mean([np.mean(n["dyn"]) for n in nlls])),
             "test_nll_rew_mean": float(np.mean([np.mean(n["rew"]) for n in nlls])),
             "diverged_epoch": min(d for _, d in dead) if dead else None,
             "nll_bound": wmod.divergence_bound(members[0])}
    if E > 1:
        rec_i["ensemble_size"] = E
        rec_i["members"] = [{"member": e, "test_nll_dyn_mean": float(np.mean(n["dyn"])),
                             "test_nll_rew_mean": float(np.mean(n["rew"])),
                             "diverged_epoch": h["diverged_epoch"]}
                            for e, (n, h) in enumerate(zip(nlls, member_hists))]
    for e, d in dead:
        ctx.log(f"{name} seed {si}{f' member {e}' if E > 1 else ''}: diverged at epoch {d} (non-finite "
                f"loss, gradient or update); it keeps its parameters from before")
    return rec_i, (wcfg_i, members[0], nlls[0])


def _save_test_eval(ctx: StageContext, m: str, wm, nll: Mapping, test_data: Mapping, test: Mapping, lat: Mapping,
                    mask, pred_starts, folder: Path) -> None:
    """``test_eval.npz``: the test NLL, one-step reward predictions and decoded open-loop predictions."""
    from mqvae_jax import vae as train_mod
    from mqvae_jax import world as wmod

    # One-step reward prediction on the test split (Fig. exp_reward).
    r_mean, _ = wm.reward(test_data["s"], test_data["a"])
    # H-step open-loop predictions from test windows, decoded by the VAE (Fig. exp_pred).
    model, params = train_mod.load_vae(Path(ctx.root) / "train-vae" / m)
    pred = _open_loop_predictions(wmod, wm, model, params, test, lat, mask, pred_starts, ctx.cfg.world.horizon)
    np.savez(folder / "test_eval.npz", nll_dyn=nll["dyn"], nll_rew=nll["rew"],
             reward_pred=np.asarray(r_mean, np.float32), reward_true=test_data["r"], **pred)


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


def _iter(items, progress: bool, desc: str):
    items = list(items)
    if not progress:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, desc=desc, unit="item", leave=False)


