"""Minimal realization from a sparse latent space (paper, sections Sparse extraction / Control).

``z_mean`` is always the ``[N, |Z|]`` matrix of encoder means ``E_{p(z|x_i)}[z]`` over a
dataset.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

#: The paper's threshold on the per-dimension std of encoder means (Figs. 9 / exp_latent).
ACTIVE_THRESHOLD = 0.15


def hoyer_sparsity(z_mean: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Hoyer (2004) sparsity averaged over rows, exactly as the paper defines it:

    ``sparse = mean_i (sqrt(|Z|) - ratio(z_i)) / (sqrt(|Z|) - 1)``,
    ``ratio(z_i) = ||z_i||_1 / ||z_i||_2``.

    1 for one-hot rows, 0 for rows whose entries all have the same magnitude. An all-zero
    row (ratio undefined) counts as perfectly sparse (ratio taken as 1).
    """
    z_mean = jnp.asarray(z_mean)
    if z_mean.ndim != 2:
        raise ValueError(f"z_mean: expected [N, |Z|], got shape {z_mean.shape}")
    n_dim = z_mean.shape[-1]
    if n_dim < 2:
        raise ValueError("z_mean: Hoyer sparsity needs |Z| >= 2")
    l1 = jnp.sum(jnp.abs(z_mean), axis=-1)
    l2 = jnp.sqrt(jnp.sum(z_mean * z_mean, axis=-1))
    ratio = jnp.where(l2 > eps, l1 / jnp.where(l2 > eps, l2, 1.0), 1.0)
    sqrt_n = jnp.sqrt(jnp.asarray(n_dim, z_mean.dtype))
    return jnp.mean((sqrt_n - ratio) / (sqrt_n - 1.0))


def dimension_std(z_mean: jax.Array) -> jax.Array:
    """``[|Z|]`` sample standard deviation (ddof=1) of each latent dimension's encoder mean."""
    z_mean = jnp.asarray(z_mean)
    if z_mean.ndim != 2 or z_mean.shape[0] < 2:
        raise ValueError(f"z_mean: expected [N >= 2, |Z|], got shape {z_mean.shape}")
    return jnp.std(z_mean, axis=0, ddof=1)


def active_mask(z_mean: jax.Array, threshold: float = ACTIVE_THRESHOLD) -> jax.Array:
    """``[|Z|]`` bool mask of the dimensions whose std exceeds ``threshold`` (0.15)."""
    return dimension_std(z_mean) > threshold


def mask_indices(mask) -> jax.Array:
    """Indices of the kept dimensions, ordered by dimension index (static-size gather)."""
    return jnp.asarray(np.flatnonzero(np.asarray(mask)), dtype=jnp.int32)


def apply_mask(z: jax.Array, mask) -> jax.Array:
    """Keep only the masked-in dimensions of ``z`` (``[..., |Z|] -> [..., |Z_masked|]``)."""
    return jnp.take(z, mask_indices(mask), axis=-1)


def importance_order(z_mean: jax.Array) -> jax.Array:
    """Dimensions sorted by decreasing std (the x-axis order of Fig. 9)."""
    return jnp.argsort(-dimension_std(z_mean))


# --------------------------------------------------------------------------- probes
# What do the latent dims hold? A probe regresses each true factor of the simulator (the
# dataset's ``state`` columns) on a set of latent dims: fit on one split, R^2 scored on
# another. Linear (ridge, closed form) says whether a factor is a linear read-out of the
# dims; the small MLP whether it is any smooth function of them. Inputs and targets are
# standardised with the fitting split's statistics; the functions take and return numpy.

#: Threshold sweep of :func:`threshold_sweep` (around the paper's 0.15).
SWEEP_THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3)


def r2_score(y_true, y_pred) -> np.ndarray:
    """``[F]`` coefficient of determination per column: ``1 - SSE / SST``, SST about the
    column's own mean. 1 is a perfect prediction, 0 is as good as the mean, < 0 worse; NaN
    for a constant column."""
    y_true = np.asarray(y_true, np.float64)
    y_pred = np.asarray(y_pred, np.float64)
    if y_true.ndim == 1:
        y_true, y_pred = y_true[:, None], y_pred.reshape(-1, 1)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"y_pred: shape must equal y_true's {y_true.shape}, got {y_pred.shape}")
    sse = np.sum((y_true - y_pred) ** 2, axis=0)
    sst = np.sum((y_true - y_true.mean(axis=0)) ** 2, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(sst > 0, 1.0 - sse / np.where(sst > 0, sst, 1.0), np.nan)


def _check_xy(x_train, y_train, x_test, y_test):
    arrs = [np.asarray(a, np.float64) for a in (x_train, y_train, x_test, y_test)]
    arrs = [a[:, None] if a.ndim == 1 else a for a in arrs]
    xt, yt, xs, ys = arrs
    for name, a in zip(("x_train", "y_train", "x_test", "y_test"), arrs):
        if a.ndim != 2:
            raise ValueError(f"{name}: expected a 2-D array [N, D], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: holds NaN/inf values")
    if xt.shape[0] != yt.shape[0] or xs.shape[0] != ys.shape[0]:
        raise ValueError(f"x/y: row counts differ (train {xt.shape[0]} vs {yt.shape[0]}, test {xs.shape[0]} vs {ys.shape[0]})")
    if xt.shape[1] != xs.shape[1] or yt.shape[1] != ys.shape[1]:
        raise ValueError(f"x_test/y_test: column counts must match the training arrays' ({xt.shape[1]}, {yt.shape[1]}), "
                         f"got ({xs.shape[1]}, {ys.shape[1]})")
    if xt.shape[0] < 2:
        raise ValueError(f"x_train: needs >= 2 rows, got {xt.shape[0]}")
    return xt, yt, xs, ys


def _standardise(train, *others):
    mu = train.mean(axis=0)
    sd = train.std(axis=0)
    sd = np.where(sd > 1e-12, sd, 1.0)  # a constant column stays 0 after centring
    return [(a - mu) / sd for a in (train,) + others], mu, sd


def linear_probe(x_train, y_train, x_test, y_test, ridge: float = 1e-3) -> np.ndarray:
    """``[F]`` test R^2 of a ridge regression ``y ~ W x + b`` fitted on the training rows.

    Closed form on standardised inputs/targets: ``W = (X^T X + ridge * N I)^-1 X^T Y``
    (``ridge`` is per sample, so it does not depend on N). ``x`` with zero columns (no
    dims) predicts the training mean.
    """
    xt, yt, xs, ys = _check_xy(x_train, y_train, x_test, y_test)
    if ridge < 0:
        raise ValueError(f"ridge: must be >= 0, got {ridge}")
    (yt_s,), ymu, ysd = _standardise(yt)
    if xt.shape[1] == 0:
        return r2_score(ys, np.broadcast_to(ymu, ys.shape))
    (xt_s, xs_s), _, _ = _standardise(xt, xs)
    n, d = xt_s.shape
    w = np.linalg.solve(xt_s.T @ xt_s + ridge * n * np.eye(d), xt_s.T @ yt_s)
    return r2_score(ys, xs_s @ w * ysd + ymu)


@functools.partial(jax.jit, static_argnames=("hidden", "steps"))
def _fit_mlp(x_fit, y_fit, x_val, y_val, x_test, in_mask, out_mask, key, *, hidden, steps, lr, weight_decay):
    """Full-batch Adam on ``mean(out_mask * (f(x * in_mask) - y)^2)``; returns f(x_test) with
    the parameters of the step whose held-out (``x_val``) loss was lowest (early stopping:
    without it a probe memorises the fitting rows and scores far below 0 on noise).

    The masks let one compiled program serve every subset of input columns and targets
    (a dropped column is zeroed; a dropped target does not enter the loss)."""
    sizes = (x_fit.shape[1],) + tuple(hidden) + (y_fit.shape[1],)
    keys = jax.random.split(key, len(sizes) - 1)
    params = [(jax.random.normal(k, (a, b)) * jnp.sqrt(1.0 / a), jnp.zeros((b,)))
              for k, a, b in zip(keys, sizes[:-1], sizes[1:])]

    def apply(p, x):
        h = x * in_mask
        for w, b in p[:-1]:
            h = jnp.tanh(h @ w + b)
        w, b = p[-1]
        return h @ w + b

    def mse(p, x, y):
        err = jnp.mean((apply(p, x) - y) ** 2, axis=0)
        return jnp.sum(err * out_mask) / jnp.maximum(jnp.sum(out_mask), 1.0)

    def loss(p):
        return mse(p, x_fit, y_fit) + weight_decay * sum(jnp.sum(w * w) for w, _ in p)

    tx = optax.adam(optax.cosine_decay_schedule(lr, steps))

    def step(carry, _):
        p, o, best_p, best_v = carry
        v = mse(p, x_val, y_val)
        better = v < best_v
        best_p = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best_p)
        best_v = jnp.minimum(v, best_v)
        upd, o = tx.update(jax.grad(loss)(p), o, p)
        return (optax.apply_updates(p, upd), o, best_p, best_v), None

    (p, _, best_p, best_v), _ = jax.lax.scan(step, (params, tx.init(params), params, jnp.inf), None, length=steps)
    last_v = mse(p, x_val, y_val)
    best_p = jax.tree.map(lambda a, b: jnp.where(last_v < best_v, a, b), p, best_p)
    return apply(best_p, x_test)


def mlp_probe(x_train, y_train, x_test, y_test, *, hidden=(64, 64), steps: int = 1500, lr: float = 3e-3,
              weight_decay: float = 1e-5, val_fraction: float = 0.2, seed: int = 0, in_mask=None,
              out_mask=None) -> np.ndarray:
    """``[F]`` test R^2 of a small tanh MLP ``y ~ f(x)`` fitted on the training rows.

    One network predicts all F standardised targets (full-batch Adam, cosine-decayed
    learning rate, ``steps`` steps, L2 ``weight_decay``), early-stopped on a random
    ``val_fraction`` of the training rows (drawn with ``seed``) held out from the fit. ``in_mask`` [D] / ``out_mask`` [F]
    (bool, optional) drop input columns / targets without changing the array shapes, so
    repeated calls with different subsets reuse one compilation; a dropped target's R^2 is
    NaN. No input column predicts the training mean.
    """
    xt, yt, xs, ys = _check_xy(x_train, y_train, x_test, y_test)
    d, f = xt.shape[1], yt.shape[1]
    in_mask = np.ones(d, bool) if in_mask is None else np.asarray(in_mask, bool)
    out_mask = np.ones(f, bool) if out_mask is None else np.asarray(out_mask, bool)
    if in_mask.shape != (d,) or out_mask.shape != (f,):
        raise ValueError(f"in_mask/out_mask: shapes must be ({d},) and ({f},), got {in_mask.shape}, {out_mask.shape}")
    if steps < 1 or lr <= 0 or weight_decay < 0:
        raise ValueError(f"steps >= 1, lr > 0, weight_decay >= 0 required, got {steps}, {lr}, {weight_decay}")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction: must be in (0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * xt.shape[0]))
    if n_val < 1 or n_val >= xt.shape[0]:
        raise ValueError(f"x_train: {xt.shape[0]} rows leave no fitting or no held-out rows at val_fraction={val_fraction}")
    (yt_s,), ymu, ysd = _standardise(yt)
    if d == 0 or not in_mask.any():
        pred = np.broadcast_to(ymu, ys.shape)
    else:
        (xt_s, xs_s), _, _ = _standardise(xt, xs)
        perm = np.random.default_rng(seed).permutation(xt.shape[0])
        fit, val = perm[n_val:], perm[:n_val]
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        out = _fit_mlp(f32(xt_s[fit]), f32(yt_s[fit]), f32(xt_s[val]), f32(yt_s[val]), f32(xs_s),
                       jnp.asarray(in_mask, jnp.float32), jnp.asarray(out_mask, jnp.float32),
                       jax.random.PRNGKey(seed), hidden=tuple(int(h) for h in hidden), steps=int(steps),
                       lr=float(lr), weight_decay=float(weight_decay))
        pred = np.asarray(out, np.float64) * ysd + ymu
    r2 = r2_score(ys, pred)
    return np.where(out_mask, r2, np.nan)


def probe_r2(z_train, state_train, z_test, state_test, dims=None, kind: str = "linear", **kwargs) -> np.ndarray:
    """``[F]`` test R^2 of each true factor (columns of ``state``) from the latent ``dims``.

    Args:
      z_train, z_test: ``[N, |Z|]`` encoder means of the fitting / scoring tuples.
      state_train, state_test: ``[N, F]`` true states of the same tuples.
      dims: the latent dims used (indices or a ``[|Z|]`` bool mask, e.g. :func:`active_mask`);
        ``None``: all.
      kind: ``"linear"`` (:func:`linear_probe`) or ``"mlp"`` (:func:`mlp_probe`); ``kwargs``
        go to it.
    """
    z_train = np.asarray(z_train)
    n_dim = z_train.shape[-1]
    if dims is None:
        keep = np.ones(n_dim, bool)
    else:
        dims = np.asarray(dims)
        keep = dims.astype(bool) if dims.dtype == bool else np.isin(np.arange(n_dim), dims)
        if keep.shape != (n_dim,):
            raise ValueError(f"dims: a bool mask must have |Z|={n_dim} entries, got {dims.shape}")
    if kind == "linear":
        return linear_probe(z_train[:, keep], state_train, np.asarray(z_test)[:, keep], state_test, **kwargs)
    if kind == "mlp":
        # the full z with an input mask: one compilation for every dim subset
        return mlp_probe(z_train, state_train, z_test, state_test, in_mask=keep, **kwargs)
    raise ValueError(f"kind: must be 'linear' or 'mlp', got {kind!r}")


def threshold_sweep(z_train, state_train, z_test, state_test, z_for_std=None, thresholds=SWEEP_THRESHOLDS,
                    kinds=("linear", "mlp"), mlp_kwargs=None) -> list[dict]:
    """Probe R^2 of each factor from the dims whose std exceeds each threshold.

    ``z_for_std`` (default ``z_train``) is the split whose per-dim std defines the mask (the
    paper: the training data); ``mlp_kwargs`` go to :func:`mlp_probe`. Returns one dict per threshold: ``threshold``, ``n_active``,
    ``dims`` (indices) and ``r2_<kind>`` ``[F]`` lists, so the choice of 0.15 is visible.
    """
    std = np.asarray(dimension_std(z_train if z_for_std is None else z_for_std))
    out = []
    for t in thresholds:
        mask = std > t
        rec = {"threshold": float(t), "n_active": int(mask.sum()), "dims": np.flatnonzero(mask).tolist()}
        for k in kinds:
            kw = dict(mlp_kwargs or {}) if k == "mlp" else {}
            rec[f"r2_{k}"] = probe_r2(z_train, state_train, z_test, state_test, mask, kind=k, **kw).tolist()
        out.append(rec)
    return out


# --------------------------------------------------------------------------- the sim's own minimum


def minimal_factors(train, test, names, *, max_loss=0.01, min_full_r2=0.0, mlp_kwargs=None) -> dict:
    """The simulator's measured minimal realization: which true factors are needed to
    predict ``(s', r)`` from ``(s, a)``.

    For a subset S of the factors, an MLP (:func:`mlp_probe`) is fitted from
    ``(s[S], a)`` to ``(s'[S], r)`` on ``train`` and scored on ``test`` (R^2 per target).
    S is *sufficient* when every one of its targets keeps its R^2 within ``max_loss`` of the
    fit with all factors (a factor that nothing depends on, or that the action alone
    determines, can go; one whose loss makes some target unpredictable cannot). Starting
    from all factors, the factor whose removal leaves the largest worst-case margin is
    dropped while the rest stays sufficient (greedy backward elimination).

    A target that even the full fit predicts no better than ``min_full_r2`` (0: its mean)
    says nothing about which factors it needs and takes no part in the test: where it is
    stochastic or hardly varies in the scored rows (highway-env's cars behind), its R^2
    moves by more than ``max_loss`` with any refit and would keep every factor.

    Args:
      train, test: mappings with ``state`` [N, F], ``action`` [N, A], ``next_state`` [N, F],
        ``reward`` [N] (dataset splits, :mod:`mqvae_jax.core.data`).
      names: F factor names (``meta["state_names"]``).
      max_loss: allowed R^2 loss per target relative to the full fit.
      min_full_r2: targets whose full-fit R^2 is at or below it are left out of the test.
      mlp_kwargs: passed to :func:`mlp_probe`.
    Returns:
      dict with ``names``, ``targets`` (names of the F + 1 targets), ``full`` (R^2 per target
      with every factor), ``drop_one`` ({factor: R^2 per target with it dropped; NaN for its
      own target}), ``steps`` (the elimination: dropped factor, remaining set, worst margin),
      ``minimal`` (the factors kept), ``dimension`` (their count), ``max_loss``, ``min_full_r2``,
      ``uninformative`` (the targets left out of the test) and
      ``target_std`` (test std per target: RMSE = sqrt(1 - R^2) * std, in the target's units,
      e.g. metres to compare with a success radius).
    """
    names = list(names)
    s, a, s2, r = (np.asarray(train[k], np.float64) for k in ("state", "action", "next_state", "reward"))
    ts, ta, ts2, tr = (np.asarray(test[k], np.float64) for k in ("state", "action", "next_state", "reward"))
    f = s.shape[1]
    if len(names) != f:
        raise ValueError(f"names: {len(names)} names for F={f} state columns")
    if not 0.0 <= max_loss < 1.0:
        raise ValueError(f"max_loss: must be in [0, 1), got {max_loss}")
    x_tr, x_te = np.concatenate([s, a], 1), np.concatenate([ts, ta], 1)
    y_tr, y_te = np.concatenate([s2, r.reshape(-1, 1)], 1), np.concatenate([ts2, tr.reshape(-1, 1)], 1)
    n_act = a.shape[1]
    kw = dict(mlp_kwargs or {})
    cache: dict = {}

    def fit(kept: frozenset) -> np.ndarray:
        if kept not in cache:
            cols = np.array([i in kept for i in range(f)])
            cache[kept] = mlp_probe(x_tr, y_tr, x_te, y_te, in_mask=np.concatenate([cols, np.ones(n_act, bool)]),
                                    out_mask=np.concatenate([cols, [True]]), **kw)
        return cache[kept]

    everything = frozenset(range(f))
    full = fit(everything)
    informative = full > min_full_r2

    def margin(r2: np.ndarray) -> float:
        ok = ~np.isnan(r2) & informative
        # nothing left that the factors could predict: no evidence against the drop
        return float(np.min(r2[ok] - (full[ok] - max_loss))) if ok.any() else 0.0

    drop_one = {names[i]: fit(everything - {i}).tolist() for i in range(f)}
    kept, steps = everything, []
    while len(kept) > 0:
        trials = [(margin(fit(kept - {i})), i) for i in sorted(kept)]
        good = [(m, i) for m, i in trials if m >= 0.0]
        if not good:
            break
        m, i = max(good)
        kept = kept - {i}
        steps.append({"dropped": names[i], "remaining": [names[j] for j in sorted(kept)], "worst_margin": m,
                      "r2": fit(kept).tolist()})
    minimal, targets = [names[j] for j in sorted(kept)], [f"{n}'" for n in names] + ["r"]
    return {"names": names, "targets": targets, "full": full.tolist(),
            "drop_one": drop_one, "steps": steps, "minimal": minimal, "dimension": len(minimal),
            "max_loss": float(max_loss), "min_full_r2": float(min_full_r2),
            "uninformative": [t for t, ok in zip(targets, informative) if not ok],
            "target_std": y_te.std(axis=0).tolist()}
