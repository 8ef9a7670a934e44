"""What the latent dims hold: the analyze stage's probes of every VAE seed against the true state,
and the simulator's own minimal realization (issue "Minimal realization, measured").

Probes are fitted on the first 80 % of the training split's rows and scored on the last 20 %:
rows are whole episodes in order, so the scored episodes are unseen and hold many more target
heights than the small test split. The mask of each seed is computed as the paper does, on the
training split (``analyze.split``).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from mqvae_jax import vae
from mqvae_jax.core import latent
from mqvae_jax.experiment.layout import read_json

HOLDOUT = 0.2  # fraction of the training split's rows (its last episodes) the probes are scored on


def holdout(arr):
    """``(fit, score)`` rows of a training-split array: the first 80 % and the last 20 %."""
    cut = int(round((1.0 - HOLDOUT) * len(arr)))
    return arr[:cut], arr[cut:]


def seed_probe(z_train, state_train, threshold: float, mlp_steps: int, seed: int = 0) -> dict:
    """One VAE seed: its std spectrum, active dims and the linear / MLP probe R^2 of each true
    factor from the active dims and from all dims (scored on the held-out episodes)."""
    std = np.asarray(latent.dimension_std(z_train))
    mask = std > threshold
    (zf, zs), (sf, ss) = holdout(z_train), holdout(state_train)
    rec = {"std_sorted": np.sort(std)[::-1].tolist(), "n_active": int(mask.sum()),
           "active_dims": np.flatnonzero(mask).tolist(), "hoyer": float(latent.hoyer_sparsity(z_train))}
    for label, dims in (("active", mask), ("all", None)):
        rec[label] = {"linear": latent.probe_r2(zf, sf, zs, ss, dims, kind="linear").tolist(),
                      "mlp": latent.probe_r2(zf, sf, zs, ss, dims, kind="mlp", steps=mlp_steps, seed=seed).tolist()}
    return rec


def correlation(z_train, state_train) -> list[list[float]]:
    """``|corr|`` of every latent dim with every true factor, ``[|Z|][F]`` (NaN for a constant one)."""
    z = np.asarray(z_train, np.float64)
    s = np.asarray(state_train, np.float64)
    zc, sc = z - z.mean(0), s - s.mean(0)
    den = np.sqrt((zc ** 2).sum(0))[:, None] * np.sqrt((sc ** 2).sum(0))[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(zc.T @ sc) / den
    return np.where(den > 0, c, np.nan).tolist()


def carries_minimum(rec: Mapping, names, minimal, r2_min: float = 0.9) -> bool:
    """Whether a seed's active dims carry every factor of the minimum (MLP R^2 >= ``r2_min``) with
    at most one dim more than the minimum -- the issue's criterion of a minimal realization."""
    idx = [list(names).index(f) for f in minimal]
    r2 = np.asarray(rec["active"]["mlp"], np.float64)
    return bool(rec["n_active"] <= len(minimal) + 1 and np.all(r2[idx] >= r2_min))


def method_probes(ctx, method: str, mdir, splits, names, median_z, split: str) -> dict:
    """``probe`` record of one method: the median model's probes, threshold sweep and ``|corr|``
    map, and the probes of every (or ``analyze.probe_seeds``) non-diverged seed."""
    a = ctx.cfg.analyze
    st = splits[split]["state"]
    summary = read_json(mdir / "summary.json")
    dead = {d["seed"] for d in summary.get("diverged", [])}
    seeds = [s for s in summary["seeds"] if s not in dead]
    if a.probe_seeds:
        seeds = seeds[: a.probe_seeds]
    per_seed = []
    for s in seeds:
        model, params = vae.load_vae(mdir, seed=s)
        z, _ = vae.encode_dataset(model, params, splits[split]["img"], splits[split]["vec"], batch_size=a.batch_size)
        per_seed.append({"seed": int(s), **seed_probe(z, st, a.threshold, a.probe_mlp_steps)})
    (zf, zs), (sf, ss) = holdout(median_z), holdout(st)
    median = {"seed": summary.get("median_seed"), **seed_probe(median_z, st, a.threshold, a.probe_mlp_steps)}
    sweep = latent.threshold_sweep(zf, sf, zs, ss, z_for_std=median_z, mlp_kwargs={"steps": a.probe_mlp_steps})
    ctx.log(f"{method}: probed the median model and {len(per_seed)} seeds against {len(names)} true factors")
    return {"names": list(names), "score": f"last {HOLDOUT:.0%} of the {split} split's rows (whole episodes)",
            "median": median, "sweep": sweep, "corr": correlation(median_z, st), "seeds": per_seed}


def minimal_realization(ctx, splits, names) -> dict:
    """The simulator's measured minimal realization from the true state (``minimal.json``)."""
    a = ctx.cfg.analyze
    fit, score = {}, {}
    for k in ("state", "action", "next_state", "reward"):
        fit[k], score[k] = holdout(splits["train"][k])
    rec = latent.minimal_factors(fit, score, names, max_loss=a.minimal_max_loss,
                                 mlp_kwargs={"steps": a.minimal_steps})
    ctx.log(f"the simulator's minimal realization: {rec['dimension']} factors {rec['minimal']} "
            f"(R^2 loss <= {a.minimal_max_loss} per target)")
    return rec
