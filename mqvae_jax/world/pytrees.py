"""The world model and an ensemble of them as pytrees: :class:`WorldModel` and :class:`WorldEnsemble`.

Every other world module passes these around: the model's file and likelihood
(:mod:`mqvae_jax.world.model`, which saves and loads either), its training
(:mod:`mqvae_jax.world.training`), the rollouts (:mod:`mqvae_jax.world.single_rollout`,
:mod:`mqvae_jax.world.rollout`) and the ensembles' training and propagation
(:mod:`mqvae_jax.world.ensemble`). They live here, below all of those, so that each imports
them without importing another; :mod:`mqvae_jax.world.model` and :mod:`mqvae_jax.world.ensemble`
re-export them.
"""

from __future__ import annotations

from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp

from mqvae_jax.core.networks import GaussianMLP


@struct.dataclass
class WorldModel:
    """Trained world model. ``dyn_params`` / ``rew_params`` are flax variable dicts of
    :class:`GaussianMLP`; everything else is static (part of the pytree structure).

    ``mask`` is the ``[|Z|]`` bool mask (as a tuple) the state was built with, or ``None``
    when the state is all ``|Z|`` = ``latent_dim`` dimensions.
    """

    dyn_params: Any
    rew_params: Any
    state_dim: int = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)
    latent_dim: int = struct.field(pytree_node=False)
    dyn_hidden: tuple = struct.field(pytree_node=False)
    rew_hidden: tuple = struct.field(pytree_node=False)
    mask: tuple | None = struct.field(pytree_node=False, default=None)
    predict_delta: bool = struct.field(pytree_node=False, default=False)
    min_log_std: float = struct.field(pytree_node=False, default=-7.0)
    max_log_std: float = struct.field(pytree_node=False, default=2.0)

    @property
    def dyn_net(self) -> GaussianMLP:
        return GaussianMLP(hidden=self.dyn_hidden, out_dim=self.state_dim)

    @property
    def rew_net(self) -> GaussianMLP:
        return GaussianMLP(hidden=self.rew_hidden, out_dim=1)

    def _bound(self, log_std):
        # Soft clamp (PETS-style): keeps gradients alive at both bounds.
        hi, lo = self.max_log_std, self.min_log_std
        log_std = hi - jax.nn.softplus(hi - log_std)
        return lo + jax.nn.softplus(log_std - lo)

    def dynamics(self, s, a):
        """``(s [..., S], a [..., A]) -> (mean [..., S], log_std [..., S])`` of ``p(s'|s,a)``."""
        mean, log_std = self.dyn_net.apply(self.dyn_params, jnp.concatenate([s, a], axis=-1))
        if self.predict_delta:
            mean = mean + s
        return mean, self._bound(log_std)

    def reward(self, s, a):
        """``(s [..., S], a [..., A]) -> (mean [...], log_std [...])`` of ``p(r|s,a)``."""
        mean, log_std = self.rew_net.apply(self.rew_params, jnp.concatenate([s, a], axis=-1))
        return mean[..., 0], self._bound(log_std[..., 0])


@struct.dataclass
class WorldEnsemble:
    """``E`` world models of one shape as one pytree: ``stacked`` is a
    :class:`~mqvae_jax.world.model.WorldModel` whose every parameter has a leading ``[E]``
    member axis (its static fields, the mask included, are the members' own)."""

    stacked: WorldModel

    @property
    def size(self) -> int:
        """``E``, the number of members (static: read from the parameters' shape)."""
        return int(jax.tree.leaves(self.stacked.dyn_params)[0].shape[0])

    def member(self, i: int) -> WorldModel:
        """Member ``i`` as a single :class:`~mqvae_jax.world.model.WorldModel`."""
        if not 0 <= i < self.size:
            raise IndexError(f"member: index {i} out of range for an ensemble of {self.size}")
        return self.stacked.replace(dyn_params=jax.tree.map(lambda x: x[i], self.stacked.dyn_params),
                                    rew_params=jax.tree.map(lambda x: x[i], self.stacked.rew_params))

    def members(self) -> list[WorldModel]:
        return [self.member(i) for i in range(self.size)]

    def dynamics(self, s, a):
        """``(mean [E, ..., S], log_std [E, ..., S])`` of every member's ``p(s'|s,a)``."""
        return jax.vmap(lambda m: m.dynamics(s, a))(self.stacked)

    def reward(self, s, a):
        """``(mean [E, ...], log_std [E, ...])`` of every member's ``p(r|s,a)``."""
        return jax.vmap(lambda m: m.reward(s, a))(self.stacked)


# The members' shared static fields, read through the ensemble as through one of its models
# (the policy and the rollout layout rule ask an ensemble what they ask a model).
for _name in ("state_dim", "action_dim", "latent_dim", "dyn_hidden", "rew_hidden", "mask", "predict_delta",
              "min_log_std", "max_log_std"):
    setattr(WorldEnsemble, _name, property(lambda self, _n=_name: getattr(self.stacked, _n),
                                           doc=f"The members' ``{_name}``."))
