"""Pallas horizon-rollout kernel (interpret mode on the CPU) against the XLA rollouts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax.plan import cem as P
from mqvae_jax import world as W
from mqvae_jax.world.pallas_rollout import padded, score_hak_pallas

K = 300  # not a multiple of any block size: the last block is partial


def _world_model(S, dyn, rew, predict_delta=False, seed=0):
    cfg = W.WorldModelConfig(dyn_hidden=dyn, rew_hidden=rew, predict_delta=predict_delta)
    wm = W.init_world_model(S, 2, cfg, jax.random.PRNGKey(seed))
    # Perturb every leaf (LayerNorm affines included) so nothing passes by symmetry.
    rng = np.random.default_rng(seed)
    leaves, tdef = jax.tree.flatten(wm)
    return jax.tree.unflatten(tdef, [x + 0.1 * rng.normal(size=x.shape).astype(np.float32) for x in leaves])


def _inputs(S, H, seed=1):
    s0 = jnp.asarray(np.random.default_rng(seed).normal(size=S).astype(np.float32))
    cand = jax.random.uniform(jax.random.PRNGKey(seed), (H, 2, K), minval=-1, maxval=1)
    return s0, cand


def _close(x, ref, rtol=1e-4):
    np.testing.assert_allclose(np.asarray(x), np.asarray(ref), rtol=rtol, atol=rtol * float(np.max(np.abs(ref))))


@jax.jit
def _score(m, s0, cand):
    return m.score_hak(s0, cand)


@pytest.mark.parametrize("S, dyn, rew, H, predict_delta, fuse", [
    (50, (50, 50), (20, 10), 4, False, "auto"),  # simulation size (fused at padded widths)
    (6, (10, 10), (10, 10), 5, False, "auto"),  # experiment size
    (6, (10, 10), (10, 10), 5, True, "auto"),
    (6, (10, 10), (10, 10), 5, True, "no"),
    (5, (12,), (7, 5, 3), 4, False, "auto"),  # one / three hidden layers
])
def test_pallas_scores_equal_xla_and_step_by_step(S, dyn, rew, H, predict_delta, fuse):
    wm = _world_model(S, dyn, rew, predict_delta)
    s0, cand = _inputs(S, H)
    xla = _score(W.model_fn(wm), s0, cand)
    step = jax.jit(W.generic_scores_hak)(W.model_fn(wm), s0, cand)
    pallas = _score(W.model_fn(wm, impl="pallas", fuse=fuse), s0, cand)
    assert pallas.shape == (K,)
    _close(xla, step)
    _close(pallas, step)


def test_block_size_and_bfloat16_operands():
    wm = _world_model(6, (10, 10), (10, 10))
    s0, cand = _inputs(6, 5)
    ref = _score(W.model_fn(wm), s0, cand)
    f16 = jax.jit(lambda m, s, a: score_hak_pallas(m, s, a, block_k=16))
    _close(f16(wm, s0, cand), ref)  # 19 programs
    _close(f16(wm, s0, cand[:, :, :10]), ref[:10])  # one partial block
    # bfloat16 operands (float32 accumulation): ~3 significant digits per layer
    bf16 = jax.jit(lambda m, s, a: score_hak_pallas(m, s, a, dtype="bfloat16"))
    _close(bf16(wm, s0, cand), ref, rtol=3e-2)


def test_plan_with_pallas_rollout_matches_default():
    wm = _world_model(6, (10, 10), (10, 10), seed=2)
    s0, _ = _inputs(6, 5, seed=3)
    cfg = P.CEMConfig(horizon=5, max_iterations=3, num_candidates=K)
    sols = [P.solution(cfg, P.plan(cfg, W.model_fn(wm, **kw), s0, key=0)) for kw in ({}, {"impl": "pallas"})]
    np.testing.assert_allclose(sols[1], sols[0], atol=1e-5)


def test_options_are_validated():
    wm = _world_model(6, (10, 10), (10, 10))
    s0, cand = _inputs(6, 5)
    assert [padded(n) for n in (1, 16, 17, 50, 64, 70)] == [16, 16, 32, 64, 64, 128]
    with pytest.raises(ValueError, match="block_k"):
        W.model_fn(wm, impl="pallas", block_k=48)
    with pytest.raises(ValueError, match="tanh"):
        W.model_fn(wm, tanh="approx")  # the GPU's tanh.approx exists only in the kernel
    with pytest.raises(ValueError, match="impl"):
        W.model_fn(wm, impl="triton")
    with pytest.raises(ValueError, match="interpret"):
        score_hak_pallas(wm, s0, cand, tanh="approx", interpret=True)
    with pytest.raises(ValueError, match="s0"):
        score_hak_pallas(wm, s0[:5], cand)
