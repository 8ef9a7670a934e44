"""The paper's claims checked against one run: the paper's statement, this run's number, a 95 %
interval and a verdict computed from them.

Verdicts: ``holds`` (the interval lies on the claim's side of its bound), ``does not hold``
(it lies on the other side), ``not measured at this scale`` (the interval straddles the bound,
or the run lacks what the claim needs: a stage, two seeds, successful trials, a budget that
binds). Intervals: Wilson score for one success rate, Newcombe's hybrid score interval for the
difference of two, Student / Welch t for means and for ratios of geometric means (on logs), a
percentile bootstrap (seeded, so a report is reproducible) for ratios of arithmetic means.

Where the paper gives no number the bound is ours and the row says so: "the same level" of
reconstruction or prediction is read as "within a factor :data:`PARITY_FACTOR`".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

Z95 = 1.959963984540054
#: "The same level" (of reconstruction / prediction error; the paper gives no number): at most this
#: factor worse than the method compared with. Our reading, fixed before any run was looked at.
PARITY_FACTOR = 2.0
BOOTSTRAP_SAMPLES = 4000

HOLDS, FAILS, UNMEASURED = "holds", "does not hold", "not measured at this scale"


# --------------------------------------------------------------------------- intervals


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` (``n >= 1``)."""
    if n < 1:
        raise ValueError(f"n: needs at least one trial, got {n}")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # the bounds at k = 0 and k = n are exactly 0 and 1 (the formula leaves rounding residue there)
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def newcombe(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float, float]:
    """``(p1 - p2, lo, hi)``: Newcombe's hybrid score interval (method 10) of a difference of
    two independent proportions, built from the two Wilson intervals."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson(k1, n1, z)
    l2, u2 = wilson(k2, n2, z)
    d = p1 - p2
    return d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def _t(df: float) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.975, df))


def t_interval(x: Sequence[float]) -> tuple[float, float, float] | None:
    """``(mean, lo, hi)``: Student t interval of the mean; None for fewer than 2 values."""
    x = np.asarray(x, float)
    if x.size < 2:
        return None
    m, se = float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))
    h = _t(x.size - 1) * se
    return m, m - h, m + h


def welch(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float] | None:
    """``(mean(a) - mean(b), lo, hi)``: Welch's t interval; None if either has < 2 values."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2:
        return None
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    d = float(a.mean() - b.mean())
    se = math.sqrt(va + vb)
    if se == 0.0:
        return d, d, d
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    h = _t(df) * se
    return d, d - h, d + h


def geometric_ratio(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float] | None:
    """``(gm(a) / gm(b), lo, hi)``: ratio of geometric means, Welch's interval on the logs
    (errors are positive and spread multiplicatively); None if either has < 2 values."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.any(a <= 0) or np.any(b <= 0):
        raise ValueError("geometric_ratio: values must be > 0")
    w = welch(np.log(a), np.log(b))
    return None if w is None else tuple(math.exp(v) for v in w)


def bootstrap_ratio(a: Sequence[Sequence[float]] | Sequence[float], b, paired: bool = False, seed: int = 0,
                    n_boot: int = BOOTSTRAP_SAMPLES) -> tuple[float, float, float] | None:
    """``(mean(a) / mean(b), lo, hi)``, percentile bootstrap. ``a`` and ``b`` are lists of
    groups (e.g. the per-step iterations of each episode: episodes are resampled, their steps
    pooled) or of plain values; ``paired`` resamples the same indices of both (equal lengths).
    None when a side has fewer than 2 groups or its mean is 0."""
    ga = [np.atleast_1d(np.asarray(g, float)) for g in a]
    gb = [np.atleast_1d(np.asarray(g, float)) for g in b]
    if len(ga) < 2 or len(gb) < 2:
        return None
    sa, na = np.array([g.sum() for g in ga]), np.array([g.size for g in ga], float)
    sb, nb = np.array([g.sum() for g in gb]), np.array([g.size for g in gb], float)
    if sb.sum() == 0:
        return None
    point = float((sa.sum() / na.sum()) / (sb.sum() / nb.sum()))
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, len(ga), size=(n_boot, len(ga)))
    ib = ia if paired else rng.integers(0, len(gb), size=(n_boot, len(gb)))
    if paired and len(ga) != len(gb):
        raise ValueError(f"bootstrap_ratio: paired needs equal lengths, got {len(ga)} and {len(gb)}")
    num = sa[ia].sum(1) / na[ia].sum(1)
    den = sb[ib].sum(1) / nb[ib].sum(1)
    ok = den > 0
    r = num[ok] / den[ok]
    lo, hi = np.percentile(r, [2.5, 97.5])
    return point, float(lo), float(hi)


# --------------------------------------------------------------------------- verdicts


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
    return HOLDS if lo > bound else FAILS if hi <= bound else UNMEASURED


def below(lo: float, hi: float, bound: float) -> str:
    """The verdict for a claim "value < bound" with the interval ``[lo, hi]``."""
    return HOLDS if hi < bound else FAILS if lo >= bound else UNMEASURED


def _f(v, nd=3) -> str:
    return f"{v:.{nd}g}"


def _ci(lo, hi, nd=3) -> str:
    return f"[{_f(lo, nd)}, {_f(hi, nd)}]"


def unmeasured(claim: str, paper: str, why: str, ours: str = "–") -> Claim:
    return Claim(claim, paper, ours, "–", UNMEASURED, why)


def sparsity_claim(per_seed_active: Mapping[str, Sequence[int]], latent_dim: int, paper: str, labels: Mapping) -> Claim:
    """q-VAE: fewer active dims than every other method (t intervals over seeds)."""
    name = "sparsity: the q-VAE keeps fewer active latent dims than " + " and ".join(
        labels[m] for m in per_seed_active if m != "qvae")
    if "qvae" not in per_seed_active or len(per_seed_active) < 2:
        return unmeasured(name, paper, "needs the q-VAE and another method trained")
    # a count lies in [0, latent_dim]: the t interval is clipped to it
    iv = {m: None if (i := t_interval(v)) is None else (i[0], max(0.0, i[1]), min(float(latent_dim), i[2]))
          for m, v in per_seed_active.items()}
    # the validation split at the end of training, every seed (the latent table is the median
    # model's on the train split, so the two can differ by a dim)
    ours = "; ".join(f"{labels[m]} {np.mean(v):.3g} of {latent_dim}" for m, v in per_seed_active.items()) \
        + " (validation split, mean over seeds)"
    if any(i is None for i in iv.values()):
        return unmeasured(name, paper, "needs >= 2 seeds per method for an interval", ours)
    q = iv["qvae"]
    # fewer: the q-VAE's interval below the other's; not fewer: at or above it; else unresolved
    verdicts = [HOLDS if q[2] < iv[m][1] else FAILS if q[1] >= iv[m][2] else UNMEASURED for m in iv if m != "qvae"]
    verdict = FAILS if FAILS in verdicts else UNMEASURED if UNMEASURED in verdicts else HOLDS
    interval = "; ".join(f"{labels[m]} {_ci(i[1], i[2])}" for m, i in iv.items())
    n = {len(v) for v in per_seed_active.values()}
    return Claim(name, paper, ours, interval, verdict,
                 f"mean over seeds (validation split, std > threshold), t interval, n = {'/'.join(map(str, sorted(n)))} "
                 "seeds; holds when the q-VAE's interval lies below every other's")


def parity_claim(name: str, paper: str, ratio: tuple | None, what: str, n_desc: str) -> Claim:
    """"No worse than ``PARITY_FACTOR`` times": ``ratio = (r, lo, hi)`` of q-VAE error / other's."""
    if ratio is None:
        return unmeasured(name, paper, f"needs >= 2 {n_desc} on both sides")
    r, lo, hi = ratio
    return Claim(name, paper, f"{what} ratio {_f(r)}", _ci(lo, hi), below(lo, hi, PARITY_FACTOR),
                 f"holds when the ratio's upper bound < {PARITY_FACTOR:g} (our reading of 'the same level'); {n_desc}")


def rate_claim(name: str, paper: str, k: int, n: int, bound: float) -> Claim:
    """A success rate above ``bound`` (Wilson interval)."""
    if n < 1:
        return unmeasured(name, paper, "no trials")
    lo, hi = wilson(k, n)
    return Claim(name, paper, f"{k}/{n} = {k / n:.2f}", _ci(lo, hi, 2), above(lo, hi, bound),
                 f"Wilson 95 % interval; holds when it lies above {bound:g}")


def rate_difference_claim(name: str, paper: str, a: tuple[int, int], b: tuple[int, int], labels: tuple[str, str]) -> Claim:
    """Policy a succeeds more often than policy b (Newcombe interval of the difference)."""
    (ka, na), (kb, nb) = a, b
    if na < 1 or nb < 1:
        return unmeasured(name, paper, "no trials for one of the policies")
    d, lo, hi = newcombe(ka, na, kb, nb)
    return Claim(name, paper, f"{labels[0]} {ka}/{na}, {labels[1]} {kb}/{nb} (difference {d:+.2f})", _ci(lo, hi, 2),
                 above(lo, hi, 0.0), "Newcombe 95 % interval of the difference; holds when it lies above 0")


def ratio_claim(name: str, paper: str, ratio: tuple | None, bound: float, direction: str, what: str,
                why_missing: str, n_desc: str) -> Claim:
    """A ratio above (``direction="above"``) or below ``bound``."""
    if ratio is None:
        return unmeasured(name, paper, why_missing)
    r, lo, hi = ratio
    verdict = above(lo, hi, bound) if direction == "above" else below(lo, hi, bound)
    return Claim(name, paper, f"{what} {_f(r)}", _ci(lo, hi), verdict,
                 f"bootstrap 95 % interval; holds when it lies {direction} {bound:g}; {n_desc}")


def mean_claim(name: str, paper: str, values: Sequence[float], bound: float, what: str, n_desc: str) -> Claim:
    """A mean above ``bound`` (t interval)."""
    iv = t_interval(values)
    if iv is None:
        return unmeasured(name, paper, f"needs >= 2 {n_desc}")
    m, lo, hi = iv
    return Claim(name, paper, f"{what} {_f(m)}", _ci(lo, hi), above(lo, hi, bound),
                 f"t 95 % interval; holds when it lies above {bound:g}; n = {len(values)} {n_desc}")


def difference_claim(name: str, paper: str, a: Sequence[float], b: Sequence[float], what: str, n_desc: str) -> Claim:
    """mean(a) < mean(b) (Welch interval of the difference)."""
    iv = welch(a, b)
    if iv is None:
        return unmeasured(name, paper, f"needs >= 2 {n_desc} per policy")
    d, lo, hi = iv
    return Claim(name, paper, f"{what} {d:+.3g}", _ci(lo, hi), below(lo, hi, 0.0),
                 f"Welch 95 % interval of the difference; holds when it lies below 0; {n_desc}")
