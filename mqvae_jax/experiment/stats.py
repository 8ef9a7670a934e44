"""Intervals for outcomes nested in the method's randomness: trials in world models in VAE seeds.

An evaluation runs every policy on several VAE seeds of its method, several world models per VAE
seed and several trials per world model. Trials of one world model share its errors, and world
models of one VAE share its latent space, so the trials are not independent draws: the unit of
replication is the VAE seed, then the world model, then the trial. :class:`Nested` holds such
outcomes; two interval procedures respect the design:

* :func:`cluster_interval` / :func:`cluster_difference` / :func:`cluster_ratio` (the default):
  every VAE seed is summarised by its mean (over its world models' means), and the interval is
  Student's t over those means (Welch's for the difference of two methods, Welch's on logs for a
  ratio). For a balanced nested design this is the exact interval of the grand mean under the
  normal random-effects model (each seed mean carries the world-model and trial variance with it).
* :func:`hierarchical_bootstrap` (``report.interval = hierarchical_bootstrap``): resample VAE
  seeds, then world models within each, then trials within each, with replacement; percentile
  interval, seeded.

tests/test_stats.py simulates clustered Bernoulli outcomes with a known between-seed spread: the
naive per-trial Wilson interval covers the true rate far less often than 95 %, the cluster t
interval close to 95 % at 3 - 10 VAE seeds, the percentile bootstrap less (it shrinks the spread by
(K-1)/K and uses normal quantiles with few top-level units), which is why the cluster interval is
the default. The flat procedures come from :mod:`scipy.stats`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import stats as sps

CONFIDENCE = 0.95
BOOTSTRAP_SAMPLES = 4000
#: ``report.interval`` values: how the report's intervals are computed.
INTERVALS = ("cluster_t", "hierarchical_bootstrap")


# --------------------------------------------------------------------------- flat procedures (scipy)


def wilson(k: int, n: int) -> tuple[float, float]:
    """Wilson score interval of ``k`` successes in ``n`` independent trials."""
    if n < 1:
        raise ValueError(f"n: needs at least one trial, got {n}")
    ci = sps.binomtest(int(k), int(n)).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
    return float(ci.low), float(ci.high)


def mean_interval(x: Sequence[float]) -> tuple[float, float, float] | None:
    """``(mean, lo, hi)``: Student t interval of the mean; None for fewer than 2 values. Equal values
    give the point (scipy's interval is undefined at zero spread)."""
    x = np.asarray(x, float)
    if x.size < 2:
        return None
    m = float(x.mean())
    if np.all(x == x[0]):
        return m, m, m
    with warnings.catch_warnings():  # nearly equal values: scipy warns of precision loss, the interval is ~0 wide
        warnings.simplefilter("ignore", RuntimeWarning)
        ci = sps.ttest_1samp(x, 0.0).confidence_interval(CONFIDENCE)
    return m, float(ci.low), float(ci.high)


def welch(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float] | None:
    """``(mean(a) - mean(b), lo, hi)``: Welch's t interval; None if either side has < 2 values."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2:
        return None
    d = float(a.mean() - b.mean())
    if np.all(a == a[0]) and np.all(b == b[0]):
        return d, d, d
    with warnings.catch_warnings():  # as in mean_interval
        warnings.simplefilter("ignore", RuntimeWarning)
        ci = sps.ttest_ind(a, b, equal_var=False).confidence_interval(CONFIDENCE)
    return d, float(ci.low), float(ci.high)


def geometric_ratio(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float] | None:
    """``(gm(a) / gm(b), lo, hi)``: ratio of geometric means, Welch's interval on the logs (for
    positive values that spread multiplicatively); None if either side has < 2 values."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.any(a <= 0) or np.any(b <= 0):
        raise ValueError("geometric_ratio: values must be > 0")
    w = welch(np.log(a), np.log(b))
    return None if w is None else tuple(math.exp(v) for v in w)


def paired_ratio(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float] | None:
    """``(gm(a / b), lo, hi)``: the geometric mean of paired ratios, t interval on the log ratios."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError(f"paired_ratio: needs equal lengths, got {a.size} and {b.size}")
    if np.any(a <= 0) or np.any(b <= 0):
        raise ValueError("paired_ratio: values must be > 0")
    t = mean_interval(np.log(a) - np.log(b))
    return None if t is None else tuple(math.exp(v) for v in t)


# --------------------------------------------------------------------------- nested outcomes


@dataclasses.dataclass(frozen=True)
class Nested:
    """Outcomes by VAE seed, then world-model seed: ``units[vae_seed][world_seed]`` is the 1-D
    array of that world model's trial values (1/0 for success, steps, iterations, ...)."""

    units: Mapping[int, Mapping[int, np.ndarray]]

    @classmethod
    def from_records(cls, records: Sequence[Mapping], value: Callable[[Mapping], float | None]) -> "Nested":
        """Group episode records by ``vae_seed`` (0 when absent: a run with the median VAE only)
        and ``world_seed``; ``value(record)`` is the outcome (None leaves the record out)."""
        units: dict[int, dict[int, list]] = {}
        for r in records:
            v = value(r)
            if v is None:
                continue
            units.setdefault(int(r.get("vae_seed", 0)), {}).setdefault(int(r.get("world_seed", 0)), []).append(float(v))
        return cls({s: {w: np.asarray(t, float) for w, t in ws.items()} for s, ws in units.items()})

    @property
    def vae_seeds(self) -> int:
        return len(self.units)

    def world_counts(self) -> dict[int, int]:
        """World models per VAE seed."""
        return {s: len(ws) for s, ws in self.units.items()}

    def trials(self) -> int:
        return int(sum(t.size for ws in self.units.values() for t in ws.values()))

    def seed_means(self) -> np.ndarray:
        """Each VAE seed's mean: the mean over its world models of each one's trial mean."""
        return np.array([np.mean([t.mean() for t in ws.values()]) for _, ws in sorted(self.units.items())])

    def world_means(self) -> np.ndarray:
        """Every world model's trial mean (all VAE seeds)."""
        return np.array([t.mean() for _, ws in sorted(self.units.items()) for _, t in sorted(ws.items())])

    def mean(self) -> float:
        """The grand mean (of the seed means; the pooled mean for a balanced design)."""
        return float(self.seed_means().mean())

    def pooled(self) -> np.ndarray:
        return np.concatenate([t for _, ws in sorted(self.units.items()) for _, t in sorted(ws.items())])


def top_means(x: Nested) -> np.ndarray:
    """The means of the top level that varies: the VAE seeds', or with one VAE seed its world
    models' (an interval of that one VAE's world-model spread, which no verdict uses)."""
    return x.seed_means() if x.vae_seeds >= 2 else x.world_means()


def cluster_interval(x: Nested) -> tuple[float, float, float] | None:
    """``(mean, lo, hi)``: t over :func:`top_means`."""
    return mean_interval(top_means(x))


def cluster_difference(a: Nested, b: Nested) -> tuple[float, float, float] | None:
    """``(mean(a) - mean(b), lo, hi)``: Welch over the two sides' :func:`top_means`."""
    return welch(top_means(a), top_means(b))


def cluster_ratio(a: Nested, b: Nested) -> tuple[float, float, float] | None:
    """``(ratio, lo, hi)`` of the two sides' geometric means of :func:`top_means` (Welch on logs);
    None when a mean is not positive."""
    ta, tb = top_means(a), top_means(b)
    if np.any(ta <= 0) or np.any(tb <= 0):
        return None
    return geometric_ratio(ta, tb)


# --------------------------------------------------------------------------- hierarchical bootstrap


def _resample(x: Nested, rng: np.random.Generator, levels: int) -> np.ndarray:
    """One resample's trial values: VAE seeds with replacement, then (``levels`` >= 2) world models
    within each drawn seed, then (``levels`` >= 3) trials within each drawn world model."""
    seeds = [x.units[s] for s in sorted(x.units)]
    out = []
    for i in rng.integers(0, len(seeds), len(seeds)):
        worlds = [seeds[i][w] for w in sorted(seeds[i])]
        picks = rng.integers(0, len(worlds), len(worlds)) if levels >= 2 else range(len(worlds))
        for j in picks:
            t = worlds[j]
            out.append(t[rng.integers(0, t.size, t.size)] if levels >= 3 else t)
    return np.concatenate(out)


def _balanced(x: Nested) -> np.ndarray | None:
    """``[K, W, n]`` when every VAE seed has W world models of n trials each, else None."""
    shapes = {(len(ws), t.size) for ws in x.units.values() for t in ws.values()}
    if len(shapes) != 1:
        return None
    return np.stack([np.stack([ws[w] for w in sorted(ws)]) for _, ws in sorted(x.units.items())])


def _balanced_means(y: np.ndarray, rng: np.random.Generator, n_resamples: int, levels: int) -> np.ndarray:
    """The means of ``n_resamples`` hierarchical resamples of the balanced ``y [K, W, n]`` at once
    (the same scheme as :func:`_resample`, drawn as index arrays)."""
    K, W, n = y.shape
    out = np.empty(n_resamples)
    for start in range(0, n_resamples, 500):  # chunks bound the index arrays' memory
        B = min(500, n_resamples - start)
        yy = y[rng.integers(0, K, (B, K))]  # [B, K, W, n]
        if levels >= 2:
            yy = np.take_along_axis(yy, rng.integers(0, W, (B, K, W))[..., None], axis=2)
        if levels >= 3:
            yy = np.take_along_axis(yy, rng.integers(0, n, (B, K, W, n)), axis=3)
        out[start:start + B] = yy.mean(axis=(1, 2, 3))
    return out


def bootstrap_distribution(x: Nested, statistic: Callable[[np.ndarray], float] = np.mean, *, seed: int = 0,
                           n_resamples: int = BOOTSTRAP_SAMPLES, levels: int = 3) -> np.ndarray:
    """``n_resamples`` values of ``statistic`` over hierarchical resamples of ``x`` (the mean of a
    balanced design drawn all at once)."""
    if levels not in (1, 2, 3):
        raise ValueError(f"levels: must be 1 (VAE seeds), 2 (+ world models) or 3 (+ trials), got {levels}")
    rng = np.random.default_rng(seed)
    y = _balanced(x) if statistic is np.mean else None
    if y is not None:
        return _balanced_means(y, rng, n_resamples, levels)
    return np.array([statistic(_resample(x, rng, levels)) for _ in range(n_resamples)])


def _percentile(dist: np.ndarray) -> tuple[float, float]:
    a = (1 - CONFIDENCE) / 2
    lo, hi = np.percentile(dist[np.isfinite(dist)], [100 * a, 100 * (1 - a)])
    return float(lo), float(hi)


def hierarchical_bootstrap(x: Nested, statistic: Callable[[np.ndarray], float] = np.mean, *, seed: int = 0,
                           n_resamples: int = BOOTSTRAP_SAMPLES, levels: int = 3) -> tuple[float, float, float]:
    """``(statistic(x), lo, hi)``: percentile interval of ``statistic`` over hierarchical resamples."""
    lo, hi = _percentile(bootstrap_distribution(x, statistic, seed=seed, n_resamples=n_resamples, levels=levels))
    return float(statistic(x.pooled())), lo, hi


def bootstrap_difference(a: Nested, b: Nested, *, seed: int = 0, n_resamples: int = BOOTSTRAP_SAMPLES,
                         levels: int = 3) -> tuple[float, float, float]:
    """``(mean(a) - mean(b), lo, hi)``, the two hierarchies resampled independently."""
    da = bootstrap_distribution(a, seed=seed, n_resamples=n_resamples, levels=levels)
    db = bootstrap_distribution(b, seed=seed + 1, n_resamples=n_resamples, levels=levels)
    lo, hi = _percentile(da - db)
    return float(a.pooled().mean() - b.pooled().mean()), lo, hi


def bootstrap_ratio(a: Nested, b: Nested, *, seed: int = 0, n_resamples: int = BOOTSTRAP_SAMPLES,
                    levels: int = 3) -> tuple[float, float, float] | None:
    """``(mean(a) / mean(b), lo, hi)``, the two hierarchies resampled independently; None when
    ``b``'s mean is 0."""
    if b.pooled().mean() == 0:
        return None
    da = bootstrap_distribution(a, seed=seed, n_resamples=n_resamples, levels=levels)
    db = bootstrap_distribution(b, seed=seed + 1, n_resamples=n_resamples, levels=levels)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = _percentile(da / db)
    return float(a.pooled().mean() / b.pooled().mean()), lo, hi


# --------------------------------------------------------------------------- one entry point


def interval(x: Nested, method: str = "cluster_t", seed: int = 0) -> tuple[float, float, float] | None:
    """The mean of ``x`` and its 95 % interval by ``method`` (:data:`INTERVALS`)."""
    if method == "cluster_t":
        return cluster_interval(x)
    if method == "hierarchical_bootstrap":
        return hierarchical_bootstrap(x, seed=seed)
    raise ValueError(f"method: must be one of {list(INTERVALS)}, got {method!r}")


def difference(a: Nested, b: Nested, method: str = "cluster_t", seed: int = 0):
    """``mean(a) - mean(b)`` and its 95 % interval by ``method``."""
    if method == "cluster_t":
        return cluster_difference(a, b)
    if method == "hierarchical_bootstrap":
        return bootstrap_difference(a, b, seed=seed)
    raise ValueError(f"method: must be one of {list(INTERVALS)}, got {method!r}")


def ratio(a: Nested, b: Nested, method: str = "cluster_t", seed: int = 0):
    """``mean(a) / mean(b)`` and its 95 % interval by ``method`` (cluster t: geometric means of
    :func:`top_means`, Welch on logs)."""
    if method == "cluster_t":
        return cluster_ratio(a, b)
    if method == "hierarchical_bootstrap":
        return bootstrap_ratio(a, b, seed=seed)
    raise ValueError(f"method: must be one of {list(INTERVALS)}, got {method!r}")
