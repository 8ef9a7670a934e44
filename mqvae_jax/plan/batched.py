"""CEM for many episodes at once: one compiled call plans the step of every episode in a batch.

The paper evaluates highway-env over 300 episodes per method, 200 steps each; planned one step
at a time that is 60,000 real-time plans per policy. :class:`BatchedCEM` keeps one
:class:`~mqvae_jax.plan.cem.CEMState` per *slot* (an episode in flight) and runs, in one jitted
program, ``counts[b]`` iterations of :func:`~mqvae_jax.plan.cem.iteration` for every slot ``b``
(a ``vmap`` over slots, or a ``lax.map`` on the CPU). So each slot follows exactly the serial
driver's recipe (:class:`~mqvae_jax.plan.realtime.RealtimeCEM` with a given count): a fresh slot
starts from ``init_state(key)``, a running one is warm-started, then its count of iterations runs. Only the
counts come from outside: a batch has no per-episode wall clock, so the real-time budget's
counts are given (fixed, replayed from a budgeted run, or calibrated on budgeted episodes), never
measured here.

:class:`BatchedLatentPolicy` is :class:`~mqvae_jax.plan.policy.LatentCEMPolicy` for a batch:
encoder means of every slot's observation, the world model's mask, then :class:`BatchedCEM`.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.plan.cem import CEMConfig, CEMState, as_model, init_state, iteration, solution, warm_start
from mqvae_jax.plan.policy import LatentCEMPolicy


def _slot_step(config: CEMConfig, model_fn, state: CEMState, s0, count, fresh):
    """One slot: warm start unless ``fresh`` or idle (``count`` 0), then ``count`` iterations."""
    state = jax.lax.cond((count > 0) & ~fresh, lambda st: warm_start(config, st), lambda st: st, state)
    state = jax.lax.fori_loop(0, count, lambda i, st: iteration(config, model_fn, st, s0), state)
    return state, solution(config, state)[0], state.best_score


def _batched_step(config: CEMConfig, model_fn, states: CEMState, s0, counts, fresh, vectorize: str):
    """``counts [B]`` iterations per slot from ``s0 [B, S]``; ``fresh [B]``: the slot's first
    step of an episode (no warm start). Slots with count 0 are left exactly as they were.
    ``vectorize="vmap"`` rolls every slot's candidates out together (the accelerator's choice:
    one wide program), ``"map"`` one slot after another inside the program (the CPU's: each
    slot's rollout keeps the cache blocking of the serial one, and runs only its own count)."""
    def one(args):
        return _slot_step(config, model_fn, *args)

    if vectorize == "map":
        return jax.lax.map(one, (states, s0, counts, fresh))
    return jax.vmap(one)((states, s0, counts, fresh))


_batched_step_jit = jax.jit(_batched_step, static_argnums=(0, 6))

#: How :class:`BatchedCEM` spreads the slots over the program (``_batched_step``).
VECTORIZE = ("auto", "vmap", "map")


class BatchedCEM:
    """CEM over ``batch`` slots (see the module docstring).

    ``reset(b)``: slot ``b`` starts a new episode (its state back to ``init_state(key)``, the
    serial planner's reset). ``act(s0 [B, S], counts [B])`` runs ``counts[b]`` iterations for
    slot ``b`` (0: the slot is idle this call, its state untouched) and returns the first
    actions ``[B, A]`` and ``info`` with ``elapsed_s`` (the whole batch's call) and
    ``best_score [B]``. ``device``: where the weights, states and computation live.
    ``vectorize``: ``"vmap"`` / ``"map"`` (see ``_batched_step``); ``"auto"`` is ``"map"`` on a
    CPU, ``"vmap"`` elsewhere. ``terminal_fn`` / ``termination_fn``: the rollout's optional
    terminal value and termination, as in :func:`~mqvae_jax.plan.cem.plan`.
    """

    def __init__(self, model_fn, config: CEMConfig, batch: int, key=0, device=None, vectorize: str = "auto",
                 terminal_fn=None, termination_fn=None):
        if batch < 1:
            raise ValueError(f"batch: must be >= 1, got {batch}")
        if vectorize not in VECTORIZE:
            raise ValueError(f"vectorize: must be one of {VECTORIZE}, got {vectorize!r}")
        if vectorize == "auto":
            platform = device.platform if device is not None else jax.default_backend()
            vectorize = "map" if platform == "cpu" else "vmap"
        self.vectorize = vectorize
        self.config = config.validate()
        self.batch = int(batch)
        self.device = device
        self.model_fn = self._put(as_model(model_fn, terminal_fn, termination_fn))
        self._init = self._put(init_state(self.config, key))
        self.states = jax.tree.map(lambda x: jnp.stack([x] * self.batch), self._init)
        self.fresh = np.ones(self.batch, bool)

    def _put(self, x):
        return jax.device_put(x, self.device) if self.device is not None else x

    def reset(self, slot: int):
        """Slot ``slot`` starts a new episode."""
        self.states = jax.tree.map(lambda all_, one: all_.at[slot].set(one), self.states, self._init)
        self.fresh[slot] = True

    def act(self, s0, counts):
        counts = np.asarray(counts, np.int32).reshape(-1)
        if counts.shape[0] != self.batch:
            raise ValueError(f"counts: expected {self.batch} entries (one per slot), got {counts.shape[0]}")
        if counts.min() < 0 or counts.max() > self.config.max_iterations:
            raise ValueError(f"counts: each must be in [0, {self.config.max_iterations}] (max_iterations), "
                             f"got {counts.min()} .. {counts.max()}")
        t0 = time.perf_counter()
        s0 = self._put(jnp.asarray(s0, jnp.float32))
        self.states, first, best = _batched_step_jit(self.config, self.model_fn, self.states, s0,
                                                     self._put(jnp.asarray(counts)), self._put(jnp.asarray(self.fresh)),
                                                     self.vectorize)
        first, best = jax.device_get((first, best))
        self.fresh &= counts == 0
        return np.asarray(first), {"elapsed_s": time.perf_counter() - t0, "best_score": np.asarray(best)}


class BatchedLatentPolicy:
    """``act(imgs uint8 [B, H, W, C], vecs [B, Dv], counts [B]) -> (actions [B, A], info)``: the
    :class:`~mqvae_jax.plan.policy.LatentCEMPolicy` of ``batch`` episodes at once (same encoder
    mean, same mask, same world-model rollout, same CEM per slot; counts given, see
    :class:`BatchedCEM`). ``reset(b)``: slot ``b`` starts an episode."""

    def __init__(self, vae_model, vae_params, wm, cem_config: CEMConfig, batch: int, cpu_constrained: bool = False,
                 key=0, propagation: str = "expectation", disagreement_penalty: float = 0.0,
                 vectorize: str = "auto"):
        # The single-episode policy builds the encoder, mask and rollout; its planner is unused.
        self.single = LatentCEMPolicy(vae_model, vae_params, wm, cem_config, budget_s=1.0,
                                      cpu_constrained=cpu_constrained, key=key, propagation=propagation,
                                      disagreement_penalty=disagreement_penalty)
        self.device = self.single.device
        self._encode = jax.jit(jax.vmap(self.single._encode.__wrapped__, in_axes=(None, 0, 0)))
        self.planner = BatchedCEM(self.single.planner.model_fn, cem_config, batch, key=key, device=self.device,
                                  vectorize=vectorize)
        self.batch = self.planner.batch

    def reset(self, slot: int):
        self.planner.reset(slot)

    def encode(self, imgs_uint8, vecs) -> jax.Array:
        """``[B, S]`` masked encoder means."""
        imgs = np.asarray(imgs_uint8)
        if imgs.dtype != np.uint8 or imgs.ndim != 4 or imgs.shape[0] != self.batch:
            raise ValueError(f"imgs_uint8: expected uint8 [{self.batch}, H, W, C], got {imgs.dtype} {imgs.shape}")
        put = (lambda x: jax.device_put(x, self.device)) if self.device is not None else jnp.asarray
        return self._encode(self.single.vae_params, put(imgs), put(np.asarray(vecs, np.float32)))

    def act(self, imgs_uint8, vecs, counts):
        t = time.perf_counter()
        s = jax.block_until_ready(self.encode(imgs_uint8, vecs))
        encode_s = time.perf_counter() - t
        actions, info = self.planner.act(s, counts)
        info["encode_s"] = encode_s
        return actions, info
