"""Real-time CEM: as many iterations of :mod:`mqvae_jax.plan.cem` as fit a wall-clock budget.

The paper's controllers run CEM inside the control period (0.1 s at 10 Hz for highway, 0.56 s
for stretch-reach); :class:`RealtimeCEM` is that loop, pipelined so the device never waits for
the host's decision.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.plan.cem import (CEMConfig, CEMState, as_model, init_state, iteration, solution, split_sharding,
                                 warm_start)


class RealtimeCEM:
    """CEM inside a wall-clock budget (0.1 s for highway at 10 Hz, 0.56 s for stretch-reach).

    ``act(s0)`` warm-starts from the previous solution, then runs iterations until
    ``max_iterations`` or until the next iteration is predicted to overrun ``budget_s``.
    Iterations are pipelined: the next one is dispatched before the current one has
    finished, so the device never waits for the host's decision or for a dispatch (on an
    H100 machine one synchronous round trip measured ~0.5 ms, more than an iteration).
    Each compiled iteration also emits the first action of its solution, so the end of a
    plan is one small device-to-host copy, not another program.

    The prediction: an iteration dispatched now finishes one iteration time after the one
    ahead of it, and the plan then needs the final copy. Iteration time is the slowest of
    this call so far (of the previous call before two have finished); the copy's is
    measured. (Iteration time is taken from finish-to-finish intervals: the first
    iteration's time also holds the copy of ``s0`` and the dispatch latency, which the
    pipeline hides from the later ones.) So the budget is exceeded by at most one iteration,
    and only when one iteration is slower than any seen before. At least one iteration always runs. The
    elapsed time counts the host-to-device transfer of ``s0``, every dispatch, the waits and
    the copy of the first action back to the host. Compilation is not counted: it happens
    in :meth:`compile` (called by the first ``act`` if needed, reported as ``compile_s``).

    ``device``: put the weights, state and computation on this device (e.g. the CPU even
    when a GPU is present, the paper's situation). ``devices`` (two or more): split each
    iteration's ``K`` candidates over them instead (:func:`~mqvae_jax.plan.cem.population_sharding`;
    weights, state and ``s0`` replicated). On a CPU, XLA's host devices each run on their own
    thread while one device runs the rollout on one core, so this is how a plan uses several
    cores (docs/performance.md, "both cores").

    ``terminal_fn`` / ``termination_fn``: the rollout's optional terminal value and termination,
    as in :func:`~mqvae_jax.plan.cem.plan` (:mod:`mqvae_jax.plan.hooks`).
    """

    def __init__(self, model_fn, config: CEMConfig, budget_s: float, key=0, device=None, devices=None,
                 terminal_fn=None, termination_fn=None):
        if not budget_s > 0:
            raise ValueError(f"budget_s: must be > 0, got {budget_s}")
        self.config = config.validate()
        self.budget_s = float(budget_s)
        model_fn = as_model(model_fn, terminal_fn, termination_fn)
        self.sharding = split_sharding(self.config, devices, model_fn)
        if self.sharding is not None and device is not None:
            raise ValueError("device, devices: give one of them")
        # replicated over the split's devices, or on the one device
        self.device = (jax.sharding.NamedSharding(self.sharding.mesh, jax.sharding.PartitionSpec())
                       if self.sharding is not None else device)
        self.model_fn = self._put(model_fn)
        self._key0 = key
        self._compiled = None
        self._s_shape = None
        self.reset()

    def _put(self, x):
        return jax.device_put(x, self.device) if self.device is not None else x

    def reset(self):
        """Forget the previous solution (new episode). Keeps the compiled iteration."""
        self.state = self._put(init_state(self.config, self._key0))
        self._fresh = True
        if self._compiled is None:
            self._iter_est, self._copy_est = None, 0.0

    def compile(self, s0) -> float:
        """AOT-compile the iteration (and the warm-started first one) for states shaped like
        ``s0``; returns seconds taken."""
        t = time.perf_counter()
        s0 = self._put(jnp.asarray(s0, jnp.float32))
        args = (self.config, self.model_fn, self.state, s0)
        self._compiled = _iterate_act_jit.lower(*args, False, self.sharding).compile()
        self._compiled_warm = _iterate_act_jit.lower(*args, True, self.sharding).compile()
        self._s_shape = s0.shape
        # Throw-away runs of both programs prime allocations; a third gives the first
        # per-iteration estimate, and the copy of its outputs the copy's.
        out = self._compiled(self.model_fn, self.state, s0)
        out = jax.block_until_ready(self._compiled_warm(self.model_fn, out[0], s0))
        t1 = time.perf_counter()
        out = jax.block_until_ready(self._compiled(self.model_fn, out[0], s0))
        self._iter_est = time.perf_counter() - t1
        t1 = time.perf_counter()
        jax.device_get(out[1:])
        self._copy_est = time.perf_counter() - t1
        return time.perf_counter() - t

    def act(self, s0, iterations: int | None = None):
        """Plan from ``s0 [S]``; returns ``(action np [A], info)``, ``info`` with
        ``iterations``, ``elapsed_s``, ``best_score``, ``iteration_s`` (list: the first
        iteration's dispatch-to-finish time, then finish-to-finish times), ``copy_s`` (the
        final device-to-host copy) and ``compile_s`` (0 unless this call compiled).

        ``iterations``: run exactly this many (1 .. ``max_iterations``) and ignore the budget.
        The wall clock is then out of the loop: the same states and counts give the same
        actions on any machine load (a budgeted run replayed from its recorded counts
        reproduces its actions, since the count is the only thing the clock decides)."""
        if iterations is not None and not 1 <= int(iterations) <= self.config.max_iterations:
            raise ValueError(f"iterations: must be in [1, {self.config.max_iterations}] (max_iterations), "
                             f"got {iterations}")
        limit = self.config.max_iterations if iterations is None else int(iterations)
        compile_s = 0.0
        if self._compiled is None or np.shape(s0) != self._s_shape:
            compile_s = self.compile(s0)
        t0 = time.perf_counter()
        s0 = self._put(jnp.asarray(s0, jnp.float32))
        first = self._compiled if self._fresh else self._compiled_warm
        head = first(self.model_fn, self.state, s0)  # (state, first action, best score)
        n, ahead, est = 1, None, self._iter_est
        times, done = [], t0  # finish time of the last iteration known to have finished
        while True:
            if ahead is not None:  # wait for the iteration before the head, not the head
                jax.block_until_ready(ahead[2])
                now = time.perf_counter()
                times.append(now - done)
                done = now
                if len(times) > 1:  # the first interval also holds the s0 copy and dispatches
                    est = max(times[1:])
            if n >= limit:
                break
            # The head finishes about one iteration after the last finish (or after now,
            # if nothing has finished yet); one more would finish one iteration later.
            head_done = max(done, time.perf_counter() - (0.0 if ahead is None else est)) + est
            if iterations is None and head_done + est + self._copy_est - t0 > self.budget_s:
                break
            ahead, head = head, self._compiled(self.model_fn, head[0], s0)
            n += 1
        jax.block_until_ready(head[2])
        tw = time.perf_counter()
        times.append(tw - done)
        action, best = jax.device_get(head[1:])
        end = time.perf_counter()
        self._copy_est = max(end - tw, 0.5 * self._copy_est)
        self._iter_est = max(times[1:]) if len(times) > 1 else times[0]
        self.state, self._fresh = head[0], False
        return np.asarray(action), {"iterations": n, "elapsed_s": end - t0, "best_score": float(best),
                                    "iteration_s": times, "copy_s": end - tw, "compile_s": compile_s}


def _iterate_act(config: CEMConfig, model_fn, state: CEMState, s0, warm: bool, sharding=None):
    if warm:
        state = warm_start(config, state)
    state = iteration(config, model_fn, state, s0, sharding)
    return state, solution(config, state)[0], state.best_score


_iterate_act_jit = jax.jit(_iterate_act, static_argnums=(0, 4, 5))
