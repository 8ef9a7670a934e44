"""Rollouts of a world model over CEM candidates: the planner's model interface.

:func:`model_fn` turns a :class:`~mqvae_jax.world.model.WorldModel` into a pytree-callable
``(s [S], a [A]) -> (s' [S], r [])`` whose weights are leaves (a jitted planner does not
recompile when the weights change), with batched ``score`` / ``score_hak`` rollouts in several
layouts (``kf``, ``fk``, ``generic``) and the Pallas kernel: the
:class:`~mqvae_jax.world.single_rollout.WorldModelFn` of :mod:`mqvae_jax.world.single_rollout`
(re-exported here), or for an ensemble the :class:`~mqvae_jax.world.ensemble.EnsembleModelFn`
around one. :func:`scores_hak` /
:func:`rollout_scores` score candidates with any such callable, learned or not, and
:func:`open_loop` predicts H steps (Fig. 14). Layout choices and their measurements:
docs/performance.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mqvae_jax.world.ensemble import PROPAGATIONS, EnsembleModelFn
from mqvae_jax.world.layers import check_pallas_options
from mqvae_jax.world.pytrees import WorldEnsemble, WorldModel
from mqvae_jax.world.single_rollout import WorldModelFn, folds_mean_head, generic_scores_hak


def rollout_scores(model_fn, s0, candidates) -> jax.Array:
    """``[K]`` sums of rewards ``sum_h r(s_h, a_h)`` of ``candidates [K, H, A]`` from ``s0``:
    the model's own ``score`` if it has one, else the generic ``scan`` over the horizon of
    ``vmap(model_fn)`` over the ``K`` candidates."""
    if hasattr(model_fn, "score"):
        return model_fn.score(s0, candidates)
    return generic_scores_hak(model_fn, s0, jnp.transpose(candidates, (1, 2, 0)))


def scores_hak(model_fn, s0, cand):
    """``[K]`` returns of ``cand [H, A, K]``: the model's own ``score_hak`` / ``score`` rollout
    if it has one, else :func:`generic_scores_hak`. What the planner calls each iteration."""
    if hasattr(model_fn, "score_hak"):
        return model_fn.score_hak(s0, cand)
    if hasattr(model_fn, "score"):
        return model_fn.score(s0, jnp.transpose(cand, (2, 0, 1)))
    return generic_scores_hak(model_fn, s0, cand)


def default_rollout_layout(wm: WorldModel, backend: str, split: int = 1) -> tuple[str, int]:
    """``(layout, chunk)`` of the fastest measured rollout for ``wm`` on ``backend``, its
    candidates split over ``split`` devices (``evaluate.plan_devices``).

    The rule (``scripts/bench_cem.py --check-default`` checks it on every setting: the default
    must not be slower than ``base``; the quiet 2-core CPU runs in docs/performance.md decide
    it, not loaded ones): on the CPU, for the simulation-size networks (hidden width >= 50)
    ``kf`` in blocks of 2500 candidates when the mean head folds (|Z| = 50: a block's
    activations stay in cache over the horizon) and the ``generic`` vmap rollout when it does
    not (|Z| = 8: quiet, 2026-12-14 and 2026-12-16, ``generic`` ran at ``base``'s speed and
    ``kf`` blocks of 2500 10-30 % slower), and ``fk`` in one block for the experiment-size ones
    (width 10: the candidates fill the vector lanes). Split over two or more CPU devices
    (one core each) the wide networks take ``kf`` blocks of 2500 whether or not the head folds:
    quiet 2-core Xeon, 2026-12-20, two runs, |Z| = 8 split over 2 devices ``kf`` blocks 157 and
    221 ms against ``generic`` 218 and 303 ms (``generic`` gains 1.1x from the split, the blocks
    1.7x). On accelerators one ``kf`` block (a block loop only adds launches)."""
    if backend != "cpu":
        return "kf", 0
    if max(tuple(wm.dyn_hidden) + tuple(wm.rew_hidden)) < 50:
        return "fk", 0
    return ("kf", 2500) if folds_mean_head(wm) or split > 1 else ("generic", 0)


def model_fn(wm, fuse: str = "auto", unroll: bool = True, tanh: str = "rational",
             dtype: str = "float32", layout: str | None = None, chunk: int | None = None,
             impl: str = "xla", block_k: int = 64, num_warps: int = 4, center: bool = True,
             propagation: str = "expectation", disagreement_penalty: float = 0.0, split: int = 1):
    """Pure ``(state [S], action [A]) -> (next_state [S], reward [])`` on predicted means, as a
    pytree-callable with batched ``score`` / ``score_hak`` rollouts for :mod:`mqvae_jax.plan.cem`.
    ``tanh`` / ``dtype`` select the tanh implementation and matmul operand dtype of
    ``score_hak`` (``"bfloat16"`` halves operand traffic on GPUs; accumulation stays float32),
    ``layout`` the hidden-state layout and ``chunk`` the candidate block size (``None`` for
    either: :func:`default_rollout_layout`, chosen from the quiet 2-core CPU measurements in
    docs/performance.md, for a plan split over ``split`` devices).
    ``impl="pallas"`` rolls each block of ``block_k`` candidates out over the whole horizon in
    one Pallas kernel (``num_warps`` Triton warps a block; ``tanh="approx"``, the GPU's
    ``tanh.approx.f32``, only there; ``fuse="auto"`` then decides at padded widths).
    ``center`` (XLA rollout): the hidden layers' weights and biases are centred over their
    units once per call (:func:`~mqvae_jax.world.layers.centred`), so LayerNorm inside the
    loop reduces only ``mean(x^2)``; the same function up to float rounding.

    ``wm`` may be a :class:`~mqvae_jax.world.ensemble.WorldEnsemble` of ``E > 1`` members: the
    result is then an :class:`~mqvae_jax.world.ensemble.EnsembleModelFn` that propagates the
    candidates by ``propagation`` (``"expectation"`` or ``"ts_inf"``) and scores them ``mean -
    disagreement_penalty * std`` over the members (definitions there). The XLA rollout only
    (``impl="pallas"`` is refused). A single model, or an ensemble of one, is the
    :class:`WorldModelFn` of that model, whatever the two options say (one member is its own
    expectation and its own trajectory sample, and its spread is 0): the numbers are the single
    model's, bit for bit."""
    if propagation not in PROPAGATIONS:
        raise ValueError(f"propagation: must be one of {PROPAGATIONS}, got {propagation!r}")
    if not (disagreement_penalty >= 0 and disagreement_penalty < float("inf")):
        raise ValueError(f"disagreement_penalty: must be finite and >= 0, got {disagreement_penalty}")
    if isinstance(wm, WorldEnsemble):
        if wm.size == 1:
            wm = wm.member(0)
        else:
            if impl != "xla":
                raise ValueError(f"impl: {impl!r} rolls out one world model; an ensemble of {wm.size} members "
                                 f"needs impl='xla'")
            members = model_fn(wm.stacked, fuse=fuse, unroll=unroll, tanh=tanh, dtype=dtype, layout=layout,
                               chunk=chunk, center=center, split=split)
            return EnsembleModelFn(members=members, propagation=propagation,
                                   disagreement_penalty=float(disagreement_penalty))
    if fuse not in ("auto", "yes", "no"):
        raise ValueError(f"fuse: must be 'auto', 'yes' or 'no', got {fuse!r}")
    if impl not in ("xla", "pallas"):
        raise ValueError(f"impl: must be 'xla' or 'pallas', got {impl!r}")
    if impl == "pallas":
        check_pallas_options(block_k, num_warps, tanh)
    elif tanh not in ("rational", "xla"):
        raise ValueError(f"tanh: must be one of ('rational', 'xla') with impl='xla', got {tanh!r}")
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype: must be 'float32' or 'bfloat16', got {dtype!r}")
    auto_layout, auto_chunk = default_rollout_layout(wm, jax.default_backend(), split=split)
    layout = auto_layout if layout is None else layout
    if layout not in ("kf", "fk", "generic"):
        raise ValueError(f"layout: must be 'kf', 'fk' or 'generic', got {layout!r}")
    if chunk is None:
        chunk = auto_chunk if layout == auto_layout else 0
    if chunk < 0:
        raise ValueError(f"chunk: must be >= 0, got {chunk}")
    return WorldModelFn(wm, fuse=fuse, unroll=unroll, tanh=tanh, dtype=dtype, layout=layout, chunk=int(chunk),
                        impl=impl, block_k=int(block_k), num_warps=int(num_warps), center=bool(center))


# --------------------------------------------------------------------------- prediction


def open_loop(wm: WorldModel, s0, actions):
    """H-step open-loop prediction with predicted means (Fig. 14).

    ``s0 [S]``, ``actions [H, A]`` -> ``(states [H+1, S]`` (``states[0] = s0``),
    ``rewards [H]``), ``rewards[h]`` the predicted mean of ``r(s_h, a_h)``.
    """
    s0 = jnp.asarray(s0, jnp.float32)
    actions = jnp.asarray(actions, jnp.float32)
    if s0.shape != (wm.state_dim,) or actions.ndim != 2 or actions.shape[1] != wm.action_dim:
        raise ValueError(f"open_loop: need s0 [{wm.state_dim}] and actions [H, {wm.action_dim}], "
                         f"got {s0.shape}, {actions.shape}")
    return _open_loop(wm, s0, actions)


@jax.jit
def _open_loop(wm, s0, actions):
    step = WorldModelFn(wm)

    def body(s, a):
        s_next, r = step(s, a)
        return s_next, (s_next, r)

    _, (states, rewards) = jax.lax.scan(body, s0, actions)
    return jnp.concatenate([s0[None], states], axis=0), rewards
