"""The report's "minimal realization" part: the simulator's measured minimum, what each method's
latent dims hold (probes of every seed, analyze/probes), and the claim that the q-VAE's active
dims are a minimal realization."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment.schema import task_of
from mqvae_jax.experiment.figures import METHOD_LABEL, plot_factor_corr, plot_seed_spectra
from mqvae_jax.experiment.layout import read_json
from mqvae_jax.experiment.probes import carries_minimum
from mqvae_jax.experiment.report_data import _table
from mqvae_jax.experiment.stats import wilson

R2_MIN = 0.9  # the bar: every factor of the minimum with MLP-probe R^2 >= 0.9


def read_minimal(root) -> dict | None:
    p = Path(root) / "analyze" / "minimal.json"
    return read_json(p) if p.is_file() else None


def realization_claim(analyses: dict, minimal: dict | None, paper: str = "") -> CL.Claim:
    """"The q-VAE's active dims are the task's minimal realization", over its seeds; ``paper`` is
    what the paper says of the task's minimum."""
    probe = (analyses.get("qvae") or {}).get("probe")
    if not probe or not minimal:
        return CL.Claim("q-VAE's active dims are a minimal realization", paper, "–", "–", CL.UNMEASURED,
                        "needs the dataset's true state (recollect) and analyze's probes")
    names, need = probe["names"], minimal["minimal"]
    seeds = probe["seeds"] or [probe["median"]]
    k = sum(carries_minimum(r, names, need, R2_MIN) for r in seeds)
    lo, hi = wilson(k, len(seeds))
    gap = CL.seed_gap({"q-VAE": len(seeds)})
    verdict = CL.UNMEASURED if gap else CL.HOLDS if lo >= 0.8 else CL.FAILS if hi < 0.8 else CL.INCONCLUSIVE
    return CL.Claim("q-VAE's active dims are a minimal realization", paper,
                    f"{k} of {len(seeds)} seeds (minimum {minimal['dimension']}: {', '.join(need)})",
                    f"[{lo:.2f}, {hi:.2f}]", verdict,
                    gap or f"a seed counts when its active dims carry every factor of the measured minimum with "
                           f"MLP-probe R^2 >= {R2_MIN} and number at most the minimum + 1; holds when the Wilson "
                           f"interval of the share (seeds are the units) is above 0.8")


def _r2_row(label, names, rec) -> list:
    return [label, rec["n_active"], *[f"{rec['active']['mlp'][i]:.2f} / {rec['all']['mlp'][i]:.2f}"
                                     for i in range(len(names))]]


def sweep_table(probed: dict, names, minimal: dict | None) -> str:
    """The threshold sweep of each method's median model: dims above each threshold and the
    MLP-probe R^2 of each factor of the measured minimum from them, with the smallest of those.

    The minimum is scored alone because a recorded factor outside it (stretch-reach's
    ``object_dx``, which nothing depends on) is encoded by no method, and a minimum taken
    over every factor would be that one's R^2 at every threshold."""
    need = list(minimal["minimal"]) if minimal else list(names)
    idx = [list(names).index(f) for f in need]
    rows = []
    for m, p in probed.items():
        for s in p["sweep"]:
            r2 = np.asarray(s["r2_mlp"], np.float64)[idx]
            rows.append([METHOD_LABEL.get(m, m), s["threshold"], s["n_active"], *[f"{v:.2f}" for v in r2],
                         f"{np.nanmin(r2):.2f}" if np.isfinite(r2).any() else None])
    which = "the measured minimum" if minimal else "the recorded factors"
    return (f"Threshold sweep (median model): dims above each threshold and the MLP-probe R^2 of each factor of "
            f"{which} from them:\n\n" + _table(["method", "threshold", "active dims", *need, "min R^2"], rows) + "\n")


def _uninformative(minimal: dict) -> str:
    """The targets the elimination left out (``minimal.json`` written before the rule has none)."""
    out = minimal.get("uninformative") or []
    if not out:
        return ""
    full = dict(zip(minimal["targets"], minimal["full"]))
    return (" Left out of the test because even the fit with every factor predicts them no better than "
            f"R^2 {minimal.get('min_full_r2', 0.0):g}: " + ", ".join(f"{t} ({full[t]:.2f})" for t in out) + ".")


def paper_minimal(run) -> str:
    """The paper's own count of the task's minimal realization, or that it gives none."""
    return task_of(run.cfg.task).report.paper.get("minimal_realization") or "none given for this task"


def realization_section(run, fig) -> str:
    minimal = read_minimal(run.root)
    probed = {m: a["probe"] for m, a in run.analyses.items() if a.get("probe")}
    if not probed:
        return ""
    names = next(iter(probed.values()))["names"]
    md = ["## What the latent dims hold\n"]
    if minimal and minimal.get("known"):
        md.append(f"The task's minimal realization, by construction: **{minimal['dimension']} factors** "
                  f"({', '.join(minimal['minimal'])}), every factor drawn independently. The paper's count: "
                  f"{paper_minimal(run)}.\n")
    elif minimal:
        drops = ", ".join(f"{f} {min(v for v in r if v == v):.3f}" for f, r in minimal["drop_one"].items())
        md.append(f"The simulator's measured minimal realization: **{minimal['dimension']} factors** "
                  f"({', '.join(minimal['minimal'])}) of the {len(names)} recorded ({', '.join(names)}): a factor is "
                  f"dropped while every target (next state, reward) keeps its held-out R^2 within "
                  f"{minimal['max_loss']} of the fit with all factors (`core.latent.minimal_factors`). Worst target "
                  f"R^2 with one factor dropped: {drops}.{_uninformative(minimal)} The paper's count: "
                  f"{paper_minimal(run)}.\n")
    rows = []
    for m, p in probed.items():
        rows.append(_r2_row(f"{METHOD_LABEL.get(m, m)} median", names, p["median"]))
        if p["seeds"]:
            med = {k: np.median([[r[k]["mlp"][i] for i in range(len(names))] for r in p["seeds"]], axis=0)
                   for k in ("active", "all")}
            rows.append([f"{METHOD_LABEL.get(m, m)} seeds (median of {len(p['seeds'])})",
                         float(np.median([r["n_active"] for r in p["seeds"]])),
                         *[f"{med['active'][i]:.2f} / {med['all'][i]:.2f}" for i in range(len(names))]])
    md.append("MLP-probe R^2 of each true factor from the active dims / from all dims (scored on "
              f"{next(iter(probed.values()))['score']}):\n\n" + _table(["model", "active dims", *names], rows) + "\n")
    if minimal:
        for m, p in probed.items():
            ok = sum(carries_minimum(r, names, minimal["minimal"], R2_MIN) for r in p["seeds"])
            md.append(f"- {METHOD_LABEL.get(m, m)}: {ok} of {len(p['seeds'])} seeds' active dims carry every factor of "
                      f"the minimum with R^2 >= {R2_MIN} in at most {minimal['dimension'] + 1} dims.\n")
    thr = run.cfg.analyze.threshold
    if (q := fig("spectra", plot_seed_spectra, {m: [r["std_sorted"] for r in p["seeds"]] for m, p in probed.items()}, thr)):
        md.append(f"Every seed's std spectrum (threshold {thr} dashed):\n\n![spectra]({q})\n")
    std = {m: run.analyses[m]["std"] for m in probed}
    if (q := fig("factor_corr", plot_factor_corr, {m: p["corr"] for m, p in probed.items()}, names, std, thr)):
        md.append(f"|corr| of each latent dim of the median model with each true factor:\n\n![corr]({q})\n")
    md.append(sweep_table(probed, names, minimal))
    return "\n".join(md)
