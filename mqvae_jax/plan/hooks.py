"""Terminal value and termination for the CEM rollout, on any ``(state, action) -> (next_state, reward)``.

:func:`with_hooks` wraps a model as a :class:`HookedModelFn`, whose ``score_hak`` is the
generic rollout (a ``scan`` over the horizon of ``vmap(model_fn)`` over the candidates) with

* ``termination_fn(state [S], action [A], next_state [S]) -> bool []`` (mbrl-lib's
  ``termination_fn``): evaluated on every step; the reward of the step on which it first holds
  still counts, every later reward of that candidate is masked (``where``, so a model that
  diverges past the event cannot turn the return into NaN);
* ``terminal_fn(final_state [S]) -> value []`` (hydrax's terminal cost, as a value: return
  ``-cost``): added to the return of every candidate that did *not* terminate. A terminated
  candidate gets no terminal value: ``terminal_fn`` stands for what the episode earns after
  the horizon, and a terminated episode earns nothing more (the ``(1 - done) V(s')`` of a
  bootstrapped return). What terminating is worth belongs to the reward of the terminating
  step: with a negative ``terminal_fn`` and no such penalty, terminating is the better outcome.

Both are pure functions of JAX arrays, traced into the planner's program; a function carrying
parameters is passed as ``jax.tree_util.Partial(f, params)`` so the parameters are traced
rather than baked in (as for ``model_fn``). The wrapper is a pytree, so every entry point
(``plan``, ``plan_and_act``, ``iteration`` inside a ``lax.scan``, the real-time, batched and
population-split drivers) takes it as its ``model_fn``; they also take ``terminal_fn`` /
``termination_fn`` arguments and wrap the model here. With both ``None`` the model is returned
unchanged, so the compiled plan is the one without hooks.

A model with its own batched rollout (a ``score_hak`` / ``score`` method, as the learned world
model's fused, folded or Pallas rollouts and the ensembles') sums rewards inside it and never
exposes the per-step states the hooks need: :func:`with_hooks` refuses it, naming the option;
the world model's ``layout="generic"`` rollout (``impl="xla"``, one model) is accepted, since it
is this generic rollout of the model's own steps.
"""

from __future__ import annotations

from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp

from mqvae_jax.world import WorldModelFn


def _per_candidate(name: str, x, K: int) -> jax.Array:
    """``x`` as ``[K]``; a hook that does not return one scalar per state is refused while tracing."""
    x = jnp.asarray(x)
    if x.shape != (K,):
        raise ValueError(f"{name}: must return a scalar per state, got shape {x.shape[1:]} (batched: {x.shape})")
    return x


def hooked_scores_hak(model_fn, s0, cand, terminal_fn=None, termination_fn=None) -> jax.Array:
    """``[K]`` returns of ``cand [H, A, K]`` from ``s0 [S]`` with the terminal value and the
    termination mask of the module docstring. With both hooks ``None`` the numbers are
    :func:`mqvae_jax.world.rollout.generic_scores_hak`'s (the same scan and sums)."""
    K = cand.shape[2]
    s = jnp.broadcast_to(jnp.asarray(s0), (K,) + jnp.shape(s0))
    step = jax.vmap(model_fn)
    ended = None if termination_fn is None else jax.vmap(termination_fn)

    def body(carry, a):  # a [A, K]; done [K]: terminated on an earlier step (None: no termination_fn)
        s, total, done = carry
        a = a.T
        s_next, r = step(s, a)
        total = total + (r if done is None else jnp.where(done, 0.0, r))
        if ended is not None:
            done = done | _per_candidate("termination_fn", ended(s, a, s_next), K).astype(bool)
        return (s_next, total, done), None

    done0 = None if ended is None else jnp.zeros((K,), bool)
    (s, total, done), _ = jax.lax.scan(body, (s, jnp.zeros((K,), jnp.float32), done0), cand)
    if terminal_fn is not None:
        v = _per_candidate("terminal_fn", jax.vmap(terminal_fn)(s), K)
        total = total + (v if done is None else jnp.where(done, 0.0, v))
    return total


@struct.dataclass
class HookedModelFn:
    """``model`` with ``terminal_fn`` / ``termination_fn`` (module docstring): the step is the
    model's, the batched rollout :func:`hooked_scores_hak`. Every field is a pytree (bare
    functions wrapped in ``Partial``), so jitted planners trace the parameters they carry."""

    model: Any
    terminal_fn: Any = None
    termination_fn: Any = None

    def __call__(self, state, action):
        return self.model(state, action)

    def score_hak(self, s0, actions):
        """``[K]`` returns of ``actions [H, A, K]`` (the planner's layout)."""
        return hooked_scores_hak(self.model, s0, actions, self.terminal_fn, self.termination_fn)

    def score(self, s0, actions):
        """``[K]`` returns of ``actions [K, H, A]``."""
        return self.score_hak(s0, jnp.transpose(actions, (1, 2, 0)))


def _as_pytree(name: str, fn, optional: bool = True):
    """``fn`` as a pytree argument of a jitted planner: a registered pytree passes through, a
    bare function (a leaf, which jit cannot take) is wrapped in ``Partial``."""
    if fn is None and optional:
        return None
    if not callable(fn):
        raise TypeError(f"{name}: expected a callable{' or None' if optional else ''}, got {type(fn)}")
    return jax.tree_util.Partial(fn) if jax.tree_util.all_leaves([fn]) else fn


def _own_rollout(model_fn) -> str | None:
    """The name of ``model_fn``'s own batched rollout, or None when the planner would use the
    generic one (no such method, or the world model's ``layout="generic"`` XLA rollout)."""
    if isinstance(model_fn, WorldModelFn) and model_fn.impl == "xla" and model_fn.layout == "generic":
        return None
    return next((m for m in ("score_hak", "score") if hasattr(model_fn, m)), None)


def with_hooks(model_fn, terminal_fn=None, termination_fn=None):
    """``model_fn`` planned with ``terminal_fn(final_state) -> value`` and
    ``termination_fn(state, action, next_state) -> bool`` (module docstring); ``model_fn``
    itself, untouched, when both are ``None``. Raises ValueError naming the given options for
    a model whose own batched rollout cannot apply them."""
    terminal_fn = _as_pytree("terminal_fn", terminal_fn)
    termination_fn = _as_pytree("termination_fn", termination_fn)
    if terminal_fn is None and termination_fn is None:
        return model_fn
    model_fn = _as_pytree("model_fn", model_fn, optional=False)
    own = _own_rollout(model_fn)
    if own is not None:
        given = " and ".join(n for n, f in (("terminal_fn", terminal_fn), ("termination_fn", termination_fn))
                             if f is not None)
        raise ValueError(f"{given}: {type(model_fn).__name__} scores candidates with its own batched rollout "
                         f"({own}), which sums rewards without the per-step states the hook needs; give the "
                         "step function alone (the generic rollout), or for one world model "
                         "mqvae_jax.world.model_fn(wm, layout='generic') (impl='xla')")
    return HookedModelFn(model=model_fn, terminal_fn=terminal_fn, termination_fn=termination_fn)
