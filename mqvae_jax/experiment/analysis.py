"""Stage ``analyze``: what each method's VAE seeds encode. For the median model (and, with
``evaluate.vae_seeds > 1``, every other VAE seed of the closed loop): the encoder means of every
split, Hoyer sparsity, the per-dimension std and the mask ``std > analyze.threshold``, the test
reconstruction error; for the median, the reconstructions of Fig. 7 and the probes of what
every seed's dims hold (:mod:`mqvae_jax.experiment.probes`), and once the simulator's own minimal
realization."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from mqvae_jax.core import latent
from mqvae_jax.core.data import SPLITS, load_dataset, state_names
from mqvae_jax.experiment import probes
from mqvae_jax.experiment.artifacts import load_analysis_record, load_latents, load_train_summary
from mqvae_jax.experiment.config import run_seed
from mqvae_jax.experiment.context import StageContext, progress_items
from mqvae_jax.experiment.layout import (
    closed_loop_seeds, dataset_dir, median_seed, method_dirs, vae_seed_dir, write_json,
)
from mqvae_jax.vae.io import encode_dataset, load_vae, reconstruct


def _encode_split(model, params, split: Mapping, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    z, _ = encode_dataset(model, params, split["img"], split["vec"], batch_size=batch_size)
    zn, _ = encode_dataset(model, params, split["next_img"], split["next_vec"], batch_size=batch_size)
    return np.asarray(z, np.float32), np.asarray(zn, np.float32)


def _latent_record(model, params, splits: Mapping, a, test) -> tuple[dict, dict, np.ndarray, np.ndarray]:
    """``(latents by split, analysis record, reconstructed test images, vectors)`` of one VAE:
    encoder means of every split, the per-dimension std, the mask ``std > analyze.threshold``,
    Hoyer sparsity and the test reconstruction error (the paper's "same level of reconstruction")."""
    lat = {}
    for s in SPLITS:
        lat[f"{s}_z_mean"], lat[f"{s}_next_z_mean"] = _encode_split(model, params, splits[s], a.batch_size)
    z = lat[f"{a.split}_z_mean"]
    std = np.asarray(latent.dimension_std(z))
    mask = np.asarray(latent.active_mask(z, a.threshold))
    hoyer = {s: float(latent.hoyer_sparsity(lat[f"{s}_z_mean"])) for s in SPLITS}
    rimg, rvec = reconstruct(model, params, test["img"], test["vec"], a.batch_size)
    img01 = test["img"].astype(np.float32) / 255.0
    rec = {"split": a.split, "threshold": a.threshold, "latent_dim": int(z.shape[1]), "std": std.tolist(),
           "order": np.argsort(-std, kind="stable").tolist(), "mask": mask.tolist(), "n_active": int(mask.sum()),
           "hoyer": hoyer, "recon_mse_img": float(np.mean((rimg - img01) ** 2)),
           "recon_mse_vec": float(np.mean((rvec - test["vec"]) ** 2))}
    lat["z_fill"] = z.mean(axis=0).astype(np.float32)
    return lat, rec, rimg, rvec


def stage_analyze(ctx: StageContext) -> dict:
    a = ctx.cfg.analyze
    splits, meta = load_dataset(dataset_dir(ctx.root))
    rng = np.random.default_rng(run_seed(ctx.cfg, "analyze"))
    test = splits["test"]
    recon_idx = np.sort(rng.choice(test["img"].shape[0], size=min(a.num_recon, test["img"].shape[0]), replace=False))
    names = state_names(meta)
    probing = bool(a.probe and names and "state" in splits[a.split])
    out = {}
    known = ctx.task.minimal_factors
    if probing and known:  # the benchmark's minimum by construction, not fitted
        minimal = {"minimal": list(known), "dimension": len(known), "names": names, "known": True, "max_loss": None}
        write_json(ctx.dir / "minimal.json", minimal)
        out["minimal"] = {k: minimal[k] for k in ("minimal", "dimension", "max_loss")}
    elif probing and a.minimal_steps:
        minimal = probes.minimal_realization(ctx, splits, names)
        write_json(ctx.dir / "minimal.json", minimal)
        out["minimal"] = {k: minimal[k] for k in ("minimal", "dimension", "max_loss")}
    for m, mdir in progress_items(method_dirs(ctx.root, ctx.cfg).items(), ctx.progress, "analyze"):
        model, params = load_vae(mdir)
        lat, rec, rimg, rvec = _latent_record(model, params, splits, a, test)
        z = lat[f"{a.split}_z_mean"]
        folder = ctx.dir / m
        folder.mkdir(parents=True, exist_ok=True)
        np.savez(folder / "latents.npz", **lat)
        np.savez(folder / "recon.npz", index=recon_idx, img=test["img"][recon_idx], vec=test["vec"][recon_idx],
                 recon_img=(np.clip(rimg[recon_idx], 0, 1) * 255).round().astype(np.uint8),
                 recon_vec=rvec[recon_idx].astype(np.float32))
        median = median_seed(ctx.root, m)
        rec = {"method": m, "vae_seed": median, **rec}
        units = closed_loop_seeds(load_train_summary(mdir / "summary.json"), ctx.cfg.evaluate.vae_seeds)
        rec["closed_loop_seeds"] = units
        if probing:
            rec["probe"] = probes.method_probes(ctx, m, mdir, splits, names, z, a.split)
        write_json(folder / "analysis.json", rec)
        out[m] = {"n_active": rec["n_active"], "hoyer": rec["hoyer"][a.split], "recon_mse_img": rec["recon_mse_img"],
                  "recon_mse_vec": rec["recon_mse_vec"], "closed_loop_seeds": units}
        ctx.log(f"{m}: {rec['n_active']}/{rec['latent_dim']} active dims (std > {a.threshold}), "
                f"Hoyer {rec['hoyer'][a.split]:.3f}")
        for s in units[1:]:  # every other VAE seed of the closed loop: its own latents and mask
            lat_s, rec_s, _, _ = _latent_record(*load_vae(mdir, seed=s), splits, a, test)
            sdir = vae_seed_dir(folder, s, median)
            sdir.mkdir(parents=True, exist_ok=True)
            np.savez(sdir / "latents.npz", **lat_s)
            write_json(sdir / "analysis.json", {"method": m, "vae_seed": s, **rec_s})
            out[m].setdefault("n_active_per_seed", {})[str(s)] = rec_s["n_active"]
            ctx.log(f"{m} VAE seed {s}: {rec_s['n_active']}/{rec_s['latent_dim']} active dims")
    return out


def load_analysis(root, method: str, vae_seed: int | None = None) -> tuple[dict, dict]:
    """``(analysis.json, latents.npz as dict)`` of ``method``'s median model, or of VAE seed
    ``vae_seed`` (one of the closed loop's, ``evaluate.vae_seeds``)."""
    folder = vae_seed_dir(Path(root) / "analyze" / method, vae_seed, median_seed(root, method))
    return load_analysis_record(folder / "analysis.json"), load_latents(folder / "latents.npz")
