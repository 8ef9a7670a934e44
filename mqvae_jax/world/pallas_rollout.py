"""One Pallas kernel that rolls a block of CEM candidates out over the whole horizon.

XLA runs ~10 small kernels per horizon step of :meth:`WorldModelFn.score_hak` (matmuls,
LayerNorm reductions, tanh, ...), so on a GPU a full plan is bound by launch latency, not by
FLOPs. Here one program of the grid takes ``block_k`` candidates through all ``H`` steps of
dynamics and reward: the weights are read once per program and the hidden states stay on
chip, so one CEM iteration is sampling, this kernel, ``top_k`` and the update.

Layout and why:

* Candidates are the rows of every hidden state (``[block_k, F]``): the layers are then plain
  ``[block_k, F_in] @ [F_in, F_out]`` dots and LayerNorm reduces along the minor axis.
* Triton wants every loaded or computed block to have a power-of-two size and dot operands of
  at least 16 along each dimension, so every feature width is zero-padded to
  ``max(16, next_pow2(n))``. Zero weights, biases and LayerNorm affines in the padded lanes
  keep those lanes exactly 0 through every layer (``tanh(0) = 0``), so LayerNorm statistics
  are sums over all lanes divided by the true width -- no lane mask needed.
* All weights are packed into one ``[rows, width]`` float32 buffer (one input, one XLA fusion
  to build, loop-invariant inside the planner), read by static slices.
* As in the XLA path the first layers of dynamics and reward share the state's
  contribution, the ``A`` action columns are broadcast FMAs, and the dynamics mean head is
  folded into the next step's first layers when that is cheaper in padded widths
  (``fuse``): then the carry is ``v = s W1s + b1`` and ``v' = h_L (W_mean W1s) + c``.
* ``K`` need not be a multiple of ``block_k``: the last block's loads and stores are masked.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from mqvae_jax.world.layers import LN_EPS, check_pallas_options, mlp_layers, rational_tanh


def padded(n: int) -> int:
    """Feature width ``n`` padded for Triton: a power of two, at least 16 (dot minimum)."""
    return max(16, 1 << (int(n) - 1).bit_length())


def use_fused(wm) -> bool:
    """Whether folding the mean head into the next first layers saves work at padded widths:
    ``hL (d1 + r1)`` against ``hL S + S (d1 + r1)`` multiply-adds per candidate and step."""
    hl, s = padded(wm.dyn_hidden[-1]), padded(wm.state_dim)
    f = padded(wm.dyn_hidden[0]) + padded(wm.rew_hidden[0])
    return hl * f <= hl * s + s * f


class _Spec(NamedTuple):
    """Static description of one rollout kernel (hashable: it parameterises the kernel)."""

    layout: tuple  # ((name, row, rows, cols), ...) of the packed weight buffer
    num_k: int  # K, the real number of candidates
    block_k: int
    horizon: int
    action_dim: int
    dyn_hidden: tuple
    rew_hidden: tuple
    fused: bool
    predict_delta: bool
    tanh: str
    dtype: str
    precision: object
    prefetch: bool  # issue every step's action loads before the horizon loop


def _pack(pieces):
    """``[(name, [r, c] array)]`` -> (``[rows, width]`` float32 buffer, layout tuple).

    Each piece is zero-padded to its own ``(padded(r) or 1, padded(c))`` block so the kernel
    can load it with one power-of-two static slice; vectors (``r = 1``) take one row."""
    width = max(padded(x.shape[1]) for _, x in pieces)
    rows, layout, at = [], [], 0
    for name, x in pieces:
        r = 1 if x.shape[0] == 1 else padded(x.shape[0])
        c = padded(x.shape[1])
        rows.append(jnp.pad(x.astype(jnp.float32), ((0, r - x.shape[0]), (0, width - x.shape[1]))))
        layout.append((name, at, r, c))
        at += r
    return jnp.concatenate(rows, axis=0), tuple(layout)


def _weight_pieces(wm, s0, fused: bool):
    """The world model's rollout weights as named 2-D pieces for :func:`_pack`.

    ``d``/``r`` suffixes: dynamics / reward network. First layer: ``a{j}_*`` (row ``j`` of the
    action part), LayerNorm ``g0_*``, ``be0_*``; fused: ``v0_*`` (``s0 W1s + b1``), ``m_*``,
    ``c_*`` (the folded mean head); unfused: ``s0``, ``w1s_*``, ``b0_*``, ``wmean``, ``bmean``.
    Hidden layers ``i >= 1``: ``w{i}_*``, ``b{i}_*``, ``g{i}_*``, ``be{i}_*``. Reward head: ``wr``
    (as a row), ``br``."""
    S = wm.state_dim
    dh, (wmean, bmean) = mlp_layers(wm.dyn_params, len(wm.dyn_hidden))
    rh, (wr, br) = mlp_layers(wm.rew_params, len(wm.rew_hidden))
    row = lambda v: jnp.reshape(v, (1, -1))  # noqa: E731
    s0 = jnp.asarray(s0, jnp.float32)
    pieces = []
    for tag, layers in (("d", dh), ("r", rh)):
        w1, b1, g1, be1 = layers[0]
        pieces += [(f"a{j}_{tag}", w1[S + j:S + j + 1]) for j in range(wm.action_dim)]
        pieces += [(f"g0_{tag}", row(g1)), (f"be0_{tag}", row(be1))]
        if fused:
            w1s = w1[:S]
            c = bmean @ w1s + (0.0 if wm.predict_delta else b1)  # v' = hL M + c (+ v)
            pieces += [(f"v0_{tag}", row(s0 @ w1s + b1)), (f"m_{tag}", wmean @ w1s), (f"c_{tag}", row(c))]
        else:
            pieces += [(f"w1s_{tag}", w1[:S]), (f"b0_{tag}", row(b1))]
        for i, (w, b, g, be) in enumerate(layers[1:], start=1):
            pieces += [(f"w{i}_{tag}", w), (f"b{i}_{tag}", row(b)), (f"g{i}_{tag}", row(g)),
                       (f"be{i}_{tag}", row(be))]
    pieces += [("wr", row(wr[:, 0])), ("br", row(br))]
    if not fused:
        pieces += [("s0", row(s0)), ("wmean", wmean), ("bmean", row(bmean))]
    return pieces


def _rollout_kernel(spec: _Spec, a_ref, p_ref, o_ref):
    """One block of candidates: ``a_ref [H, A, block_k]`` actions, ``p_ref`` the packed
    weights, ``o_ref [block_k]`` sums of predicted reward means over the horizon."""
    bk, A = spec.block_k, spec.action_dim
    lay = {name: (at, r, c) for name, at, r, c in spec.layout}
    cdt = jnp.dtype(spec.dtype)

    def get(name):  # one whole (padded) piece
        at, r, c = lay[name]
        return p_ref[at:at + r, :c]

    def mat(name):  # matmul operand, cast once: loaded before the horizon loop
        return get(name).astype(cdt)

    def dot(x, w):
        return jnp.dot(x.astype(cdt), w, preferred_element_type=jnp.float32, precision=spec.precision)

    if spec.tanh == "rational":
        tanh = rational_tanh
    elif spec.tanh == "approx":
        tanh = plgpu.approx_tanh
    else:
        tanh = jnp.tanh

    def ln_tanh(x, n, g, be):  # padded lanes of x are 0, so plain sums give the true moments
        mu = jnp.sum(x, axis=1, keepdims=True) * (1.0 / n)
        var = jnp.maximum(jnp.sum(x * x, axis=1, keepdims=True) * (1.0 / n) - mu * mu, 0.0)
        return tanh((x - mu) * jax.lax.rsqrt(var + LN_EPS) * g + be)

    def net(tag, hidden):
        first = [get(f"a{j}_{tag}") for j in range(A)], get(f"g0_{tag}"), get(f"be0_{tag}")
        rest = [(mat(f"w{i}_{tag}"), get(f"b{i}_{tag}"), get(f"g{i}_{tag}"), get(f"be{i}_{tag}"), n)
                for i, n in enumerate(hidden[1:], start=1)]

        def apply(pre, acts):  # pre [bk, n1]: the state's first-layer part (bias included)
            w1a, g1, be1 = first
            for j in range(A):
                pre = pre + acts[j] * w1a[j]
            h = ln_tanh(pre, hidden[0], g1, be1)
            for w, b, g, be, n in rest:
                h = ln_tanh(dot(h, w) + b, n, g, be)
            return h

        return apply

    dyn, rew = net("d", spec.dyn_hidden), net("r", spec.rew_hidden)
    wr, br = get("wr"), p_ref[lay["br"][0], 0]
    if spec.fused:
        m_d, m_r, c_d, c_r = mat("m_d"), mat("m_r"), get("c_d"), get("c_r")
        v_d = jnp.broadcast_to(get("v0_d"), (bk, lay["v0_d"][2]))
        v_r = jnp.broadcast_to(get("v0_r"), (bk, lay["v0_r"][2]))
    else:
        w1s_d, w1s_r, b0_d, b0_r = mat("w1s_d"), mat("w1s_r"), get("b0_d"), get("b0_r")
        wmean, bmean = mat("wmean"), get("bmean")
        s = jnp.broadcast_to(get("s0"), (bk, lay["s0"][2]))

    k = pl.program_id(0) * bk + jax.lax.broadcasted_iota(jnp.int32, (bk,), 0)
    valid = k < spec.num_k
    total = jnp.zeros((bk,), jnp.float32)

    def action(h, j):  # [bk, 1]; length-1 slices, not integer indices: the interpreter's
        # masked load does not take static integer indices
        a = plgpu.load(a_ref.at[pl.ds(h, 1), pl.ds(j, 1), :], mask=valid[None, None, :], other=0.0)
        return a.reshape(bk, 1)

    # The actions do not depend on the rollout: issuing all H * A loads up front overlaps
    # their latencies instead of stalling every step on its own loads.
    pre = [[action(h, j) for j in range(A)] for h in range(spec.horizon)] if spec.prefetch else None
    for h in range(spec.horizon):  # unrolled: H is small and every step is the same code
        acts = pre[h] if spec.prefetch else [action(h, j) for j in range(A)]
        if not spec.fused:
            v_d, v_r = dot(s, w1s_d) + b0_d, dot(s, w1s_r) + b0_r
        total = total + jnp.sum(rew(v_r, acts) * wr, axis=1) + br
        if h == spec.horizon - 1:  # the last step's next state is not needed
            break
        hd = dyn(v_d, acts)
        if spec.fused:
            keep = spec.predict_delta
            v_d = dot(hd, m_d) + c_d + (v_d if keep else 0.0)
            v_r = dot(hd, m_r) + c_r + (v_r if keep else 0.0)
        else:
            s = dot(hd, wmean) + bmean + (s if spec.predict_delta else 0.0)
    plgpu.store(o_ref, total, mask=valid)


def score_hak_pallas(wm, s0, actions, *, block_k: int = 64, num_warps: int = 4, fuse: bool | None = None,
                     tanh: str = "rational", dtype: str = "float32", precision=None,
                     interpret: bool | None = None, prefetch: bool = True):
    """``s0 [S]``, ``actions [H, A, K]`` -> ``[K]`` sums over the horizon of predicted reward
    means, the state following the dynamics mean (as :meth:`WorldModelFn.score_hak`).

    ``block_k`` candidates per program (a power of two >= 16; capped at ``padded(K)``),
    ``num_warps`` Triton warps per program, ``fuse`` folds the mean head into the next first
    layers (``None``: :func:`use_fused`), ``tanh`` ``"rational"`` (Eigen's form, plain FMAs),
    ``"xla"`` (``jnp.tanh``) or ``"approx"`` (PTX ``tanh.approx.f32``, GPU only), ``dtype``
    the matmul operand dtype (accumulation float32), ``precision`` that of the dots (``None``:
    the backend default, TF32 on recent NVIDIA GPUs as in XLA). ``interpret`` runs the kernel
    through the Pallas interpreter (``None``: on the CPU backend). ``prefetch`` loads every
    step's actions before the horizon loop (``False``: each step loads its own)."""
    H, A, K = actions.shape
    if A != wm.action_dim or jnp.shape(s0) != (wm.state_dim,):
        raise ValueError(f"score_hak_pallas: need s0 [{wm.state_dim}] and actions [H, {wm.action_dim}, K], "
                         f"got {jnp.shape(s0)}, {actions.shape}")
    check_pallas_options(block_k, num_warps, tanh)
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    if interpret and tanh == "approx":
        raise ValueError("tanh='approx' is PTX inline assembly: GPU only, not in interpret mode")
    fused = use_fused(wm) if fuse is None else bool(fuse)
    bk = min(block_k, padded(K))
    buf, layout = _pack(_weight_pieces(wm, s0, fused))
    spec = _Spec(layout=layout, num_k=K, block_k=bk, horizon=H, action_dim=A, dyn_hidden=tuple(wm.dyn_hidden),
                 rew_hidden=tuple(wm.rew_hidden), fused=fused, predict_delta=bool(wm.predict_delta), tanh=tanh,
                 dtype=jnp.dtype(dtype).name, precision=precision, prefetch=bool(prefetch))
    return pl.pallas_call(
        functools.partial(_rollout_kernel, spec),
        out_shape=jax.ShapeDtypeStruct((K,), jnp.float32),
        grid=(pl.cdiv(K, bk),),
        in_specs=[pl.BlockSpec((H, A, bk), lambda i: (0, 0, i)),
                  pl.BlockSpec(buf.shape, lambda i: (0, 0))],  # same weights for every program
        out_specs=pl.BlockSpec((bk,), lambda i: (i,)),
        compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=1),
        interpret=interpret,
        name="cem_rollout",
    )(actions.astype(jnp.float32), buf)
