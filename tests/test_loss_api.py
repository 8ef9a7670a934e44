"""The loss on a model of the reader's own: the README example runs as written, and the loss API's
refusals (per-class log-likelihoods by name; the image dtypes ``vae_objective`` accepts)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqvae_jax.core import losses, networks
from mqvae_jax.experiment.presets import qvae_preset

from _examples import example

#: The README's example (<= 25 lines): a tiny flax VAE of two vector classes trained with
#: ``mqvae_loss`` (log-likelihoods by class name) and t-Adam.
README_EXAMPLE = example("loss")


def test_readme_example_is_at_most_25_lines_and_its_loss_decreases():
    assert len(README_EXAMPLE.splitlines()) <= 25
    ns = {}
    exec(compile(README_EXAMPLE, "README example", "exec"), ns)
    history = ns["history"]
    assert len(history) == 500 and np.all(np.isfinite(history))
    # the last 50 steps average well below the first loss (minibatch noise comes from z only)
    assert np.mean(history[-50:]) < history[0] - 0.5 * abs(history[0]), (history[0], np.mean(history[-50:]))


def test_log_likelihoods_are_taken_by_class_name_and_wrong_names_are_refused_in_one_line():
    cfg = qvae_preset("highway", "qvae")
    lpz, lpzx = jnp.full((3,), -5.0), jnp.full((3,), 1.0)
    a = losses.mqvae_loss({"vec": jnp.full((3,), -2.0), "img": jnp.full((3,), -3.0)}, lpz, lpzx, cfg)
    b = losses.mqvae_loss({"img": jnp.full((3,), -3.0), "vec": jnp.full((3,), -2.0)}, lpz, lpzx, cfg)
    np.testing.assert_array_equal(a, b)  # a mapping has no order to get wrong
    swapped = losses.mqvae_loss({"vec": jnp.full((3,), -3.0), "img": jnp.full((3,), -2.0)}, lpz, lpzx, cfg)
    assert not np.allclose(a, swapped)  # and the names do matter
    with pytest.raises(TypeError, match=r"log_px: must map each class name of class_names \('vec', 'img'\)") as e:
        losses.mqvae_terms([jnp.zeros(3), jnp.zeros(3)], lpz, lpzx, cfg)  # a sequence could silently mismatch
    assert len(str(e.value).splitlines()) == 1
    with pytest.raises(ValueError, match=r"log_px: missing classes \['img'\], unknown classes \['image'\]; "
                                         r"expected class_names \('vec', 'img'\)") as e:
        losses.mqvae_loss({"vec": jnp.zeros(3), "image": jnp.zeros(3)}, lpz, lpzx, cfg)
    assert len(str(e.value).splitlines()) == 1
    with pytest.raises(ValueError, match=r"missing classes \[\], unknown classes \['extra'\]"):
        losses.beta_vae_loss({"vec": jnp.zeros(3), "img": jnp.zeros(3), "extra": jnp.zeros(3)}, lpz, lpzx, cfg)


def test_image_to_unit_scales_uint8_keeps_unit_floats_and_refuses_other_dtypes():
    u8 = np.array([[0, 51, 255]], np.uint8)
    np.testing.assert_allclose(networks.image_to_unit(u8), [[0.0, 0.2, 1.0]], rtol=1e-6)
    unit = np.array([[0.0, 0.2, 1.0]], np.float32)
    np.testing.assert_array_equal(networks.image_to_unit(unit), unit)  # not divided by 255 again
    with pytest.raises(TypeError, match=r"img: dtype int32 is not an image dtype; pass uint8 .* or float in \[0, 1\]"):
        networks.image_to_unit(u8.astype(np.int32))


def test_vae_objective_gives_the_same_loss_for_a_uint8_image_and_the_same_image_in_unit_floats():
    model = networks.VAE(latent_dim=2, vec_dim=2, conv_impl="matmul")
    cfg = qvae_preset("highway", "qvae")
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    vec = rng.normal(size=(2, 2)).astype(np.float32)
    key = jax.random.key(0)
    params = jax.jit(model.init)(key, jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 2)), key)
    f = jax.jit(functools.partial(losses.vae_objective, model=model, config=cfg))
    loss_u8, _ = f(params, {"img": img, "vec": vec}, key)
    loss_f, _ = f(params, {"img": img.astype(np.float32) / 255.0, "vec": vec}, key)
    np.testing.assert_allclose(loss_f, loss_u8, rtol=1e-4)  # float32 rounding of the two divisions only
    loss_twice, _ = f(params, {"img": img.astype(np.float32) / 255.0**2, "vec": vec}, key)
    assert abs(float(loss_twice) - float(loss_u8)) > 1e-2 * abs(float(loss_u8))  # what dividing again would give
    with pytest.raises(TypeError, match=r"img: dtype int16"):
        losses.vae_objective(params, {"img": img.astype(np.int16), "vec": vec}, key, model=model, config=cfg)
