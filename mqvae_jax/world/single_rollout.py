"""The rollout of one world model over CEM candidates: :class:`WorldModelFn`.

:class:`WorldModelFn` is the pytree-callable ``(s [S], a [A]) -> (s' [S], r [])`` of one
:class:`~mqvae_jax.world.pytrees.WorldModel` (its weights are leaves, so a jitted planner does
not recompile when they change), with the batched ``score`` / ``score_hak`` rollouts in the
``kf``, ``fk`` and ``generic`` layouts and the Pallas kernel. It sits below both modules
that need it: :mod:`mqvae_jax.world.ensemble`, whose
:class:`~mqvae_jax.world.ensemble.EnsembleModelFn` rolls its members out as one
:class:`WorldModelFn` of the stacked weights, and :mod:`mqvae_jax.world.rollout`, whose
:func:`~mqvae_jax.world.rollout.model_fn` builds either (and re-exports this module's names).
Layout choices and their measurements: docs/performance.md.
"""

from __future__ import annotations

import flax.struct as struct
import jax
import jax.numpy as jnp

from mqvae_jax.world.layers import (centred, layer_norm, ln_tanh, ln_tanh_centred, ln_tanh_fk, mlp_layers,
                                    rational_tanh)
from mqvae_jax.world.pytrees import WorldModel


def generic_scores_hak(model_fn, s0, cand):
    """``[K]`` returns of candidates ``cand [H, A, K]`` from ``s0`` by a ``scan`` over the horizon
    of ``vmap(model_fn)`` over the candidates: the rollout any ``(s, a) -> (s', r)`` gets."""
    K = cand.shape[2]
    s = jnp.broadcast_to(jnp.asarray(s0), (K,) + jnp.shape(s0))
    step = jax.vmap(model_fn)

    def body(carry, a):  # a [A, K]
        s, total = carry
        s_next, r = step(s, a.T)
        return (s_next, total + r), None

    (_, total), _ = jax.lax.scan(body, (s, jnp.zeros((K,), jnp.float32)), cand)
    return total



@struct.dataclass
class WorldModelFn:
    """``(state [S], action [A]) -> (next_state [S], reward [])`` with predicted means.

    A pytree (the weights are leaves), so ``jit(planner)(model_fn, ...)`` traces the weights and
    a new world model of the same shape reuses the compiled planner. ``score`` is the batched
    rollout the planner uses when present: the dynamics' mean head is folded into the next
    step's (shared) first layer when that is cheaper (``fuse``), the first layers of dynamics
    and reward share one matmul, the action part of the first layers is computed for the
    whole horizon at once, and the dynamics of the last step (not needed for the score) is
    skipped.
    """

    wm: WorldModel
    fuse: str = struct.field(pytree_node=False, default="auto")  # "auto" | "yes" | "no"
    unroll: bool = struct.field(pytree_node=False, default=True)
    tanh: str = struct.field(pytree_node=False, default="rational")  # "rational" | "xla" (score_hak)
    dtype: str = struct.field(pytree_node=False, default="float32")  # matmul operand dtype (score_hak)

    layout: str = struct.field(pytree_node=False, default="kf")  # [K, F] or [F, K] hidden states; "generic"
    chunk: int = struct.field(pytree_node=False, default=0)  # candidates per sequential block (0: all)
    impl: str = struct.field(pytree_node=False, default="xla")  # "xla" | "pallas" (score_hak)
    block_k: int = struct.field(pytree_node=False, default=64)  # candidates per Pallas program
    num_warps: int = struct.field(pytree_node=False, default=4)  # Triton warps per Pallas program
    center: bool = struct.field(pytree_node=False, default=True)  # centred pre-activations (score_hak, XLA)

    def score_hak(self, s0, actions):
        """Same as :meth:`score` with ``actions [H, A, K]`` (candidates minor, the planner's
        internal layout). Hidden states are ``[K, F]`` (``layout="kf"``) or ``[F, K]``;
        ``chunk > 0`` rolls the candidates out in sequential blocks of that many, so each
        block's activations stay in cache for the whole horizon. ``impl="pallas"`` runs the
        whole horizon in one kernel instead (:mod:`mqvae_jax.world.pallas_rollout`; interpreted on
        the CPU backend); ``layout`` and ``chunk`` do not apply there. ``layout="generic"`` is
        the straightforward rollout: ``vmap`` of :meth:`__call__` over the candidates, scanned
        over the horizon (what the planner does for any model)."""
        if self.impl == "xla" and self.layout == "generic":
            return generic_scores_hak(self, s0, actions)
        if self.impl == "pallas":
            return self._score_hak_pallas(s0, actions)
        if self.chunk and actions.shape[2] > self.chunk:
            return self._score_hak_chunked(s0, actions)
        net = _HakRollout(self, actions.shape[1])
        return net.fused(s0, actions) if self.use_fused() else net.plain(s0, actions)

    def _score_hak_pallas(self, s0, actions):
        """The whole horizon in one Pallas kernel (:mod:`mqvae_jax.world.pallas_rollout`)."""
        # Pallas and its Triton lowering (~50 ms of imports) load only when a Pallas rollout is asked for
        from mqvae_jax.world.pallas_rollout import score_hak_pallas

        fuse = {"auto": None, "yes": True, "no": False}[self.fuse]
        return score_hak_pallas(self.wm, s0, actions, block_k=self.block_k, num_warps=self.num_warps,
                                fuse=fuse, tanh=self.tanh, dtype=self.dtype)

    def _score_hak_chunked(self, s0, actions):
        """The candidates in sequential blocks of ``chunk`` (the last one padded with its edge)."""
        H, A, K = actions.shape
        nc = -(-K // self.chunk)
        pad = nc * self.chunk - K
        a = jnp.pad(actions, ((0, 0), (0, 0), (0, pad)), mode="edge")
        a = jnp.moveaxis(a.reshape(H, A, nc, self.chunk), 2, 0)
        inner = self.replace(chunk=0)
        return jax.lax.map(lambda blk: inner.score_hak(s0, blk), a).reshape(-1)[:K]

    def __call__(self, s, a):
        return self.next_state(s, a), self.reward(s, a)

    def next_state(self, s, a):
        """``(s [..., S], a [..., A]) -> [..., S]``: the dynamics' predicted mean."""
        dh, (wm_, bm) = mlp_layers(self.wm.dyn_params, len(self.wm.dyn_hidden))
        h = jnp.concatenate([s, a], axis=-1)
        for w, b, g, be in dh:
            h = ln_tanh(h @ w + b, g, be)
        return h @ wm_ + bm + (s if self.wm.predict_delta else 0.0)

    def reward(self, s, a):
        """``(s [..., S], a [..., A]) -> [...]``: the reward's predicted mean."""
        rh, (wr, br) = mlp_layers(self.wm.rew_params, len(self.wm.rew_hidden))
        h = jnp.concatenate([s, a], axis=-1)
        for w, b, g, be in rh:
            h = ln_tanh(h @ w + b, g, be)
        return (h @ wr + br)[..., 0]

    def use_fused(self) -> bool:
        if self.fuse != "auto":
            return self.fuse == "yes"
        return folds_mean_head(self.wm)

    def score(self, s0, actions):
        """``s0 [S]``, ``actions [K, H, A]`` -> ``[K]`` sums of predicted rewards over the horizon."""
        wm = self.wm
        S = wm.state_dim
        dh, (wmean, bmean) = mlp_layers(wm.dyn_params, len(wm.dyn_hidden))
        rh, (wr, br) = mlp_layers(wm.rew_params, len(wm.rew_hidden))
        d1 = wm.dyn_hidden[0]
        # Shared first layer: one [S+A, d1+r1] matmul feeds both networks.
        w1 = jnp.concatenate([dh[0][0], rh[0][0]], axis=1)
        b1 = jnp.concatenate([dh[0][1], rh[0][1]])
        w1s, w1a = w1[:S], w1[S:]
        pre_a = jnp.einsum("kha,af->hkf", actions, w1a) + b1  # [H, K, F]
        fused = self.use_fused()

        def heads(pre):
            hd = ln_tanh(pre[:, :d1], dh[0][2], dh[0][3])
            for w, b, g, be in dh[1:]:
                hd = ln_tanh(hd @ w + b, g, be)
            hr = ln_tanh(pre[:, d1:], rh[0][2], rh[0][3])
            for w, b, g, be in rh[1:]:
                hr = ln_tanh(hr @ w + b, g, be)
            return hd, (hr @ wr + br)[:, 0]

        def reward_only(pre):
            hr = ln_tanh(pre[:, d1:], rh[0][2], rh[0][3])
            for w, b, g, be in rh[1:]:
                hr = ln_tanh(hr @ w + b, g, be)
            return (hr @ wr + br)[:, 0]

        K = actions.shape[0]
        if fused:
            # Carry u = s @ W1s (the state's contribution to the first layers) instead of s:
            # u' = hL @ (W_mean W1s) + b_mean W1s (+ u when predicting deltas).
            m_fused = wmean @ w1s
            c_fused = bmean @ w1s
            u0 = jnp.broadcast_to(jnp.asarray(s0) @ w1s, (K, w1s.shape[1]))

            def body(carry, pa):
                u, total = carry
                hd, r = heads(u + pa)
                u = hd @ m_fused + c_fused + (u if wm.predict_delta else 0.0)
                return (u, total + r), None

            (u, total), _ = jax.lax.scan(body, (u0, jnp.zeros((K,), w1.dtype)), pre_a[:-1],
                                         unroll=self.unroll)
            return total + reward_only(u + pre_a[-1])

        s_init = jnp.broadcast_to(jnp.asarray(s0), (K, S))

        def body(carry, pa):
            s, total = carry
            hd, r = heads(s @ w1s + pa)
            s = hd @ wmean + bmean + (s if wm.predict_delta else 0.0)
            return (s, total + r), None

        (s, total), _ = jax.lax.scan(body, (s_init, jnp.zeros((K,), w1.dtype)), pre_a[:-1], unroll=self.unroll)
        return total + reward_only(s @ w1s + pre_a[-1])


class _HakRollout:
    """The XLA rollout of :meth:`WorldModelFn.score_hak` in one layout: hidden states ``[K, F]``
    (``kf``) or ``[F, K]`` (``fk``). Everything is written once, for both layouts, through
    :meth:`lin`, :meth:`ln`, :meth:`feat` and :meth:`vec`."""

    def __init__(self, fn: WorldModelFn, A: int):
        wm = self.wm = fn.wm
        self.A, self.S, self.unroll, self.center = A, wm.state_dim, fn.unroll, fn.center
        self.tanh = rational_tanh if fn.tanh == "rational" else jnp.tanh
        self.cdt = jnp.dtype(fn.dtype)
        self.fk = fn.layout == "fk"
        dh, (self.wmean, self.bmean) = mlp_layers(wm.dyn_params, len(wm.dyn_hidden))
        rh, (self.wr, self.br) = mlp_layers(wm.rew_params, len(wm.rew_hidden))
        self.d1 = wm.dyn_hidden[0]
        if self.center:  # once per call, outside the loops: only mean(x^2) is left to reduce
            dh, rh = centred(dh), centred(rh)
        self.dh, self.rh = dh, rh
        w1 = jnp.concatenate([dh[0][0], rh[0][0]], axis=1)  # shared first layer [S+A, F]
        self.b1 = jnp.concatenate([dh[0][1], rh[0][1]])
        self.w1s, self.w1a = w1[:self.S], w1[self.S:]
        self.F = w1.shape[1]

    def lin(self, x, w, b=None):
        """``x @ w (+ b)`` in the layout, operands in the compute dtype, float32 accumulation."""
        if self.fk:
            y = jnp.matmul(w.T.astype(self.cdt), x.astype(self.cdt), preferred_element_type=jnp.float32)
            return y if b is None else y + b[:, None]
        y = jnp.matmul(x.astype(self.cdt), w.astype(self.cdt), preferred_element_type=jnp.float32)
        return y if b is None else y + b

    def ln(self, x, g, b):
        """LayerNorm over the features, then tanh."""
        if self.center:
            return ln_tanh_centred(x, g, b, self.tanh, 0 if self.fk else -1)
        return ln_tanh_fk(x, g, b, self.tanh) if self.fk else self.tanh(layer_norm(x, g, b))

    def feat(self, x, lo, hi):
        """Features ``lo:hi`` of hidden states."""
        return x[lo:hi] if self.fk else x[:, lo:hi]

    def action_part(self, a):
        """``a [A, K]`` -> the first layers' action contribution plus their bias; A is tiny:
        broadcast FMAs instead of a matmul."""
        w1a, b1 = self.w1a, self.b1
        if self.fk:
            out = b1[:, None] + w1a[0][:, None] * a[0][None, :]
            for j in range(1, self.A):
                out = out + w1a[j][:, None] * a[j][None, :]
        else:
            out = b1[None, :] + a[0][:, None] * w1a[0][None, :]
            for j in range(1, self.A):
                out = out + a[j][:, None] * w1a[j][None, :]
        return out

    def vec(self, v):
        """``[n]`` -> a state row (``kf``) or column (``fk``) that broadcasts over the candidates."""
        return v[:, None] if self.fk else v[None, :]

    def rest(self, pre, with_dyn=True):
        """First-layer pre-activations -> ``(last dynamics hidden state or None, reward [K])``."""
        rh, dh, d1 = self.rh, self.dh, self.d1
        hr = self.ln(self.feat(pre, d1, self.F), rh[0][2], rh[0][3])
        for w, b, g, be in rh[1:]:
            hr = self.ln(self.lin(hr, w, b), g, be)
        r = self.lin(hr, self.wr, self.br)
        r = r[0] if self.fk else r[:, 0]
        if not with_dyn:
            return None, r
        hd = self.ln(self.feat(pre, 0, d1), dh[0][2], dh[0][3])
        for w, b, g, be in dh[1:]:
            hd = self.ln(self.lin(hd, w, b), g, be)
        return hd, r

    def fused(self, s0, actions):
        """``[K]`` returns, carrying ``u = s @ W1s`` with the mean head folded into the next
        step's first layer; the last step computes the reward only."""
        K = actions.shape[2]
        zero = jnp.zeros((K,), jnp.float32)
        m = self.wmean @ self.w1s  # [hL, F]: the mean head folded into the next first layer
        c = self.bmean @ self.w1s
        u0 = jnp.broadcast_to(self.vec(jnp.asarray(s0) @ self.w1s), (self.F, K) if self.fk else (K, self.F))

        def body(carry, a):
            u, total = carry
            hd, r = self.rest(u + self.action_part(a))
            u = self.lin(hd, m, c) + (u if self.wm.predict_delta else 0.0)
            return (u, total + r), None

        (u, total), _ = jax.lax.scan(body, (u0, zero), actions[:-1], unroll=self.unroll)
        return total + self.rest(u + self.action_part(actions[-1]), with_dyn=False)[1]

    def plain(self, s0, actions):
        """``[K]`` returns, carrying the state ``s``; the last step computes the reward only."""
        K = actions.shape[2]
        zero = jnp.zeros((K,), jnp.float32)
        s_init = jnp.broadcast_to(self.vec(jnp.asarray(s0)), (self.S, K) if self.fk else (K, self.S))

        def body(carry, a):
            s, total = carry
            hd, r = self.rest(self.lin(s, self.w1s) + self.action_part(a))
            s = self.lin(hd, self.wmean, self.bmean) + (s if self.wm.predict_delta else 0.0)
            return (s, total + r), None

        (s, total), _ = jax.lax.scan(body, (s_init, zero), actions[:-1], unroll=self.unroll)
        return total + self.rest(self.lin(s, self.w1s) + self.action_part(actions[-1]), with_dyn=False)[1]


def folds_mean_head(wm: WorldModel) -> bool:
    """Whether the dynamics' mean head folds into the next step's shared first layer
    (``u' = h_L (W_mean W1s) + ...``): cheaper exactly when ``h_L F <= h_L S + S F``."""
    S, hL = wm.state_dim, wm.dyn_hidden[-1]
    F = wm.dyn_hidden[0] + wm.rew_hidden[0]
    return hL * F <= hL * S + S * F


