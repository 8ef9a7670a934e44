"""The rows of the report's Claims table, each computed from the run's numbers with the intervals
and the replication rule of :mod:`mqvae_jax.experiment.claims`.

Every closed-loop claim is computed over all the VAE seeds the evaluation ran on
(``evaluate.vae_seeds``), the method's randomness; when there are several, a second row gives the
paper's protocol (the median VAE alone), whose verdict is never more than "not measured at this
scale" (one VAE seed says nothing about the method's randomness)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment.evaluation import planner_budget_s
from mqvae_jax.experiment.figures import METHOD_LABEL, combo_label
from mqvae_jax.experiment.report_data import Run
from mqvae_jax.experiment.report_realization import read_minimal, realization_claim
from mqvae_jax.experiment.stats import Nested

PROTOCOL_GAP = (f"the paper's protocol: the median VAE only; a verdict needs {CL.MIN_VAE_SEEDS} VAE seeds per method "
                "(the rows above)")


def _active_per_seed(run: Run) -> dict:
    return {m: [v["active_dims"] for v in (t.get("final_val") or {}).values() if "active_dims" in v]
            for m, t in run.trained.items()}


def _recon_claims(run: Run, paper_note: str) -> list[CL.Claim]:
    """Reconstruction parity: the q-VAE's validation MSE vs the best other method's, per seed."""
    out = []
    for key, what in (("img_mse", "image"), ("vec_mse", "vector")):
        per = {m: [v[key] for v in (t.get("final_val") or {}).values() if key in v] for m, t in run.trained.items()}
        others = {m: v for m, v in per.items() if m != "qvae" and v}
        name = f"reconstruction parity ({what}): the q-VAE's error at the level of the best other method"
        if not per.get("qvae") or not others:
            out.append(CL.unmeasured(name, paper_note, "needs the q-VAE and another method trained"))
            continue
        best = min(others, key=lambda m: float(np.mean(others[m])))
        out.append(CL.parity_claim(name, paper_note, per["qvae"], others[best],
                                   f"q-VAE / {METHOD_LABEL[best]} validation MSE",
                                   f"per seed (n = {len(per['qvae'])} / {len(others[best])})"))
    return out


def _empty_mask(run: Run) -> str | None:
    """Why the masked q-VAE is missing when train-world skipped it (else None): its mask kept no
    dim, so no masked world model exists, and the claims that need one say so instead of naming a
    missing setting."""
    why = run.skipped_worlds().get("qvae_masked")
    if why is None:
        return None
    an = run.cfg.analyze
    return (f"the median q-VAE keeps no latent dim above the threshold {an.threshold:g} ({an.split} split), "
            f"so there is no masked q-VAE world model (train-world: {why})")


def _unit_reward_mse(run: Run, combo: str) -> dict:
    """``{vae_seed: mean over its world models of the test reward MSE}`` of ``combo``."""
    out = {}
    for u in (run.worlds.get(combo) or {}).get("vae_units") or []:
        vals = [w["test_reward_mse"] for w in u.get("world_seeds") or [] if "test_reward_mse" in w]
        if vals:
            out[u["vae_seed"]] = float(np.mean(vals))
    return out


def _prediction_claim(run: Run) -> CL.Claim:
    """Prediction parity: masked vs unmasked q-VAE world models' one-step test reward error, paired
    by VAE seed (the mean over each VAE seed's world models)."""
    name = "prediction parity: the masked q-VAE world model predicts the reward as well as the unmasked one"
    paper_note = "the minimal world model keeps the prediction (Figs. 11, 14, 15)"
    a, b = _unit_reward_mse(run, "qvae_masked"), _unit_reward_mse(run, "qvae_unmasked")
    both = sorted(set(a) & set(b))
    if len(both) >= 2:
        return CL.parity_claim(name, paper_note, [a[s] for s in both], [b[s] for s in both], "reward MSE w/ / w/o mask",
                               f"paired by VAE seed (n = {len(both)}), each the mean over its world models "
                               "(the dynamics NLL is left out: it sums over a different number of state dims)",
                               paired=True)
    ta, tb = run.test_eval.get("qvae_masked"), run.test_eval.get("qvae_unmasked")
    if ta is None or tb is None:
        return CL.unmeasured(name, paper_note, _empty_mask(run) or "needs both q-VAE world models (world.maskings)")
    ea = float(np.mean((np.asarray(ta["reward_pred"]) - np.asarray(ta["reward_true"])) ** 2))
    eb = float(np.mean((np.asarray(tb["reward_pred"]) - np.asarray(tb["reward_true"])) ** 2))
    return CL.unmeasured(name, paper_note, CL.seed_gap({"q-VAE": 1}) or "", f"reward MSE w/ / w/o mask ratio "
                         f"{ea / eb:.3g} (the median VAE's first world models)")


def _rows(run: Run, combos, build: Callable[..., CL.Claim]) -> list[CL.Claim]:
    """``build(gap, episodes)`` over every VAE seed, and, when the run has several, again for the
    median VAE alone (the paper's protocol) with its verdict held at not measured."""
    rows = [build(None, lambda c: run.episodes.get(c, []))]
    if any(len(run.vae_seeds(c)) > 1 for c in combos):
        r = build(PROTOCOL_GAP, run.median_episodes)
        r.claim += " — paper's protocol (median VAE)"
        rows.append(r)
    return rows


def _nested(records, value) -> Nested:
    return Nested.from_records(records, value)


def _iteration_claim(run: Run, a: str, b: str, bound: float, paper_note: str) -> list[CL.Claim]:
    """Iterations per step of combo ``a`` over combo ``b`` above ``bound``."""
    cfg = run.cfg
    name = f"iterations gained by masking: {combo_label(a)} runs more than {bound:g}x the CEM iterations of {combo_label(b)}"
    mode = (run.ev or {}).get("iterations_mode", "budget")
    if not run.episodes.get(a) or not run.episodes.get(b):
        why = _empty_mask(run) if "qvae_masked" in (a, b) else None
        return [CL.unmeasured(name, paper_note, why or f"needs {combo_label(a)} and {combo_label(b)} evaluated")]
    if mode == "fixed":
        return [CL.unmeasured(name, paper_note, "evaluate.iterations_mode = fixed: the count is set, not measured")]
    budgeted = {c: run.budgeted_episodes(c) for c in (a, b)}
    flat = [n for c in (a, b) for r in budgeted[c] for n in (r.get("iterations") or [r.get("mean_iterations") or 0])]
    if flat and min(flat) >= cfg.evaluate.max_iterations:
        return [CL.unmeasured(name, paper_note, f"every step ran all {cfg.evaluate.max_iterations} iterations: the "
                              f"{planner_budget_s(cfg):.4g} s budget never bound on this machine", "ratio 1 (capped)")]
    note = {"replay": " (counts replayed from a budgeted run)", "calibrate": " (the budgeted calibration episodes)"}.get(mode, "")
    budget_ok = {id(r) for c in (a, b) for r in budgeted[c]}

    def build(gap, episodes):
        x = {c: _nested([r for r in episodes(c) if id(r) in budget_ok], lambda r: r.get("mean_iterations"))
             for c in (a, b)}
        c = CL.ratio_claim(name, paper_note, x[a], x[b], (combo_label(a), combo_label(b)), bound, "above",
                           "iterations ratio", run.cfg.report.interval, gap)
        c.why += note
        return c

    return _rows(run, (a, b), build)


def _success(r) -> float:
    return float(bool(r["success"]))


def _value(claim, top: float | None, key: str | None):
    """The per-episode outcome a :class:`envs.task.ControlClaim` reads (None leaves the episode out)."""
    keep = (lambda r: abs(float(r[key]) - top) < 1e-6) if claim.top_group else (lambda r: True)
    if claim.value == "success":
        return lambda r: _success(r) if keep(r) else None
    if claim.value == "steps":
        return lambda r: float(r["steps"]) if keep(r) else None
    if claim.value == "success_steps":
        return lambda r: float(r["steps"]) if keep(r) and r["success"] else None
    raise ValueError(f"value: unknown claim value {claim.value!r}")


def _control_claim(run: Run, claim) -> list[CL.Claim]:
    """One of the task's paper control claims, over every VAE seed (and the paper's protocol)."""
    method = run.cfg.report.interval
    combos = [c.replace(":", "_") for c in claim.combos]
    labels = [combo_label(c) for c in combos]
    key, groups = run.groups()
    top = max(groups) if groups else None
    name = claim.name.format(a=labels[0], b=labels[-1], top=f"{top:.2f}" if top is not None else "",
                             max_steps=run.cfg.evaluate.max_steps)
    missing = [c for c in combos if c not in run.episodes]
    if missing:
        why = _empty_mask(run) if "qvae_masked" in missing else None
        return [CL.unmeasured(name, claim.paper, why or f"needs {' and '.join(map(combo_label, missing))} evaluated")]
    value = _value(claim, top, key)
    bound = claim.bound if claim.bound is not None else run.cfg.evaluate.max_steps / 2

    def build(gap, episodes):
        x = [_nested(episodes(c), value) for c in combos]
        if claim.kind == "rate_above":
            return CL.rate_claim(name, claim.paper, x[0], bound, labels[0], method, gap)
        if claim.kind == "rate_difference":
            return CL.rate_difference_claim(name, claim.paper, x[0], x[1], tuple(labels), method, gap)
        if claim.kind == "mean_above":
            return CL.mean_claim(name, claim.paper, x[0], bound, claim.what or claim.value, labels[0], method, gap)
        if claim.kind == "difference_below":
            return CL.difference_claim(name, claim.paper, x[0], x[1], tuple(labels), claim.what or claim.value, method, gap)
        if claim.kind == "ratio_below":
            return CL.ratio_claim(name, claim.paper, x[0], x[1], tuple(labels), bound, "below", claim.what or claim.value,
                                  method, gap)
        raise ValueError(f"kind: unknown control claim kind {claim.kind!r}")

    return _rows(run, combos, build)


def claims(run: Run) -> list[CL.Claim]:
    """The Claims table's rows, in the paper's order: sparsity, (the minimal realization where the
    paper states one), reconstruction, prediction, iterations, then the task's control claims."""
    spec = run.task.report
    paper = dict(spec.paper)
    labels = {m: METHOD_LABEL[m] for m in run.trained}
    ad = paper.get("active_dims") or {}
    rows = [CL.sparsity_claim(_active_per_seed(run), run.cfg.train.latent_dim,
                              "; ".join(f"{METHOD_LABEL[m]} {v}" for m, v in ad.items()) + f" (of {paper['latent_dim']})",
                              labels)]
    if paper.get("minimal_realization"):
        rows.append(realization_claim(run.analyses, read_minimal(run.root), paper.get("realization_claim", "")))
    rows += _recon_claims(run, "the q-VAE reconstructs at the same level as the others (Fig. 7)")
    if run.task.control:
        rows.append(_prediction_claim(run))
    if spec.iterations is not None:
        a, b, bound = spec.iterations
        rows += _iteration_claim(run, a.replace(":", "_"), b.replace(":", "_"), bound, paper["iterations"])
    for claim in spec.claims:
        rows += _control_claim(run, claim)
    return rows
