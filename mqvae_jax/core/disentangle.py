"""Disentanglement scores of a latent space against known factors: the mutual information gap.

MIG (Chen et al. 2018, "Isolating Sources of Disentanglement in Variational Autoencoders"): for
each factor ``v_k``, the mutual information with every latent dim ``z_j``, sorted; the gap
between the largest and the second largest, divided by the factor's entropy ``H(v_k)``, is 1
when one dim alone carries the factor and 0 when two carry it equally (or none does). MIG is the
mean gap over the factors.

The estimator is the histogram one of the disentanglement_lib benchmarks (Locatello et al.
2019): each latent dim of the encoder means (``z_mean`` ``[N, |Z|]``, as in
:mod:`mqvae_jax.core.latent`) is cut into ``bins`` equal-width bins over its range; a factor
with at most ``bins`` distinct values (a class index) keeps its values as classes, a continuous
one is cut like a latent dim. Entropies and mutual informations are those of the empirical
distributions, in nats. Binning is invariant to an affine map of a column (a permutation and
scaling of the factors scores like the factors themselves) but not to other monotone maps, and
a dim's own scale does not enter: a dim whose std is far below the active threshold still counts
with whatever it carries. The plug-in estimate of the mutual information of two independent
variables is biased up by about ``(B_a - 1)(B_b - 1) / 2N`` nats.

Pure numpy: functions take and return numpy arrays and floats.
"""

from __future__ import annotations

import numpy as np

#: Histogram bins per latent dim (and per continuous factor): disentanglement_lib's default.
BINS = 20


def _as_2d(x, name: str) -> np.ndarray:
    a = np.asarray(x)
    a = a[:, None] if a.ndim == 1 else a
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError(f"{name}: expected a 2-D array [N >= 1, D], got shape {np.shape(x)}")
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: holds NaN/inf values")
    return a


def discretize(x, bins: int = BINS) -> np.ndarray:
    """``[N, D]`` int labels in ``0 .. bins - 1``: each column cut into ``bins`` equal-width bins
    over its own range (the maximum falls into the last bin; a constant column is all 0)."""
    a = _as_2d(x, "x").astype(np.float64)
    if bins < 2:
        raise ValueError(f"bins: must be >= 2, got {bins}")
    lo, hi = a.min(axis=0), a.max(axis=0)
    width = np.where(hi > lo, hi - lo, 1.0)
    return np.clip(np.floor((a - lo) / width * bins), 0, bins - 1).astype(np.int64)


def factor_labels(factors, bins: int = BINS) -> np.ndarray:
    """``[N, F]`` int labels of the factors: a column with at most ``bins`` distinct values keeps
    them as its classes (numbered in sorted order), any other is :func:`discretize`'d."""
    f = _as_2d(factors, "factors")
    out = np.empty(f.shape, np.int64)
    for k in range(f.shape[1]):
        values, inverse = np.unique(f[:, k], return_inverse=True)
        out[:, k] = inverse if len(values) <= bins else discretize(f[:, k], bins)[:, 0]
    return out


def _labels_1d(a, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 1 or a.size == 0 or not np.issubdtype(a.dtype, np.integer) or a.min() < 0:
        raise ValueError(f"{name}: expected a non-empty 1-D array of labels >= 0, got {a.dtype} {a.shape}")
    return a.astype(np.int64)


def _plogp(counts: np.ndarray, n: int) -> float:
    p = counts[counts > 0] / n
    return float(-np.sum(p * np.log(p)))


def entropy(labels) -> float:
    """``H(a)`` in nats of the empirical distribution of integer labels ``a`` [N]."""
    a = _labels_1d(labels, "labels")
    return _plogp(np.bincount(a), a.size)


def mutual_information(a, b) -> float:
    """``I(a; b) = H(a) + H(b) - H(a, b)`` in nats of the empirical joint distribution of two
    label arrays of equal length (their contingency table)."""
    a, b = _labels_1d(a, "a"), _labels_1d(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"a/b: label arrays of one length needed, got {a.shape} and {b.shape}")
    joint = np.bincount(a * (int(b.max()) + 1) + b)
    mi = entropy(a) + entropy(b) - _plogp(joint, a.size)
    return max(mi, 0.0)  # >= 0 exactly; float sums can leave -1e-16


def mutual_info_matrix(z_labels, f_labels) -> np.ndarray:
    """``[D, F]`` mutual information of every latent dim's labels with every factor's."""
    zl, fl = _as_2d(z_labels, "z_labels"), _as_2d(f_labels, "f_labels")
    if zl.shape[0] != fl.shape[0]:
        raise ValueError(f"z_labels/f_labels: row counts differ ({zl.shape[0]} vs {fl.shape[0]})")
    return np.array([[mutual_information(zl[:, j], fl[:, k]) for k in range(fl.shape[1])]
                     for j in range(zl.shape[1])]).reshape(zl.shape[1], fl.shape[1])


def mig(z_mean, factors, bins: int = BINS, dims=None) -> dict:
    """The mutual information gap of latents ``z_mean`` [N, |Z|] against ``factors`` [N, F].

    ``dims``: the latent dims scored (indices or a ``[|Z|]`` bool mask, e.g. the active ones);
    ``None``: all (the standard score). At least two are needed (a gap needs a second best). A
    factor of zero entropy (constant in these rows) has no gap (NaN) and is left out of the mean.

    Returns ``mig`` (mean gap over the factors that vary), ``gaps`` [F] (each factor's
    normalised gap), ``top`` [F] (the dim with the largest information about each factor, an
    index into ``z_mean``), ``entropy`` [F] (nats), ``mi`` [D][F] (nats, the scored dims'
    rows), ``dims`` (the scored dims) and ``bins``.
    """
    z = _as_2d(z_mean, "z_mean").astype(np.float64)
    f = _as_2d(factors, "factors")
    if z.shape[0] != f.shape[0]:
        raise ValueError(f"z_mean/factors: row counts differ ({z.shape[0]} vs {f.shape[0]})")
    idx = np.arange(z.shape[1])
    if dims is not None:
        d = np.asarray(dims)
        idx = np.flatnonzero(d) if d.dtype == bool else d.astype(np.int64).reshape(-1)
        if d.dtype == bool and d.shape != (z.shape[1],):
            raise ValueError(f"dims: a bool mask needs |Z| = {z.shape[1]} entries, got {d.shape}")
    if idx.size < 2:
        raise ValueError(f"dims: MIG needs at least 2 latent dims (a best and a second best), got {idx.size}")
    fl = factor_labels(f, bins)
    mi = mutual_info_matrix(discretize(z[:, idx], bins), fl)
    h = np.array([entropy(fl[:, k]) for k in range(fl.shape[1])])
    top2 = np.sort(mi, axis=0)[::-1][:2]
    with np.errstate(invalid="ignore", divide="ignore"):
        gaps = np.where(h > 0, (top2[0] - top2[1]) / np.where(h > 0, h, 1.0), np.nan)
    score = float(np.nanmean(gaps)) if np.isfinite(gaps).any() else float("nan")
    return {"mig": score, "gaps": gaps.tolist(), "top": idx[np.argmax(mi, axis=0)].tolist(), "entropy": h.tolist(),
            "mi": mi.tolist(), "dims": idx.tolist(), "bins": int(bins)}
