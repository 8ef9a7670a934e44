"""The rows of the report's Claims table, each computed from the run's numbers with the
intervals of :mod:`mqvae_jax.experiment.claims`."""

from __future__ import annotations

import numpy as np

from mqvae_jax.experiment import claims as CL
from mqvae_jax.experiment.evaluation import planner_budget_s
from mqvae_jax.experiment.figures import METHOD_LABEL, combo_label
from mqvae_jax.experiment.report_data import Run
from mqvae_jax.experiment.report_realization import read_minimal, realization_claim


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
        ratio = CL.geometric_ratio(per["qvae"], others[best]) if min(len(per["qvae"]), len(others[best])) >= 2 else None
        out.append(CL.parity_claim(name, paper_note, ratio, f"q-VAE / {METHOD_LABEL[best]} validation MSE",
                                   f"per seed (n = {len(per['qvae'])} / {len(others[best])}), geometric means, Welch on logs"))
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


def _prediction_claim(run: Run) -> CL.Claim:
    """Prediction parity: masked vs unmasked q-VAE world model, one-step reward error, paired."""
    name = "prediction parity: the masked q-VAE world model predicts the reward as well as the unmasked one"
    paper_note = "the minimal world model keeps the prediction (Figs. sim_world, exp_pred, exp_reward)"
    a, b = run.test_eval.get("qvae_masked"), run.test_eval.get("qvae_unmasked")
    if a is None or b is None:
        return CL.unmeasured(name, paper_note, _empty_mask(run) or "needs both q-VAE world models (world.maskings)")
    ea = (np.asarray(a["reward_pred"]) - np.asarray(a["reward_true"])) ** 2
    eb = (np.asarray(b["reward_pred"]) - np.asarray(b["reward_true"])) ** 2
    ratio = CL.bootstrap_ratio(list(ea), list(eb), paired=True)
    return CL.parity_claim(name, paper_note, ratio, "reward MSE w/ / w/o mask",
                           f"paired over {ea.size} test tuples, bootstrap (the dynamics NLL is left out: it sums over "
                           "a different number of state dims)")


def _iters(run: Run, combo: str) -> list[list[int]]:
    return [r.get("iterations") or [r["mean_iterations"]] for r in run.budgeted_episodes(combo)
            if r.get("iterations") or r.get("mean_iterations") is not None]


def _iteration_claim(run: Run, a: str, b: str, bound: float, paper_note: str) -> CL.Claim:
    """Iterations per step of combo ``a`` over combo ``b`` above ``bound``."""
    cfg = run.cfg
    name = f"iterations gained by masking: {combo_label(a)} runs more than {bound:g}x the CEM iterations of {combo_label(b)}"
    mode = (run.ev or {}).get("iterations_mode", "budget")
    ia, ib = _iters(run, a), _iters(run, b)
    if not ia or not ib:
        why = _empty_mask(run) if "qvae_masked" in (a, b) else None
        return CL.unmeasured(name, paper_note, why or f"needs {combo_label(a)} and {combo_label(b)} evaluated")
    if mode == "fixed":
        return CL.unmeasured(name, paper_note, "evaluate.iterations_mode = fixed: the count is set, not measured")
    flat = [n for e in ia + ib for n in e]
    if min(flat) >= cfg.evaluate.max_iterations:
        return CL.unmeasured(name, paper_note, f"every step ran all {cfg.evaluate.max_iterations} iterations: the "
                             f"{planner_budget_s(cfg):.4g} s budget never bound on this machine", "ratio 1 (capped)")
    note = f"episodes resampled, n = {len(ia)} / {len(ib)} episodes" + {
        "replay": " (counts replayed from a budgeted run)", "calibrate": " (the budgeted calibration episodes)"}.get(mode, "")
    return CL.ratio_claim(name, paper_note, CL.bootstrap_ratio(ia, ib), bound, "above", "iterations ratio",
                          "needs >= 2 episodes per policy", note)


def _outcomes(run: Run, combo: str, height: float | None = None) -> tuple[int, int]:
    rs = [r for r in run.episodes.get(combo, []) if height is None or abs(float(r["target_z"]) - height) < 1e-6]
    return sum(bool(r["success"]) for r in rs), len(rs)


def _stretch_control_claims(run: Run, paper) -> list[CL.Claim]:
    q, b = "qvae_masked", "beta_vae_unmasked"
    lq, lb = combo_label(q), combo_label(b)
    if q not in run.episodes or b not in run.episodes:
        return [CL.unmeasured(f"control: {lq} vs {lb}", paper["success"],
                              _empty_mask(run) or "needs both policies evaluated")]
    out = [CL.rate_claim(f"control: {lq} reaches the target in most trials", paper["success"], *_outcomes(run, q), 0.5),
           CL.rate_difference_claim(f"control: {lq} succeeds more often than {lb}", paper["success"],
                                    _outcomes(run, q), _outcomes(run, b), (lq, lb))]
    top = max(run.cfg.evaluate.target_heights)
    out.append(CL.rate_difference_claim(f"control at {top:.2f} m: {lq} succeeds more often than {lb}",
                                        f"at 0.4 m: {paper['success']}", _outcomes(run, q, top), _outcomes(run, b, top),
                                        (lq, lb)))
    steps = {c: [r["steps"] for r in run.episodes[c] if r["success"]] for c in (q, b)}
    ratio = CL.bootstrap_ratio(steps[q], steps[b]) if min(map(len, steps.values())) >= 2 else None
    out.append(CL.ratio_claim(f"speed: {lq} reaches the target in fewer steps than {lb}", "q-VAE ≈20 % sooner",
                              ratio, 1.0, "below", "steps ratio (successful trials)",
                              f"needs >= 2 successful trials per policy (have {len(steps[q])} / {len(steps[b])})",
                              f"n = {len(steps[q])} / {len(steps[b])} successful trials"))
    return out


def _highway_control_claims(run: Run, paper) -> list[CL.Claim]:
    max_steps = run.cfg.evaluate.max_steps
    steps = {c: [float(r["steps"]) for r in rs] for c, rs in run.episodes.items()}
    out = []
    survives = f"control: {combo_label('qvae_masked')} survives most of the {max_steps} steps"
    if "qvae_masked" in steps:
        out.append(CL.mean_claim(survives, paper["success"], steps["qvae_masked"], max_steps / 2, "mean steps", "episodes"))
    elif why := _empty_mask(run):
        out.append(CL.unmeasured(survives, paper["success"], why))
    if "beta_vae_masked" in steps and "beta_vae_unmasked" in steps:
        out.append(CL.difference_claim("control: the mask makes the β-VAE policy worse (fewer steps survived)",
                                       paper["success"], steps["beta_vae_masked"], steps["beta_vae_unmasked"],
                                       "steps w/ − w/o mask", "episodes"))
    return out or [CL.unmeasured("control", paper["success"], "no evaluated policy")]


def claims(run: Run) -> list[CL.Claim]:
    """The Claims table's rows, in the paper's order: sparsity, reconstruction, prediction,
    iterations, control success and speed."""
    from mqvae_jax.experiment.presets import PAPER

    task, paper = run.cfg.task, PAPER[run.cfg.task]
    labels = {m: METHOD_LABEL[m] for m in run.trained}
    ad = paper["active_dims"]
    rows = [CL.sparsity_claim(_active_per_seed(run), run.cfg.train.latent_dim,
                              "; ".join(f"{METHOD_LABEL[m]} {v}" for m, v in ad.items()) + f" (of {paper['latent_dim']})",
                              labels)]
    if task == "stretch-reach":
        rows.append(realization_claim(run.analyses, read_minimal(run.root)))
    rows += _recon_claims(run, "the q-VAE reconstructs at the same level as the others (Fig. sim_recon)")
    rows.append(_prediction_claim(run))
    if task == "stretch-reach":
        rows.append(_iteration_claim(run, "qvae_masked", "beta_vae_unmasked", 2.0, paper["iterations"]))
        rows += _stretch_control_claims(run, paper)
    else:
        rows.append(_iteration_claim(run, "qvae_masked", "qvae_unmasked", 1.0, paper["iterations"]))
        rows += _highway_control_claims(run, paper)
    return rows
