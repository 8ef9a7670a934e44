"""What a trained VAE's latent dims hold, and how its loss terms balance.

For the median model of a training folder (``mqvae train`` output, or ``RUN/train-vae/METHOD``
of a pipeline run) and a dataset with the true state (mqvae_jax.core.data ``state``):

- the std spectrum of the encoder means (on ``--split``, the paper's training split), Hoyer
  sparsity, the active dims (std > ``--threshold``), the encoder's posterior std;
- linear and MLP probe R^2 of every true factor from the active dims and from all dims
  (fit on train, scored on test; :func:`mqvae_jax.core.latent.probe_r2`) and the threshold sweep;
- test reconstruction MSE of the image and the vector;
- the terms of Eq. (23) on ``--balance-n`` test tuples (:func:`mqvae_jax.core.losses.mqvae_terms`)
  with the gradient norm of each weighted term over all parameters.

    python scripts/probe_latents.py --vae RUN/train-vae/qvae --data RUN/collect/dataset --out probe.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def term_balance(model, params, qc, img_u8, vec, seed: int = 0) -> dict:
    """Batch means of the weighted terms of Eq. (23) and their gradient norms (all params).

    ``recon`` is ``p(z)^(1-q) sum_c zeta_c p(x_<c|z)^(1-q_<c) ln_qc p(x_c|z)``, ``reg`` is
    ``beta ln_q p(z)``, ``entropy`` is ``-gamma ln_q p(z|x)``; ``log_px_<class>`` the plain
    log-likelihoods; ``post_std`` the encoder's std per dim (mean over tuples)."""
    import jax
    import jax.numpy as jnp

    from mqvae_jax.core.losses import mqvae_terms, vae_log_densities
    from mqvae_jax.core.networks import image_to_unit

    img = image_to_unit(jnp.asarray(img_u8))
    vec = jnp.asarray(vec, jnp.float32)
    key = jax.random.PRNGKey(seed)

    def parts(p):
        out, ll, log_pz, log_pz_x = vae_log_densities(p, img, vec, key, model=model, config=qc)
        t = mqvae_terms({c: ll[c] for c in qc.class_names}, log_pz, log_pz_x, qc)
        return {"recon": jnp.mean(t["prior_factor"] * t["recon"]), "reg": qc.beta * jnp.mean(t["reg"]),
                "entropy": qc.gamma * jnp.mean(t["entropy"]), "log_px_img": jnp.mean(ll["img"]),
                "log_px_vec": jnp.mean(ll["vec"]), "prior_factor": jnp.mean(t["prior_factor"]),
                "post_std": jnp.mean(jnp.exp(out["z_log_std"]), 0)}

    vals = jax.jit(parts)(params)
    rec = {k: float(v) for k, v in vals.items() if k != "post_std"}
    rec["post_std"] = np.asarray(vals["post_std"]).tolist()
    for term in ("recon", "reg", "entropy"):
        g = jax.jit(jax.grad(lambda p, t=term: parts(p)[t]))(params)
        rec[f"grad_norm_{term}"] = float(jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(g))))
    return rec


def scale_response(model, params, img_u8, vec, factors=(0.5, 0.8, 1.25)) -> dict:
    """How much the decoded image changes when every latent dim is scaled by ``c``: image MSE
    between ``decode(c * E[z|x])`` and ``decode(E[z|x])`` and against the data, per ``c``.

    A decoder whose first layer is followed by LayerNorm is close to invariant to a common
    scale of z (exactly so without the layer's bias), so the prior can shrink every dim at
    almost no reconstruction cost: the absolute std of a dim then says little about use."""
    import jax
    import jax.numpy as jnp

    from mqvae_jax.core.networks import VAE, image_to_unit

    x = image_to_unit(jnp.asarray(img_u8))
    mean, _ = model.apply(params, x, jnp.asarray(vec, jnp.float32), method=VAE.encode)
    dec = jax.jit(lambda z: model.apply(params, z, method=VAE.decode_mean)["img"])  # the likelihood's mean
    base = dec(mean)
    out = {"mse_data": float(jnp.mean((base - x) ** 2))}
    for c in factors:
        y = dec(c * mean)
        out[f"x{c}"] = {"mse_vs_unscaled": float(jnp.mean((y - base) ** 2)), "mse_data": float(jnp.mean((y - x) ** 2))}
    return out


def probe_run(vae_dir, data_dir, threshold: float = 0.15, split: str = "train", balance_n: int = 256,
              mlp_steps: int = 1500, seed: int = 0, score: str = "test") -> dict:
    """``score``: where the probes are scored -- ``"test"`` (fit on train), or ``"holdout"`` (fit on
    the first 80 % of the training split's rows, scored on its last 20 %: whole episodes, and
    many more target heights than the 10-episode test split)."""
    from mqvae_jax.core import latent
    from mqvae_jax.vae import io as train_mod
    from mqvae_jax.core.data import load_dataset, state_names
    from mqvae_jax.core.losses import QVAEConfig

    splits, meta = load_dataset(data_dir)
    names = state_names(meta)
    if not names:
        raise ValueError(f"{data_dir}: no 'state' arrays (recollect the dataset)")
    model, params = train_mod.load_vae(vae_dir)
    cfg = json.loads((Path(vae_dir) / "config.json").read_text())
    qc = QVAEConfig.from_dict(cfg["qvae"])
    z = {s: train_mod.encode_dataset(model, params, splits[s]["img"], splits[s]["vec"])[0] for s in ("train", "test")}
    if split not in z:
        z[split] = train_mod.encode_dataset(model, params, splits[split]["img"], splits[split]["vec"])[0]
    std = np.asarray(latent.dimension_std(z[split]))
    mask = std > threshold
    if score == "test":
        z_fit, st_fit, z_sc, st_sc = z["train"], splits["train"]["state"], z["test"], splits["test"]["state"]
    else:  # the training split's last episodes (rows are whole episodes in order): many more targets
        cut = int(0.8 * z["train"].shape[0])
        z_fit, z_sc = z["train"][:cut], z["train"][cut:]
        st_fit, st_sc = splits["train"]["state"][:cut], splits["train"]["state"][cut:]
    mk = {"steps": mlp_steps, "seed": seed}
    probes = {}
    for label, dims in (("active", mask), ("all", None)):
        probes[label] = {"linear": latent.probe_r2(z_fit, st_fit, z_sc, st_sc, dims, kind="linear").tolist(),
                         "mlp": latent.probe_r2(z_fit, st_fit, z_sc, st_sc, dims, kind="mlp", **mk).tolist()}
    sweep = latent.threshold_sweep(z_fit, st_fit, z_sc, st_sc, z_for_std=z[split], mlp_kwargs=mk)
    rimg, rvec = train_mod.reconstruct(model, params, splits["test"]["img"], splits["test"]["vec"])
    test = splits["test"]
    n = min(balance_n, test["img"].shape[0])
    bal = term_balance(model, params, qc, test["img"][:n], test["vec"][:n], seed=seed)
    # signal-to-noise per dim: spread of the encoder means over the encoder's own std
    zs, zls = train_mod.encode_dataset(model, params, splits[split]["img"], splits[split]["vec"])
    snr = np.std(zs, axis=0, ddof=1) / np.mean(np.exp(zls), axis=0)
    scale = scale_response(model, params, test["img"][:n], test["vec"][:n])
    return {"vae": str(vae_dir), "data": str(data_dir), "qvae": qc.to_dict(), "state_names": names, "score": score,
            "split": split, "threshold": threshold, "std_sorted": np.sort(std)[::-1].tolist(),
            "n_active": int(mask.sum()), "active_dims": np.flatnonzero(mask).tolist(),
            "hoyer": float(latent.hoyer_sparsity(z[split])),
            "mse_img": float(np.mean((rimg - test["img"].astype(np.float32) / 255.0) ** 2)),
            "mse_vec": float(np.mean((rvec - test["vec"]) ** 2)),
            "probe": probes, "sweep": sweep, "balance": bal, "balance_n": n,
            "snr_sorted_by_std": snr[np.argsort(-std)].tolist(), "scale_response": scale}


def summary_line(r: dict) -> str:
    names = r["state_names"]
    fmt = lambda v: ", ".join(f"{n} {x:.2f}" for n, x in zip(names, v))  # noqa: E731
    b = r["balance"]
    return "\n".join([
        f"{r['vae']}: {r['n_active']} active (std > {r['threshold']}), Hoyer {r['hoyer']:.3f}, "
        f"MSE img {r['mse_img']:.4f} vec {r['mse_vec']:.2e}",
        "  std: " + " ".join(f"{s:.3f}" for s in r["std_sorted"][:10]) + " ...",
        f"  active MLP R^2: {fmt(r['probe']['active']['mlp'])}",
        f"  active lin R^2: {fmt(r['probe']['active']['linear'])}",
        f"  all    MLP R^2: {fmt(r['probe']['all']['mlp'])}",
        f"  all    lin R^2: {fmt(r['probe']['all']['linear'])}",
        "  sweep (MLP): " + "; ".join(f"{s['threshold']}: n={s['n_active']} min R^2 {np.nanmin(s['r2_mlp']):.2f}"
                                      for s in r["sweep"]),
        f"  terms: recon {b['recon']:.4g} reg {b['reg']:.4g} entropy {b['entropy']:.4g}; log p(img) "
        f"{b['log_px_img']:.1f} log p(vec) {b['log_px_vec']:.1f}; grad norms recon {b['grad_norm_recon']:.3g} "
        f"reg {b['grad_norm_reg']:.3g} entropy {b['grad_norm_entropy']:.3g}",
        "  SNR (std of means / posterior std, dims by std): " + " ".join(f"{v:.0f}" for v in r["snr_sorted_by_std"][:10])
        + " ... " + " ".join(f"{v:.0f}" for v in r["snr_sorted_by_std"][-3:]),
        "  decode(c z) image MSE vs decode(z): " + ", ".join(
            f"c={k[1:]} {v['mse_vs_unscaled']:.2e}" for k, v in r["scale_response"].items() if k != "mse_data"),
        "  posterior std (sorted): " + " ".join(f"{s:.3f}" for s in sorted(b["post_std"])[::-1][:8]) + " ...",
    ])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vae", required=True, action="append", help="training folder(s) with a median model")
    p.add_argument("--data", required=True, help="dataset folder with state arrays")
    p.add_argument("--threshold", type=float, default=0.15)
    p.add_argument("--split", default="train")
    p.add_argument("--balance-n", type=int, default=256)
    p.add_argument("--mlp-steps", type=int, default=1500)
    p.add_argument("--score", choices=("test", "holdout"), default="test",
                   help="score the probes on the test split, or on the training split's last 20 %% of episodes")
    p.add_argument("--out", help="JSON file (a list, one entry per --vae)")
    a = p.parse_args(argv)
    res = []
    for v in a.vae:
        r = probe_run(v, a.data, a.threshold, a.split, a.balance_n, a.mlp_steps, score=a.score)
        print(summary_line(r), flush=True)
        res.append(r)
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
