"""The likelihood x temperature plane: which decoder likelihood and which Tsallis temperature give
a sparse latent space that is a minimal realization, seed by seed.

    python scripts/likelihood_plane.py TASK --out OUT [--preset quick] [--seeds N] [--epochs E]
        [--settings a,b,...] [--set KEY=VALUE ...] [--list-settings] [--no-progress]

The grid (:func:`grid`): the image likelihood ``continuous_bernoulli`` / ``gaussian`` /
``gaussian_learned`` times, for the q-VAE, three temperatures: ``paper`` (the preset's q and
q_c), ``auto`` (``methods.qvae.temperature=auto``, the rule of mqvae_jax/core/temperature.py)
and ``lower`` (every 1 - q and 1 - q_c of the preset divided by 10: beta / (1 - q) = zeta_c /
(1 - q_c) is multiplied through by 10, so Eq. (27)'s equality is kept); and the beta-VAE
with each likelihood. A setting trains its one method (``train.methods``, ``evaluate.combos``
to match) in its own run folder ``OUT/<setting>/`` through the pipeline's Python API (stages
collect, train-vae, analyze). The dataset is collected once in ``OUT/data`` and its ``collect/``
folder linked into every setting's, so every setting trains on the same data; the pipeline's
stage records make the runner resumable (a finished setting is skipped, an interrupted one
resumes from its checkpoints). ``--set`` overrides apply to every setting before its own.

Per seed, from analyze's probe records (every VAE seed is probed): the active dims (encoder-mean
std above ``analyze.threshold`` on ``analyze.split``) and each factor's MLP-probe R^2 from them;
and the MIG (mqvae_jax/core/disentangle.py) of the seed's encoder means on the analysed split,
against the criterion's factors. Written: ``OUT/plane.json`` (every seed's numbers per setting),
``OUT/plane.md`` (a row per setting and a table per setting, with the share of seeds that are a
minimal realization and its Wilson interval) and ``OUT/plane.png`` (active dims against the
worst factor's R^2, one point per seed).

The criterion, fixed before any run: a seed is a minimal realization when it has at most (F + 1)
active dims and every factor of F has MLP-probe R^2 >= 0.9 from its active dims, F being the
simulator's measured minimum for a task with a closed loop (stretch-reach: ``minimal`` of
mqvae_jax.core.latent.minimal_factors on the collected data, the analyze stage's own fit,
computed once into ``OUT/data/minimal.json``) and every factor of a task without one (shapes).
A diverged seed is not one.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import types
from pathlib import Path

import numpy as np

from mqvae_jax.core.data import load_dataset, state_names
from mqvae_jax.core.disentangle import mig
from mqvae_jax.experiment import probes
from mqvae_jax.experiment.config import apply_overrides, validate
from mqvae_jax.experiment.layout import dataset_dir, read_json, read_stage, write_json
from mqvae_jax.experiment.pipeline import run_pipeline, stage_status
from mqvae_jax.experiment.presets import make_config
from mqvae_jax.experiment.schema import task_of
from mqvae_jax.experiment.stats import wilson
from mqvae_jax.vae.io import encode_dataset, load_vae

LIKELIHOODS = ("continuous_bernoulli", "gaussian", "gaussian_learned")
TEMPERATURES = ("paper", "auto", "lower")
R2_MIN = 0.9  # every factor of the criterion's set at MLP-probe R^2 >= 0.9 ...
EXTRA_DIMS = 1  # ... in at most its size + 1 active dims
CRITERION = (f"a seed is a minimal realization when it has at most F + {EXTRA_DIMS} active dims and every factor of "
             f"F has MLP-probe R^2 >= {R2_MIN} from its active dims (F: the simulator's measured minimum for a task "
             "with a closed loop, every factor of a task without one); a diverged seed is not one")
STAGES = ("collect", "train-vae", "analyze")
SEEDS_FILE = "plane_seeds.json"  # a setting's per-seed MIG, keyed by the analyze record it was computed from


def _num(v: float) -> str:
    return f"{v:.12g}"


def lower_temperature(q: float, q_c) -> tuple[float, tuple[float, ...]]:
    """Every ``1 - q`` and ``1 - q_c`` divided by 10."""
    return 1.0 - (1.0 - q) / 10.0, tuple(1.0 - (1.0 - v) / 10.0 for v in q_c)


def grid(base) -> dict[str, list[str]]:
    """``{setting: its overrides}`` of the plane, from the base config's q-VAE settings."""
    q = base.methods.qvae
    out = {}
    for lik in LIKELIHOODS:
        for tau in TEMPERATURES:
            o = ["train.methods=qvae", "evaluate.combos=qvae:masked", f"methods.qvae.image_likelihood={lik}"]
            if tau == "auto":
                o.append("methods.qvae.temperature=auto")
            elif tau == "lower":
                lq, lqc = lower_temperature(q.q, q.q_c)
                o += [f"methods.qvae.q={_num(lq)}", "methods.qvae.q_c=" + ",".join(_num(v) for v in lqc)]
            out[f"qvae-{lik}-{tau}"] = o
    for lik in LIKELIHOODS:
        out[f"beta_vae-{lik}"] = ["train.methods=beta_vae", "evaluate.combos=beta_vae:masked",
                                  f"methods.beta_vae.image_likelihood={lik}"]
    return out


def base_config(task: str, preset: str, seeds: int | None, epochs: int | None, overrides=()):
    """The preset with the runner's and the user's overrides (every setting starts from it)."""
    extra = [f"train.num_seeds={seeds}"] * (seeds is not None) + [f"train.epochs={epochs}"] * (epochs is not None)
    return validate(apply_overrides(make_config(task, preset), [*extra, *overrides]))


def _link_tree(src: Path, dst: Path) -> None:
    """``dst`` as a copy of ``src`` made of hard links where the file system allows (the stages
    never write a file in place, so a link is as safe as a copy and costs no space)."""
    def link(s, d):
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=link)


def share_collect(data_root: Path, folder: Path) -> None:
    """Give ``folder`` the collected dataset of ``data_root`` (replacing a different one)."""
    src, dst = data_root / "collect", folder / "collect"
    have = read_stage(folder, "collect")
    if have is not None and have.get("fingerprint") == read_stage(data_root, "collect")["fingerprint"]:
        return
    if dst.exists():
        shutil.rmtree(dst)
    folder.mkdir(parents=True, exist_ok=True)
    _link_tree(src, dst)


def _log(progress: bool, msg: str) -> None:
    if progress:
        print(f"[plane] {msg}", file=sys.stderr, flush=True)


def criterion_factors(task, base, data_root: Path, progress: bool) -> tuple[list[str], str]:
    """``(factors, where they come from)`` of the criterion (see the module docstring); the
    minimum is measured once, by the analyze stage's own function (it reads ``cfg.analyze`` and
    logs) on the shared dataset."""
    if not task.control:
        return list(task.factors), "every factor (a task without a closed loop)"
    if base.analyze.minimal_steps == 0:
        return list(task.factors), "every factor (analyze.minimal_steps = 0: the minimum was not measured)"
    path = data_root / "minimal.json"
    if not path.is_file():
        splits, meta = load_dataset(dataset_dir(data_root))
        ctx = types.SimpleNamespace(cfg=base, log=lambda m: _log(progress, m))
        write_json(path, probes.minimal_realization(ctx, splits, state_names(meta)))
    return list(read_json(path)["minimal"]), f"the simulator's measured minimum ({path})"


def seed_record(probe_rec, names, factors, mig_rec=None, r2_min: float = R2_MIN) -> dict:
    """One seed's plane numbers from its analyze probe record (``n_active``, ``active.mlp``) and
    its MIG record (:func:`mqvae_jax.core.disentangle.mig`, or None)."""
    r2 = dict(zip(names, probe_rec["active"]["mlp"]))
    need = {f: r2[f] for f in factors}
    worst = min(need, key=lambda f: -math.inf if not np.isfinite(need[f]) else need[f])
    return {"seed": int(probe_rec["seed"]), "diverged": False, "n_active": int(probe_rec["n_active"]),
            "r2_mlp_active": r2, "worst_factor": worst, "worst_r2": need[worst],
            "mig": None if mig_rec is None else mig_rec["mig"],
            "mig_gaps": None if mig_rec is None else dict(zip(factors, mig_rec["gaps"])),
            "minimal": probes.carries_minimum(probe_rec, names, factors, r2_min)}


def summarize(records) -> dict:
    """A setting's share of minimal-realization seeds (diverged seeds count as not minimal) with
    its Wilson interval, and the medians of the seeds' numbers."""
    n, k = len(records), sum(bool(r["minimal"]) for r in records)
    live = [r for r in records if not r["diverged"]]

    def median(key):
        vals = [r[key] for r in live if r.get(key) is not None and np.isfinite(r[key])]
        return float(np.median(vals)) if vals else None

    lo, hi = wilson(k, n) if n else (None, None)
    return {"n": n, "k": k, "share": k / n if n else None, "wilson": [lo, hi], "diverged": n - len(live),
            "median_active": median("n_active"), "median_worst_r2": median("worst_r2"), "median_mig": median("mig")}


def _seed_migs(folder: Path, cfg, split: dict, factors, names) -> dict:
    """``{seed: mig record}`` of every probed seed of the setting's method, cached in
    :data:`SEEDS_FILE` under the analyze record's fingerprint."""
    method = cfg.train.methods[0]
    fp = read_stage(folder, "analyze")["fingerprint"]
    cache = folder / SEEDS_FILE
    if cache.is_file() and (old := read_json(cache)).get("analyze_fingerprint") == fp:
        return {int(s): v for s, v in old["mig"].items()}
    probe = read_json(folder / "analyze" / method / "analysis.json")["probe"]
    cols = [names.index(f) for f in factors]
    out = {}
    for rec in probe["seeds"]:
        model, params = load_vae(folder / "train-vae" / method, seed=rec["seed"])
        z, _ = encode_dataset(model, params, split["img"], split["vec"], batch_size=cfg.analyze.batch_size)
        out[int(rec["seed"])] = mig(np.asarray(z), split["state"][:, cols])
    write_json(cache, {"analyze_fingerprint": fp, "mig": {str(s): v for s, v in out.items()}})
    return out


def setting_records(folder: Path, cfg, split: dict, factors, names) -> list[dict]:
    """Every trained seed of a finished setting: its :func:`seed_record`, or a diverged one."""
    method = cfg.train.methods[0]
    probe = read_json(folder / "analyze" / method / "analysis.json")["probe"]
    migs = _seed_migs(folder, cfg, split, factors, names)
    recs = [seed_record(r, names, factors, migs.get(int(r["seed"]))) for r in probe["seeds"]]
    summary = read_json(folder / "train-vae" / method / "summary.json")
    for d in summary.get("diverged", []):
        recs.append({"seed": int(d["seed"]), "diverged": True, "n_active": None, "worst_r2": None, "mig": None,
                     "minimal": False})
    return sorted(recs, key=lambda r: r["seed"])


def _clean(obj):
    """NaN / inf as None: plane.json stays strict JSON."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _f(v, nd=2) -> str:
    return "–" if v is None else f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def plane_markdown(plane: dict) -> str:
    """``plane.md``: the criterion, one row per setting, then each setting's seeds."""
    f = plane["factors"]
    md = [f"# Likelihood x temperature plane: {plane['task']}, preset `{plane['preset']}`\n",
          (f"Criterion (fixed before any run): {CRITERION}. Here F = {len(f)} ({', '.join(f)}; "
           f"{plane['factors_from']}): at most {len(f) + EXTRA_DIMS} active dims (std > {plane['threshold']}). "
           f"MIG: mutual information gap of the seed's encoder means on the {plane['split']} split against F "
           "(mqvae_jax/core/disentangle.py). Share: seeds that are a minimal realization, Wilson 95 % interval "
           "(seeds are the units).\n"),
          ("| setting | seeds | diverged | active dims (median) | worst R^2 (median) | MIG (median) | minimal | "
           "share [95 %] |"), "|---|---|---|---|---|---|---|---|"]
    for name, s in plane["settings"].items():
        m = s["summary"]
        lo, hi = m["wilson"]
        if s.get("failed"):
            md.append(f"| {name} | failed: {s['failed'][:200]} | | | | | | |")
            continue
        md.append(f"| {name} | {m['n']} | {m['diverged']} | {_f(m['median_active'], 1)} | "
                  f"{_f(m['median_worst_r2'])} | {_f(m['median_mig'])} | {m['k']}/{m['n']} | "
                  f"{_f(m['share'])} [{_f(lo)}, {_f(hi)}] |")
    for name, s in plane["settings"].items():
        if s.get("failed"):
            md += [f"\n## {name}\n", f"Failed: {s['failed']}\n"]
            continue
        md += [f"\n## {name}\n", "Overrides: " + ", ".join(f"`{o}`" for o in s["overrides"]) + "\n",
               "| seed | active dims | worst factor | worst R^2 | MIG | minimal |", "|---|---|---|---|---|---|"]
        for r in s["seeds"]:
            md.append(f"| {r['seed']} | {_f(r['n_active'])} | {r.get('worst_factor', 'diverged')} | "
                      f"{_f(r['worst_r2'])} | {_f(r['mig'])} | {'yes' if r['minimal'] else 'no'} |")
    return "\n".join(md) + "\n"


def plot_plane(plane: dict, path: Path) -> Path:
    """Active dims (x) against the worst factor's R^2 (y), one point per seed, coloured by
    setting (q-VAE circles, beta-VAE triangles), the minimal realization's corner shaded."""
    import matplotlib  # only the figure needs it; kept out of the runner's import time

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_f = len(plane["factors"])
    fig, ax = plt.subplots(figsize=(8, 5.5))
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, 20))
    xmax = 1
    for i, (name, s) in enumerate(plane["settings"].items()):
        pts = [(r["n_active"], r["worst_r2"]) for r in s["seeds"] if not r["diverged"] and r["worst_r2"] is not None]
        if not pts:
            continue
        x, y = np.array(pts, float).T
        xmax = max(xmax, x.max())
        jitter = (np.arange(len(x)) % 5 - 2) * 0.06  # seeds with one count side by side
        ax.scatter(x + jitter, np.clip(y, -0.2, 1.0), color=colours[i % 20], label=name, s=30, alpha=0.85,
                   marker="o" if name.startswith("qvae") else "^")
    ax.fill_between([-0.5, n_f + EXTRA_DIMS + 0.5], R2_MIN, 1.02, color="green", alpha=0.12,
                    label=f"minimal realization (≤ {n_f + EXTRA_DIMS} dims, R² ≥ {R2_MIN})")
    ax.set_xlim(-0.5, xmax + 1)
    ax.set_ylim(-0.22, 1.02)
    ax.set_xlabel(f"active dims (std > {plane['threshold']})")
    ax.set_ylabel(f"worst factor's MLP-probe R² (of {n_f}; below -0.2 drawn at -0.2)")
    ax.set_title(f"{plane['task']} ({plane['preset']}): likelihood × temperature, one point per seed")
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_plane(task: str, out, preset: str = "quick", seeds: int | None = None, epochs: int | None = None,
              settings=None, overrides=(), progress: bool = True) -> dict:
    """Run (or resume) every chosen setting, then aggregate it with every other setting of the
    grid already finished in ``out`` under the same base settings (so the grid may be run in
    parts); returns the plane record (with ``ran``: per chosen setting, the stages that ran
    rather than being skipped)."""
    out = Path(out)
    base = base_config(task, preset, seeds, epochs, overrides)
    plan = grid(base)
    chosen = list(plan) if not settings else list(settings)
    unknown = [s for s in chosen if s not in plan]
    if unknown:
        raise SystemExit(f"--settings: unknown {unknown}; the plane's settings are {list(plan)}")
    data_root = out / "data"
    run_pipeline(base, data_root, stages=["collect"], progress=progress, overrides=list(overrides))
    t = task_of(task)
    factors, source = criterion_factors(t, base, data_root, progress)
    split = load_dataset(dataset_dir(data_root), splits=(base.analyze.split,))[0][base.analyze.split]
    names = list(t.factors)
    plane = {"task": task, "preset": preset, "criterion": CRITERION, "r2_min": R2_MIN, "factors": factors,
             "factors_from": source, "max_active": len(factors) + EXTRA_DIMS, "threshold": base.analyze.threshold,
             "split": base.analyze.split, "overrides": list(overrides), "settings": {}, "ran": {}}
    for name, own_grid in plan.items():
        own = [*own_grid] + (["analyze.minimal_steps=0"] if t.control else [])  # measured once, above
        cfg = validate(apply_overrides(base, own))
        folder = out / name
        if name in chosen:
            share_collect(data_root, folder)
            _log(progress, f"{name}: {' '.join(own)}")
            try:
                res = run_pipeline(cfg, folder, stages=list(STAGES), progress=progress, overrides=[*overrides, *own])
            except Exception as e:  # noqa: BLE001  (a setting that cannot train is a point of the plane too)
                why = f"{type(e).__name__}: {e}"
                _log(progress, f"{name} failed: {why}")
                plane["settings"][name] = {"overrides": own, "failed": why, "seeds": [], "summary": summarize([])}
                continue
            plane["ran"][name] = [s for s, r in res.items() if not r.skipped]
        elif not all(stage_status(folder, cfg, s)[0] == "done" for s in STAGES):
            continue  # not chosen and not finished under these settings: not in the plane
        recs = setting_records(folder, cfg, split, factors, names)
        plane["settings"][name] = {"overrides": own, "seeds": recs, "summary": summarize(recs)}
    plane = _clean(plane)
    write_json(out / "plane.json", plane)
    (out / "plane.md").write_text(plane_markdown(plane))
    plot_plane(plane, out / "plane.png")
    return plane


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="likelihood_plane.py", description=__doc__.split("\n\n")[0])
    p.add_argument("task", help="a registered task (shapes, stretch-reach)")
    p.add_argument("--out", required=True, help="the plane's folder: OUT/data, OUT/<setting>/, OUT/plane.*")
    p.add_argument("--preset", default="quick", help="run preset of every setting (default quick)")
    p.add_argument("--seeds", type=int, default=None, help="train.num_seeds of every setting")
    p.add_argument("--epochs", type=int, default=None, help="train.epochs of every setting")
    p.add_argument("--settings", default=None, help="comma list of settings to run (default: the whole grid)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="an override applied to every setting before its own (repeatable)")
    p.add_argument("--list-settings", action="store_true", help="print the grid's settings and overrides, and exit")
    p.add_argument("--no-progress", action="store_true", help="no stage messages")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.list_settings:
        for name, o in grid(base_config(args.task, args.preset, args.seeds, args.epochs, args.overrides)).items():
            print(f"{name}: {' '.join(o)}")
        return 0
    chosen = [s.strip() for s in args.settings.split(",") if s.strip()] if args.settings else None
    plane = run_plane(args.task, args.out, args.preset, args.seeds, args.epochs, chosen, args.overrides,
                      progress=not args.no_progress)
    print(plane_markdown(plane).split("\n## ")[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
