"""The stretch-reach run's VAE on posed frames (frames the data need not hold), shared by
``scripts/latent_grid_probe.py`` and ``scripts/reward_landscape.py``."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.stretch_reach.env import Z_RANGE, StretchReach
from mqvae_jax.core.networks import image_to_unit
from mqvae_jax.experiment.config import load_config
from mqvae_jax.vae.io import load_vae


def rest_arm_heights(n: int = 10) -> np.ndarray:
    """``n`` tip heights over the stretch-reach arm's range (2 cm / 3 cm inside its ends), where
    the posed-frame scripts put the tip at rest."""
    return np.linspace(Z_RANGE[0] + 0.02, Z_RANGE[1] - 0.03, n)


def posed_encoder(root, method: str):
    """A stretch-reach run's VAE looking at frames the data need not hold: ``(env, at_rest)``
    with ``env`` the run's environment (its camera) and the jitted ``at_rest(yz, target_z) ->
    (encoder mean [|Z|], state)`` of the tip at rest at ``yz`` with the object at ``target_z``
    (``scripts/latent_grid_probe.py``, ``scripts/reward_landscape.py``)."""
    root = Path(root)
    cfg = load_config(root / "config.json")
    model, params = load_vae(root / "train-vae" / method)
    env = StretchReach(**cfg.collect.env_options())

    @jax.jit
    def at_rest(yz, target_z):
        st = env._reset_at(yz, target_z, jnp.float32(env._object_x))
        mean, _ = model.apply(params, image_to_unit(st.obs["img"])[None], st.obs["vec"][None], method=model.encode)
        return mean[0], st

    return env, at_rest
