"""The paper's claims checked against one run: the paper's statement, this run's number, a 95 %
interval and a verdict computed from them.

Verdicts: ``holds`` (the interval lies on the claim's side of its bound), ``does not hold``
(it lies on the other side), ``inconclusive`` (the run has the units a verdict needs, but the
interval straddles the bound), ``not measured at this scale`` (the run lacks what the claim
needs: too few units, or a quantity it did not measure).

**The unit of replication is the VAE seed.** Every claim is about the method, and the method's
randomness acts first on the VAE (its seed), then on the world models trained on one VAE's
latents, then on the trials. A claim gets ``holds`` / ``does not hold`` only with at least
:data:`MIN_VAE_SEEDS` VAE seeds per method and, for the closed loop, at least
:data:`MIN_WORLD_MODELS` world models per VAE seed; otherwise it is ``not measured at this scale``
and says what is missing ("1 VAE seed per method; needs 3"). The intervals resample or summarise
at that structure (:mod:`mqvae_jax.experiment.stats`); flat procedures come from scipy.

Where the paper gives no number the bound is ours and the row says so: "the same level" of
reconstruction or prediction is read as "within a factor :data:`PARITY_FACTOR`".
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from mqvae_jax.experiment import stats as ST
from mqvae_jax.experiment.stats import Nested

#: "The same level" (of reconstruction / prediction error; the paper gives no number): at most this
#: factor worse than the method compared with. Our reading, fixed before any run was looked at.
PARITY_FACTOR = 2.0
#: A verdict needs this many VAE seeds per method (the top level of the design) ...
MIN_VAE_SEEDS = 3
#: ... and, in the closed loop, this many world models per VAE seed.
MIN_WORLD_MODELS = 2

HOLDS, FAILS, INCONCLUSIVE, UNMEASURED = "holds", "does not hold", "inconclusive", "not measured at this scale"
VERDICTS = (HOLDS, FAILS, INCONCLUSIVE, UNMEASURED)


@dataclasses.dataclass
class Claim:
    """One row of the report's Claims table."""

    claim: str
    paper: str
    ours: str
    interval: str
    verdict: str
    why: str = ""


def above(lo: float, hi: float, bound: float) -> str:
    """The verdict for a claim "value > bound" with the interval ``[lo, hi]``."""
    return HOLDS if lo > bound else FAILS if hi <= bound else INCONCLUSIVE


def below(lo: float, hi: float, bound: float) -> str:
    """The verdict for a claim "value < bound" with the interval ``[lo, hi]``."""
    return HOLDS if hi < bound else FAILS if lo >= bound else INCONCLUSIVE


def _f(v, nd=3) -> str:
    return f"{v:.{nd}g}"


def _ci(lo, hi, nd=3) -> str:
    return f"[{_f(lo, nd)}, {_f(hi, nd)}]"


def unmeasured(claim: str, paper: str, why: str, ours: str = "–", interval: str = "–") -> Claim:
    return Claim(claim, paper, ours, interval, UNMEASURED, why)


# --------------------------------------------------------------------------- the replication rule


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def seed_gap(counts: Mapping[str, int]) -> str | None:
    """Why seeds per method ``{label: VAE seeds}`` are too few for a verdict, or None."""
    short = {label: n for label, n in counts.items() if n < MIN_VAE_SEEDS}
    if not short:
        return None
    if len(set(counts.values())) == 1:
        return f"{_plural(next(iter(counts.values())), 'VAE seed')} per method; needs {MIN_VAE_SEEDS}"
    return "; ".join(f"{label}: {_plural(n, 'VAE seed')}" for label, n in short.items()) + f"; needs {MIN_VAE_SEEDS}"


def replication_gap(policies: Mapping[str, Nested]) -> str | None:
    """Why a closed-loop claim over ``{label: outcomes}`` is not measured at this scale (too few
    VAE seeds per method, or a VAE seed with too few world models), or None."""
    gap = seed_gap({label: x.vae_seeds for label, x in policies.items()})
    if gap:
        return gap
    for label, x in policies.items():
        thin = sorted(s for s, n in x.world_counts().items() if n < MIN_WORLD_MODELS)
        if thin:
            n = x.world_counts()[thin[0]]
            return (f"{label}: VAE seed{'s' if len(thin) > 1 else ''} {', '.join(map(str, thin))} "
                    f"{'have' if len(thin) > 1 else 'has'} {_plural(n, 'world model')}; needs {MIN_WORLD_MODELS}")
    return None


def _design(x: Nested) -> str:
    counts = sorted(set(x.world_counts().values()))
    worlds = "/".join(map(str, counts))
    return f"{_plural(x.vae_seeds, 'VAE seed')} x {worlds} world model{'s' if counts != [1] else ''}, {x.trials()} trials"


def _how(method: str, what: str) -> str:
    if method == "hierarchical_bootstrap":
        return f"hierarchical bootstrap 95 % interval (VAE seeds, then world models, then trials resampled){what}"
    return f"95 % t interval over the VAE seeds' means{what}"


def _clip(iv, lo: float, hi: float):
    """``(point, lo, hi)`` with the bounds clipped to the values the quantity can take (a t
    interval of a rate can reach past 0 or 1 with few units)."""
    return iv if iv is None else (iv[0], max(lo, iv[1]), min(hi, iv[2]))


def _verdict(gap: str | None, lo: float, hi: float, bound: float, direction: str) -> str:
    if gap:
        return UNMEASURED
    return above(lo, hi, bound) if direction == "above" else below(lo, hi, bound)


#: Why a closed-loop claim has no interval: too few units for one.
NEEDS_UNITS = "needs >= 2 VAE seeds or world models for an interval"
NEEDS_UNITS_PER_POLICY = "needs >= 2 VAE seeds or world models per policy for an interval"


def _interval_claim(name: str, paper: str, ours: str, iv, no_interval: str, gap: str | None, bound: float,
                    direction: str, method: str, rule: str, nd: int = 3) -> Claim:
    """The verdict of interval ``iv`` = ``(point, lo, hi)`` against ``bound``: ``not measured``
    without one (``no_interval`` says why) or with a replication ``gap``; ``rule`` ends the "how"."""
    if iv is None:
        return unmeasured(name, paper, no_interval, ours)
    _, lo, hi = iv
    return Claim(name, paper, ours, _ci(lo, hi, nd), _verdict(gap, lo, hi, bound, direction),
                 gap or _how(method, rule))


# --------------------------------------------------------------------------- closed-loop claims


def rate_claim(name: str, paper: str, x: Nested, bound: float, label: str, method: str = "cluster_t",
               gap: str | None = None) -> Claim:
    """A success rate above ``bound``; ``gap`` (e.g. the paper's protocol) forces ``not measured``."""
    if x.trials() < 1:
        return unmeasured(name, paper, "no trials")
    iv = _clip(ST.interval(x, method), 0.0, 1.0)
    k, n = int(x.pooled().sum()), x.trials()
    ours = f"{k}/{n} = {k / n:.2f} ({_design(x)})"
    return _interval_claim(name, paper, ours, iv, gap or NEEDS_UNITS, gap or replication_gap({label: x}), bound,
                           "above", method, f"; holds when it lies above {bound:g}", nd=2)


def rate_difference_claim(name: str, paper: str, a: Nested, b: Nested, labels: tuple[str, str],
                          method: str = "cluster_t", gap: str | None = None) -> Claim:
    """Policy a succeeds more often than policy b (difference of rates over VAE seeds)."""
    if a.trials() < 1 or b.trials() < 1:
        return unmeasured(name, paper, "no trials for one of the policies")
    ka, na, kb, nb = int(a.pooled().sum()), a.trials(), int(b.pooled().sum()), b.trials()
    ours = f"{labels[0]} {ka}/{na}, {labels[1]} {kb}/{nb} (difference {a.mean() - b.mean():+.2f})"
    iv = _clip(ST.difference(a, b, method), -1.0, 1.0)
    gap = gap or replication_gap(dict(zip(labels, (a, b))))
    return _interval_claim(name, paper, ours, iv, gap or NEEDS_UNITS_PER_POLICY, gap, 0.0, "above", method,
                           " of the difference; holds when it lies above 0", nd=2)


def ratio_claim(name: str, paper: str, a: Nested, b: Nested, labels: tuple[str, str], bound: float, direction: str,
                what: str, method: str = "cluster_t", gap: str | None = None) -> Claim:
    """mean(a) / mean(b) above (``direction="above"``) or below ``bound``."""
    if a.trials() < 1 or b.trials() < 1:
        return unmeasured(name, paper, "no values for one of the policies")
    point = a.pooled().mean() / b.pooled().mean() if b.pooled().mean() else float("nan")
    ours = f"{what} {_f(point)} ({labels[0]}: {_design(a)}; {labels[1]}: {_design(b)})"
    iv = ST.ratio(a, b, method)
    gap = gap or replication_gap(dict(zip(labels, (a, b))))
    return _interval_claim(name, paper, ours, iv, gap or NEEDS_UNITS_PER_POLICY, gap, bound, direction, method,
                           f" of the ratio; holds when it lies {direction} {bound:g}")


def mean_claim(name: str, paper: str, x: Nested, bound: float, what: str, label: str, method: str = "cluster_t",
               gap: str | None = None) -> Claim:
    """A mean above ``bound``."""
    if x.trials() < 1:
        return unmeasured(name, paper, "no episodes")
    iv = ST.interval(x, method)
    ours = f"{what} {_f(x.mean())} ({_design(x)})"
    return _interval_claim(name, paper, ours, iv, gap or NEEDS_UNITS, gap or replication_gap({label: x}), bound,
                           "above", method, f"; holds when it lies above {bound:g}")


def difference_claim(name: str, paper: str, a: Nested, b: Nested, labels: tuple[str, str], what: str,
                     method: str = "cluster_t", gap: str | None = None) -> Claim:
    """mean(a) < mean(b)."""
    if a.trials() < 1 or b.trials() < 1:
        return unmeasured(name, paper, "no episodes for one of the policies")
    ours = f"{what} {a.mean() - b.mean():+.3g} ({labels[0]}: {_design(a)}; {labels[1]}: {_design(b)})"
    iv = ST.difference(a, b, method)
    gap = gap or replication_gap(dict(zip(labels, (a, b))))
    return _interval_claim(name, paper, ours, iv, gap or NEEDS_UNITS_PER_POLICY, gap, 0.0, "below", method,
                           " of the difference; holds when it lies below 0")


# --------------------------------------------------------------------------- per-VAE-seed claims


def sparsity_claim(per_seed_active: Mapping[str, Sequence[int]], latent_dim: int, paper: str, labels: Mapping) -> Claim:
    """q-VAE: fewer active dims than every other method (Welch over seeds, each seed one unit)."""
    name = "sparsity: the q-VAE keeps fewer active latent dims than " + " and ".join(
        labels[m] for m in per_seed_active if m != "qvae")
    if "qvae" not in per_seed_active or len(per_seed_active) < 2:
        return unmeasured(name, paper, "needs the q-VAE and another method trained")
    ours = "; ".join(f"{labels[m]} {np.mean(v):.3g} of {latent_dim}" for m, v in per_seed_active.items() if len(v)) \
        + " (validation split, mean over seeds)"
    diffs = {m: ST.welch(per_seed_active["qvae"], v) for m, v in per_seed_active.items() if m != "qvae"}
    gap = seed_gap({labels[m]: len(v) for m, v in per_seed_active.items()})
    if any(d is None for d in diffs.values()):
        return unmeasured(name, paper, gap or "needs >= 2 seeds per method for an interval", ours)
    verdicts = [below(d[1], d[2], 0.0) for d in diffs.values()]
    verdict = UNMEASURED if gap else FAILS if FAILS in verdicts else INCONCLUSIVE if INCONCLUSIVE in verdicts else HOLDS
    interval = "; ".join(f"q-VAE − {labels[m]} {_ci(d[1], d[2])}" for m, d in diffs.items())
    n = {len(v) for v in per_seed_active.values()}
    return Claim(name, paper, ours, interval, verdict,
                 gap or f"Welch 95 % interval of the difference of mean active dims over seeds (validation split, std > "
                        f"threshold), n = {'/'.join(map(str, sorted(n)))} seeds per method; holds when every "
                        "difference lies below 0")


def parity_claim(name: str, paper: str, a: Sequence[float], b: Sequence[float], what: str, n_desc: str,
                 paired: bool = False) -> Claim:
    """"No worse than ``PARITY_FACTOR`` times": ``a`` the q-VAE's per-seed errors, ``b`` the other's
    (``paired``: the same seeds, e.g. two world models on one VAE each)."""
    gap = seed_gap({"q-VAE": len(a), "the other": len(b)})
    ratio = (ST.paired_ratio(a, b) if paired else ST.geometric_ratio(a, b)) if min(len(a), len(b)) >= 2 else None
    if ratio is None:
        return unmeasured(name, paper, gap or f"needs >= 2 {n_desc} on both sides")
    r, lo, hi = ratio
    return Claim(name, paper, f"{what} ratio {_f(r)}", _ci(lo, hi), UNMEASURED if gap else below(lo, hi, PARITY_FACTOR),
                 gap or f"geometric means, t 95 % interval on logs; holds when the ratio's upper bound < "
                        f"{PARITY_FACTOR:g} (our reading of 'the same level'); {n_desc}")
