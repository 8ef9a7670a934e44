"""Latent-space MPC policy: VAE encoder mean -> mask -> real-time CEM over the world model."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.latent import mask_indices
from mqvae_jax.core.networks import image_to_unit
from mqvae_jax.plan.cem import CEMConfig
from mqvae_jax.plan.realtime import RealtimeCEM
from mqvae_jax.world import WorldEnsemble, WorldModel, default_rollout_layout, model_fn


class LatentCEMPolicy:
    """``policy(img_uint8 [64,64,3], vec [Dv]) -> (action np [A], info)``.

    The state is the encoder mean ``E_{p(z|x)}[z]`` restricted to the world model's own mask
    (``wm.mask``; all ``|Z|`` dims when it has none), exactly as the world model was trained. Planning is
    :class:`~mqvae_jax.plan.realtime.RealtimeCEM` within ``budget_s``; encoding is not part of that
    budget (the paper's 0.56 s for stretch-reach is what is left after encoding), and is
    reported as ``info["encode_s"]``.

    ``cpu_constrained=True`` runs encoding and planning on the host CPU even when an
    accelerator is present (the paper's setting: the controller's computer, not a GPU).
    ``plan_devices`` (default 1): split each CEM iteration's candidates over the first that many
    devices of the planning backend; on a CPU those are XLA's host devices
    (``XLA_FLAGS=--xla_force_host_platform_device_count=N``), one thread each, which is how a
    plan uses more than one core (:func:`plan_devices_of`).

    ``wm`` may be a :class:`~mqvae_jax.world.ensemble.WorldEnsemble`: the plan then propagates
    the candidates through its members by ``propagation`` and penalises their disagreement by
    ``disagreement_penalty`` (:func:`mqvae_jax.world.rollout.model_fn`; both ignored for one model).
    """

    def __init__(self, vae_model, vae_params, wm: WorldModel | WorldEnsemble, cem_config: CEMConfig,
                 budget_s: float, cpu_constrained: bool = False, key=0, fuse: str = "auto",
                 propagation: str = "expectation", disagreement_penalty: float = 0.0, plan_devices: int = 1):
        if cem_config.action_dim != wm.action_dim:
            raise ValueError(f"cem_config.action_dim: {cem_config.action_dim} != world model's {wm.action_dim}")
        # The world model owns the mask it was trained with: the policy's state is exactly its input.
        latent_dim = int(vae_model.latent_dim)
        if wm.mask is not None:
            m = np.asarray(wm.mask, bool).reshape(-1)
            if m.shape[0] != latent_dim:
                raise ValueError(f"wm.mask: covers {m.shape[0]} dims but the VAE's latent has {latent_dim}")
            self._idx = mask_indices(m)
        else:
            if wm.state_dim != latent_dim:
                raise ValueError(f"wm.state_dim: {wm.state_dim} != the VAE's latent size {latent_dim} (unmasked)")
            self._idx = None
        self.device = jax.devices("cpu")[0] if cpu_constrained else None
        put = (lambda x: jax.device_put(x, self.device)) if self.device is not None else (lambda x: x)
        self.vae_model = vae_model
        self.vae_params = put(vae_params)
        self.wm = wm
        idx = None if self._idx is None else put(self._idx)

        def encode(params, img, vec):
            mean, _ = vae_model.apply(params, image_to_unit(img)[None], jnp.asarray(vec, jnp.float32)[None],
                                      method=vae_model.encode)
            s = mean[0]
            return s if idx is None else jnp.take(s, idx)

        self._encode = jax.jit(encode)
        split = plan_devices_of(plan_devices, cpu_constrained)
        # The CPU's rollout layout even on a GPU host (for the split, if any).
        layout, chunk = default_rollout_layout(wm, "cpu", split=plan_devices) if cpu_constrained else (None, None)
        rollout = model_fn(wm, fuse=fuse, layout=layout, chunk=chunk, propagation=propagation,
                           disagreement_penalty=disagreement_penalty, split=plan_devices)
        self.planner = RealtimeCEM(rollout, cem_config, budget_s, key=key,
                                   device=self.device if split is None else None, devices=split)

    def reset(self):
        """New episode: forget the warm-start solution."""
        self.planner.reset()

    def encode(self, img_uint8, vec) -> jax.Array:
        """``[S]`` masked encoder mean of one observation."""
        img = np.asarray(img_uint8)
        if img.dtype != np.uint8 or img.ndim != 3:
            raise ValueError(f"img_uint8: expected uint8 [H, W, C], got {img.dtype} {img.shape}")
        put = (lambda x: jax.device_put(x, self.device)) if self.device is not None else jnp.asarray
        return self._encode(self.vae_params, put(img), put(np.asarray(vec, np.float32)))

    def __call__(self, img_uint8, vec, iterations: int | None = None):
        """``iterations``: a fixed CEM iteration count for this step instead of the budget's
        (:meth:`~mqvae_jax.plan.realtime.RealtimeCEM.act`)."""
        t = time.perf_counter()
        s = jax.block_until_ready(self.encode(img_uint8, vec))
        encode_s = time.perf_counter() - t
        action, info = self.planner.act(s, iterations=iterations)
        info["encode_s"] = encode_s
        return action, info


def plan_devices_of(plan_devices: int, cpu_constrained: bool = False):
    """The devices a plan's candidates are split over: the first ``plan_devices`` of the CPU
    (``cpu_constrained``) or of the default backend, or None for one device. Raises ValueError
    naming ``plan_devices`` when the backend has fewer."""
    n = int(plan_devices)
    if n < 1:
        raise ValueError(f"plan_devices: must be >= 1, got {plan_devices}")
    if n == 1:
        return None
    backend = "cpu" if cpu_constrained else jax.default_backend()
    devs = jax.devices(backend)
    if len(devs) < n:
        hint = (" (a CPU shows one device unless XLA_FLAGS=--xla_force_host_platform_device_count=N is set "
                "before JAX starts)" if backend == "cpu" else "")
        raise ValueError(f"plan_devices: {n} asked, the {backend} backend has {len(devs)}{hint}")
    return devs[:n]
