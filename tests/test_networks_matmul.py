"""The matmul convolutions (networks.conv_impl="matmul") against flax's nn.Conv / nn.ConvTranspose.

Parameters are drawn with numpy from ``jax.eval_shape`` of ``init`` (``model.init`` compiles
one random program per layer, slow on CPU), and each implementation is compiled once: one
program gives the forward pass, the gradients and the seed-vmapped forward pass.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax.core import networks

IMG, VEC, BATCH, SEEDS = (64, 64, 3), 2, 2, 3


def _shapes(conv_impl):
    model = networks.VAE(vec_dim=VEC, conv_impl=conv_impl)
    key = jax.random.key(0)
    return jax.eval_shape(model.init, key, jnp.zeros((1,) + IMG), jnp.zeros((1, VEC)), key)


def _random_params(shapes, rng, lead=()):
    """Kernels ~ N(0, 1/fan_in); biases, LayerNorm scales and offsets away from 0 / 1."""
    def draw(path, s):
        if path[-1].key == "kernel":
            return rng.normal(0, 1 / np.sqrt(np.prod(s.shape[:-1])), lead + s.shape)
        return (1.0 if path[-1].key == "scale" else 0.0) + rng.normal(0, 0.1, lead + s.shape)

    return jax.tree_util.tree_map_with_path(lambda p, s: jnp.asarray(draw(p, s), jnp.float32), shapes)


def _assert_trees_close(a, b, rtol, atol_frac):
    """Elementwise, with the absolute tolerance relative to each leaf's largest entry."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol_frac * max(np.abs(y).max(), 1e-30),
                                   err_msg=jax.tree_util.keystr(path))


@pytest.fixture(scope="module")
def results():
    """impl -> (outputs, (param grads, image grad), seed-vmapped outputs), same inputs for both."""
    rng = np.random.default_rng(0)
    stacked = _random_params(_shapes("xla"), rng, lead=(SEEDS,))
    params = jax.tree.map(lambda x: x[0], stacked)  # seed 0 alone
    img = jnp.asarray(rng.uniform(0, 1, (BATCH,) + IMG), jnp.float32)
    vec = jnp.asarray(rng.normal(0, 1, (BATCH, VEC)), jnp.float32)
    cot = jnp.asarray(rng.normal(0, 1, (BATCH,) + IMG), jnp.float32)
    key = jax.random.key(1)
    out = {}
    for impl in networks.CONV_IMPLS:
        model = networks.VAE(vec_dim=VEC, conv_impl=impl)

        def loss(p, x):
            o = model.apply(p, x, vec, key)
            return jnp.sum(o["img_logits"] * cot) + jnp.sum(o["z_mean"]) + jnp.sum(o["vec_mean"]), o

        @jax.jit
        def run(p, ps, x):
            (_, o), g = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(p, x)
            return o, g, jax.vmap(lambda q: model.apply(q, x, vec, key))(ps)

        out[impl] = run(params, stacked, img)
    return out


@pytest.mark.parametrize("k", [3, 4])
@pytest.mark.parametrize("hw", [(8, 8), (5, 7)])
def test_conv_functions_match_flax_modules(k, hw):
    rng = np.random.default_rng(k)
    x = jnp.asarray(rng.normal(0, 1, (2,) + hw + (5,)), jnp.float32)
    kernel = jnp.asarray(rng.normal(0, 1, (k, k, 5, 6)), jnp.float32)
    for flax_cls, fn in ((nn.Conv, networks.conv_same), (nn.ConvTranspose, networks.conv_transpose_same)):
        layer = flax_cls(6, (k, k), strides=(2, 2), padding="SAME", use_bias=False)
        np.testing.assert_allclose(fn(x, kernel, 2), layer.apply({"params": {"kernel": kernel}}, x),
                                   rtol=1e-5, atol=1e-5 * k * k * 5, err_msg=flax_cls.__name__)


def test_matmul_impl_has_the_same_parameter_tree():
    xla, matmul = _shapes("xla"), _shapes("matmul")
    assert jax.tree_util.tree_structure(xla) == jax.tree_util.tree_structure(matmul)
    assert jax.tree.map(lambda s: (s.shape, s.dtype), xla) == jax.tree.map(lambda s: (s.shape, s.dtype), matmul)
    with pytest.raises(ValueError, match="conv_impl"):
        _shapes("cudnn")


def test_matmul_impl_forward_and_gradients_match_xla(results):
    """The whole VAE: encoder convs of kernels 4 and 3, decoder transposed convs of 3 and 4."""
    out = results
    _assert_trees_close(out["matmul"][0], out["xla"][0], rtol=1e-4, atol_frac=1e-5)
    _assert_trees_close(out["matmul"][1], out["xla"][1], rtol=1e-3, atol_frac=1e-4)


def test_vmapped_seeds_match_xla_and_the_unbatched_model(results):
    out = results
    vm = out["matmul"][2]
    _assert_trees_close(vm, out["xla"][2], rtol=1e-4, atol_frac=1e-5)
    _assert_trees_close(jax.tree.map(lambda x: x[0], vm), out["matmul"][0], rtol=1e-4, atol_frac=1e-5)
    # The seeds are distinct models, not one broadcast.
    assert not np.allclose(vm["img_logits"][0], vm["img_logits"][1], atol=1e-2)


def test_bfloat16_compute_keeps_float32_params_and_outputs_and_tracks_float32():
    """Mixed precision: same parameter tree (float32), hidden layers computed in bfloat16,
    every output the loss reads in float32, forward and gradients close to float32's."""
    rng = np.random.default_rng(3)
    params = _random_params(_shapes("matmul"), rng)
    img = jnp.asarray(rng.uniform(0, 1, (BATCH,) + IMG), jnp.float32)
    vec = jnp.asarray(rng.normal(0, 1, (BATCH, VEC)), jnp.float32)
    key = jax.random.key(1)
    bf = networks.VAE(vec_dim=VEC, conv_impl="matmul", dtype=jnp.bfloat16)
    f32 = networks.VAE(vec_dim=VEC, conv_impl="matmul")
    shapes_bf = jax.eval_shape(bf.init, key, jnp.zeros((1,) + IMG), jnp.zeros((1, VEC)), key)
    assert jax.tree.map(lambda s: (s.shape, s.dtype), shapes_bf) == jax.tree.map(lambda s: (s.shape, s.dtype),
                                                                                  _shapes("matmul"))

    def loss(model, p):
        o = model.apply(p, img, vec, key)
        return jnp.mean(jnp.square(jax.nn.sigmoid(o["img_logits"]) - img)) + jnp.mean(o["z_mean"] ** 2), o

    jaxpr = str(jax.make_jaxpr(lambda p: loss(bf, p))(params))
    assert "bf16" in jaxpr and "dot_general" in jaxpr
    (l_bf, o_bf), g_bf = jax.jit(jax.value_and_grad(lambda p: loss(bf, p), has_aux=True))(params)
    (l_32, o_32), g_32 = jax.jit(jax.value_and_grad(lambda p: loss(f32, p), has_aux=True))(params)
    for name in ("img_logits", "z_mean", "z_log_std", "vec_mean", "vec_log_std", "z"):
        assert o_bf[name].dtype == jnp.float32, name
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(g_bf))
    assert abs(float(l_bf) - float(l_32)) < 0.02 * abs(float(l_32))
    np.testing.assert_allclose(o_bf["img_logits"], o_32["img_logits"], atol=0.1 * np.abs(o_32["img_logits"]).max())
    flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])  # noqa: E731
    a, b = flat(g_bf), flat(g_32)
    assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99
    with pytest.raises(ValueError, match="compute_dtype"):
        networks.check_compute_dtype("float16")
