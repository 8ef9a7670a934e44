"""Which change gives the q-VAE a minimal realization on stretch-reach? Train each variant at the
paper's settings (300 epochs, t-Adam lr 1e-4, batch 256, the paper's 2,983 tuples) with fewer
seeds, then probe what the median model's latent dims hold. ``--preset quick`` trains the
variants at the quick preset's CPU-sized schedule instead (48 epochs, t-Adam lr 1e-3, batch 32).

Variants (docs/stretch_reach.md, "Minimal realization: measurements"): ``paper`` (nothing
changed), ``vecstd`` (standardised vector observation, ``train.vec_standardize``), ``camera`` (a
real camera's exposure, lighting jitter and sensor noise, ``collect.camera_*``) and
``camera_vecstd`` (both), and the camera's three options one at a time: ``exposure`` (the gain
alone), ``sensor_noise`` (the per-pixel noise alone), ``light_jitter`` (the per-episode lighting
alone); ``exposure=G`` is the gain alone at level G (a dose-response scan between the clean
render, G = 1, and the camera model's 0.55). Every variant is the ``paper`` preset plus its
overrides, so with today's preset (arm state standardised) ``vecstd`` equals ``paper`` and
``camera`` equals ``camera_vecstd``. Per variant and method: the std spectrum, active dims, Hoyer, probe
R^2 of every true factor from the active dims and from all dims (scored on held-out training
episodes), the terms of Eq. (23) and their gradient norms (scripts/probe_latents.py).

    python scripts/stretch_variants.py --out variants.json [--seeds 5] [--variants paper,vecstd]
    python scripts/stretch_variants.py --out variants_quick.json --preset quick --seeds 1 --root runs/variants-quick
    python scripts/stretch_variants.py --out exposure_scan.json --preset quick --seeds 1 \
        --methods qvae,beta_vae --variants exposure=0.7,exposure=0.8,exposure=0.9
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

CAMERA = ("collect.camera_exposure=0.55", "collect.camera_sensor_noise=0.02", "collect.camera_light_jitter=0.1")
VARIANTS = {
    "paper": (),
    "vecstd": ("train.vec_standardize=true",),
    "camera": CAMERA,
    "camera_vecstd": CAMERA + ("train.vec_standardize=true",),
    # One camera option at a time: which of the three sets the likelihood scale (and the spectrum).
    "exposure": CAMERA[:1],
    "sensor_noise": CAMERA[1:2],
    "light_jitter": CAMERA[2:],
}


def variant_overrides(name: str) -> tuple[str, ...]:
    """The overrides of a named variant, or of ``exposure=G`` (the gain alone at level G)."""
    if name in VARIANTS:
        return VARIANTS[name]
    if name.startswith("exposure="):
        gain = float(name.split("=", 1)[1])  # ValueError -> the caller's one-line message
        return (f"collect.camera_exposure={gain}",)
    raise KeyError(name)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSON file with every variant's probes")
    p.add_argument("--root", default="runs/variants", help="folder of the variants' run folders")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--methods", default="qvae", help="comma-separated train.methods")
    p.add_argument("--preset", default="paper", choices=("paper", "quick"),
                   help="the preset the variants modify (quick: the CPU-sized schedule, lr 1e-3, batch 32)")
    p.add_argument("--seeds", type=int, default=5, help="train.num_seeds (the paper: 25)")
    p.add_argument("--epochs", type=int, default=None, help="train.epochs (default: the preset's, paper 300)")
    p.add_argument("--mlp-steps", type=int, default=1500)
    a = p.parse_args(argv)

    from probe_latents import probe_run, summary_line

    from mqvae_jax.experiment import pipeline, presets

    from mqvae_jax.experiment.config import ConfigError

    # Every variant's config is resolved (and validated) before any training starts, so a bad name
    # or value late in --variants fails in one line instead of after the earlier variants' runs.
    combos = ",".join(f"{m}:{k}" for m in a.methods.split(",") for k in ("masked", "unmasked"))
    plans = []
    for name in a.variants.split(","):
        try:
            overrides = variant_overrides(name)
        except (KeyError, ValueError):
            p.error(f"--variants: unknown {name!r}; known {sorted(VARIANTS)} or exposure=G (a number)")
        sets = [*overrides, f"train.methods={a.methods}", f"train.num_seeds={a.seeds}",
                *([f"train.epochs={a.epochs}"] if a.epochs is not None else []),
                f"evaluate.combos={combos}"]  # (evaluate does not run here; the combos must name trained methods)
        try:
            plans.append((name, sets, presets.config_from_args("stretch-reach", a.preset, sets)))
        except ConfigError as e:
            p.error(f"--variants {name}: {e}")

    results = {}
    for name, sets, cfg in plans:
        root = Path(a.root) / name
        t0 = time.perf_counter()
        pipeline.run_pipeline(cfg, root, stages=["collect", "train-vae", "analyze"], progress=False)
        train_s = time.perf_counter() - t0
        results[name] = {"preset": a.preset, "overrides": sets, "pipeline_s": train_s, "methods": {}}
        for m in cfg.train.methods:
            r = probe_run(root / "train-vae" / m, root / "collect" / "dataset", mlp_steps=a.mlp_steps,
                          score="holdout")
            results[name]["methods"][m] = r
            print(f"[{name}] {summary_line(r)}", flush=True)
        Path(a.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
