"""Stage ``train-world``: the world models of every method x masking (Tables A2, A3).

For each combination: the latent transitions from analyze's encoder means (restricted to the
mask for ``masked``), every world-model seed trained in one vmapped program and saved, and seed
0's test NLL, one-step reward predictions and decoded open-loop predictions (Fig. 14 /
exp_reward). The combinations run one after the other, or in ``world.workers`` processes
(:mod:`mqvae_jax.experiment.parallel`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping

import jax
import numpy as np
from tqdm.auto import tqdm

from mqvae_jax import world as wmod
from mqvae_jax.core.data import load_dataset
from mqvae_jax.core.events import write_curves
from mqvae_jax.experiment.analysis import load_analysis
from mqvae_jax.experiment.config import RunConfig, run_seed
from mqvae_jax.experiment.context import StageContext, progress_items
from mqvae_jax.experiment.layout import dataset_dir, median_seed, vae_seed_dir, world_name, world_seed_dir, write_json
from mqvae_jax.experiment.parallel import job_workers, run_jobs
from mqvae_jax.vae.io import load_vae


def world_model_config(cfg: RunConfig, index: int = 0, seed_index: int = 0, unit: int = 0):
    """World-model config of combination ``index``, world-model seed ``seed_index``, on the
    ``unit``-th VAE seed of the closed loop (0: the median model)."""
    return cfg.world.layer(seed=run_seed(cfg, "world", combo_index=index, world_seed=seed_index, vae_unit=unit))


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
    """World models of every method x masking: every seed trained and saved, seed 0 evaluated;
    the combinations in ``world.workers`` processes side by side (:mod:`mqvae_jax.experiment.parallel`)."""
    jobs = [(m, k) for m in ctx.cfg.train.methods for k in ctx.cfg.world.maskings]
    workers = job_workers(ctx.cfg.world.workers, len(jobs), log=ctx.log)
    if workers <= 1:
        splits, pred_starts = _world_inputs(ctx)
        return {world_name(m, k): _train_world_combo(ctx, j, m, k, splits, pred_starts)
                for j, (m, k) in enumerate(progress_items(jobs, ctx.progress, "world models"))}
    ctx.log(f"{len(jobs)} combinations, {workers} processes side by side (world.workers)")
    # workers log their lines but draw no bars (theirs would overwrite each other); this one counts combinations
    wctx = dataclasses.replace(ctx, bars=False)
    bar = None
    if ctx.progress:
        bar = tqdm(total=len(jobs), desc="world models", unit="item", leave=False)
    try:
        results = run_jobs(train_world_job, [(wctx, j, m, k) for j, (m, k) in enumerate(jobs)], workers,
                           on_done=lambda i, r: bar.update(1) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    return {world_name(m, k): r for (m, k), r in zip(jobs, results)}


def train_world_job(ctx: StageContext, j: int, m: str, k: str) -> dict:
    """Combination ``j`` alone, its inputs read from the run folder (module level: a worker
    process runs it)."""
    splits, pred_starts = _world_inputs(ctx)
    return _train_world_combo(ctx, j, m, k, splits, pred_starts)


def _world_inputs(ctx: StageContext):
    splits, _ = load_dataset(dataset_dir(ctx.root))
    return splits, _prediction_starts(ctx.cfg, splits["test"])


def _prediction_starts(cfg: RunConfig, test: Mapping) -> np.ndarray:
    """The test windows of the open-loop predictions (Fig. 14), the same for every combination."""
    w = cfg.world
    starts = window_starts(test, w.horizon)
    rng = np.random.default_rng(run_seed(cfg, "windows"))
    return np.sort(rng.choice(starts, size=min(w.num_pred, len(starts)), replace=False)) if len(starts) else starts


def _train_world_combo(ctx: StageContext, j: int, m: str, k: str, splits: Mapping, pred_starts) -> dict:
    """Combination ``j`` (method ``m``, masking ``k``): its world models on every VAE seed of the
    closed loop (``evaluate.vae_seeds``) trained, saved and evaluated; returns its entry of the
    stage's summary. The combination's folder holds the median model's world models, its
    ``summary.json`` (which lists every VAE seed's under ``vae_units``) and the figures' data; another
    VAE seed's are in ``vae-seed-<seed>/``."""
    median = median_seed(ctx.root, m)
    info, _ = load_analysis(ctx.root, m)
    units = info.get("closed_loop_seeds") or [median]
    folder = ctx.dir / world_name(m, k)
    records = [_train_world_unit(ctx, j, ui, s, m, k, splits, pred_starts if ui == 0 else None,
                                 vae_seed_dir(folder, s, median)) for ui, s in enumerate(units)]
    rec = records[0]
    if "skipped" in rec and len(units) == 1:
        return {"skipped": rec["skipped"]}
    listing = [{"vae_seed": s, "dir": str(vae_seed_dir(folder, s, median).relative_to(folder)),
                **{key: r[key] for key in ("skipped", "state_dim", "world_seeds") if key in r}}
               for s, r in zip(units, records)]
    if "skipped" in rec:  # the median's mask is empty, other VAE seeds' are not: keep the listing
        write_json(folder / "summary.json", {"method": m, "masking": k, "skipped": rec["skipped"],
                                             "world_seeds": [], "vae_units": listing})
        return {"skipped": rec["skipped"], "vae_units": len(units)}
    rec["vae_units"] = listing
    write_json(folder / "summary.json", rec)
    return {key: rec[key] for key in ("state_dim", "params", "test_nll_dyn_mean", "test_nll_rew_mean")}


def _train_world_unit(ctx: StageContext, j: int, ui: int, vae_seed: int, m: str, k: str, splits: Mapping,
                      pred_starts, folder: Path) -> dict:
    """The world models of combination ``j`` on the ``ui``-th VAE seed of the closed loop
    (``vae_seed``): trained and saved in ``folder``; the median's (``ui`` 0) also evaluated for the
    figures. Returns the unit's record (written as ``folder/summary.json`` for every other seed)."""
    info, lat = load_analysis(ctx.root, m, vae_seed if ui else None)
    name = f"{m}/{k}" + (f" VAE seed {vae_seed}" if ui else "")
    mask = np.asarray(info["mask"], bool) if k == "masked" else None
    if mask is not None and not mask.any():
        # A fully collapsed latent space leaves no state; record it instead of failing the run.
        ctx.log(f"{name}: no active dimension (all std <= {info['threshold']}); world model skipped")
        return {"skipped": "no active latent dimension", "vae_seed": vae_seed}
    data = {s: wmod.latent_transitions(lat[f"{s}_z_mean"], lat[f"{s}_next_z_mean"], splits[s]["action"],
                                       splits[s]["reward"], mask) for s in ("train", "val", "test")}
    seeds, trained = _train_world_seeds(ctx, j, name, data, mask, lat, folder, ui)
    # The figures' data and the summary describe seed 0 (its member 0 for an ensemble).
    wcfg, wm, nll = trained[0]
    if ui == 0:
        _save_test_eval(ctx, m, wm, nll, data["test"], splits["test"], lat, mask, pred_starts, folder)
    sizes = {"params": wmod.param_count(wm), "io": wmod.layer_sizes(wm), "state_dim": wm.state_dim}
    rec = {"method": m, "masking": k, "vae_seed": vae_seed, "state_dim": int(wm.state_dim), **sizes,
           "test_nll_dyn_mean": float(np.mean(nll["dyn"])), "test_nll_dyn_max": float(np.max(nll["dyn"])),
           "test_nll_rew_mean": float(np.mean(nll["rew"])), "test_nll_rew_max": float(np.max(nll["rew"])),
           "config": wcfg.to_dict(), "world_seeds": seeds}
    if ctx.cfg.world.ensemble_size > 1:
        rec["ensemble_size"] = ctx.cfg.world.ensemble_size  # params / io / the figures are one member's
    if ui:
        write_json(folder / "summary.json", rec)
    ctx.log(f"{name}: S={wm.state_dim}, params {rec['params']['total']}, test NLL dyn "
            f"{rec['test_nll_dyn_mean']:.3f} rew {rec['test_nll_rew_mean']:.3f}")
    return rec


def _train_world_seeds(ctx: StageContext, j: int, name: str, data: Mapping, mask, lat: Mapping, folder: Path,
                       unit: int = 0):
    """Every world-model seed of combination ``j`` trained and saved: ``(seed records,
    [(config, model, test NLL)] of each seed's first member)``."""
    cfg, w = ctx.cfg, ctx.cfg.world
    seeds, trained = [], []
    # Every world-model seed of the combination (and, with world.ensemble_size > 1, every
    # member of its ensemble) in one vmapped program; with one model per seed each equals a
    # model trained alone with its seed (world.training.train_world_models).
    E = w.ensemble_size
    wcfgs = [world_model_config(cfg, j, si, unit) for si in range(w.num_seeds)]
    wms, hists = wmod.train_world_ensembles(data["train"], data["val"], wcfgs[0],
                                            [jax.random.PRNGKey(c.seed) for c in wcfgs], E,
                                            progress=ctx.progress and ctx.bars, mask=mask,
                                            latent_dim=lat["train_z_mean"].shape[1])
    for si, (wcfg_i, wm_i, hist) in enumerate(zip(wcfgs, wms, hists)):
        rec_i, member0 = _save_world_seed(ctx, folder, si, wcfg_i, wm_i, hist, data["test"], name)
        seeds.append(rec_i)
        trained.append(member0)
    return seeds, trained


def _save_world_seed(ctx: StageContext, folder: Path, si: int, wcfg_i, wm_i, hist, test: Mapping, name: str):
    """Seed ``si``'s model file, history, NLL curves and test NLL: ``(its record, (config,
    first member, its test NLL))``; a diverged member is logged."""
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
    r_pred, _ = members[0].reward(test["s"], test["a"])
    reward_mse = float(np.mean((np.asarray(r_pred) - np.asarray(test["r"])) ** 2))
    dead = [(e, h["diverged_epoch"]) for e, h in enumerate(member_hists) if h["diverged_epoch"] is not None]
    rec_i = {"seed_index": si, "seed": wcfg_i.seed, "dir": str(sdir.relative_to(folder)),
             # an ensemble's: the mean over its members of each member's mean test NLL
             "test_nll_dyn_mean": float(np.mean([np.mean(n["dyn"]) for n in nlls])),
             "test_nll_rew_mean": float(np.mean([np.mean(n["rew"]) for n in nlls])),
             "diverged_epoch": min(d for _, d in dead) if dead else None,
             # the first member's one-step reward error on the test split (the prediction-parity claim)
             "test_reward_mse": reward_mse,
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
    # One-step reward prediction on the test split (Fig. 15).
    r_mean, _ = wm.reward(test_data["s"], test_data["a"])
    # H-step open-loop predictions from test windows, decoded by the VAE (Fig. 14).
    model, params = load_vae(Path(ctx.root) / "train-vae" / m)
    pred = _open_loop_predictions(wmod, wm, model, params, test, lat, mask, pred_starts, ctx.cfg.world.horizon)
    np.savez(folder / "test_eval.npz", nll_dyn=nll["dyn"], nll_rew=nll["rew"],
             reward_pred=np.asarray(r_mean, np.float32), reward_true=test_data["r"], **pred)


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
