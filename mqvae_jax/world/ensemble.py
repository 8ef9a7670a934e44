"""Bootstrapped ensembles of world models and the CEM rollouts over them (PETS, Chua et al. 2018).

An ensemble is ``E`` world models of one shape, each trained on its own bootstrap resample of
the training split (with replacement) from its own initialisation, all ``E`` in one compiled
program (:func:`mqvae_jax.world.training.train_world_models` with ``bootstrap=True``). It is one
pytree, :class:`WorldEnsemble` (defined in :mod:`mqvae_jax.world.pytrees`, re-exported here): a
:class:`~mqvae_jax.world.model.WorldModel` whose parameters
carry a leading ``[E]`` member axis, saved and loaded as one file by
:func:`~mqvae_jax.world.model.save_world_model` / :func:`~mqvae_jax.world.model.load_world_model`.

The planner's view (:class:`EnsembleModelFn`, from :func:`mqvae_jax.world.rollout.model_fn`) is
deterministic like the single model's (predicted means, no sampled noise); ``E`` members give
each candidate ``a_{0:H}`` from ``s_0``:

* ``propagation="expectation"`` (mbrl-lib's ``propagation_method="expectation"``: the mean of the
  members' outputs is propagated): one trajectory, ``s_{h+1} = mean_e mu_e(s_h, a_h)``, every
  member predicting from the same mean state. Member ``e``'s return is ``R_e = sum_h r_e(s_h,
  a_h)`` along it, and the propagated return is ``mean_e R_e`` (the mean of the members' rewards
  each step). Cost: ``E`` dynamics and ``E`` reward networks per step.
* ``propagation="ts_inf"`` (PETS' TS-inf with one particle per candidate): candidate ``k``
  follows member ``m(k) = k mod E`` for the whole horizon, ``s_{h+1} = mu_{m(k)}(s_h, a_h)``, and
  its return is that member's ``sum_h r_{m(k)}(s_h, a_h)``. The candidates are i.i.d. draws of
  the proposal, so the fixed assignment by position is a uniformly random one with equal counts
  per member; the elites are taken across all members. Cost: one network pair per candidate,
  as one model.

Disagreement (``disagreement_penalty = kappa > 0``): every member's reward model scores the
candidate's propagated trajectory (the mean-state one, or its member's), ``R_e = sum_h
r_e(s_h, a_h)`` for ``e = 1..E``, and the score is ``propagated return - kappa * std_e R_e``
(population std over the members). Under expectation this is exactly ``mean_e R_e - kappa *
std_e R_e``; under TS-inf the first term is the candidate's own member's return. The members'
dynamics disagreement enters through where the trajectory goes, not as a term of its own.
With ``kappa = 0`` TS-inf evaluates no other member and runs each member's fast single-model
rollout (:meth:`~mqvae_jax.world.single_rollout.WorldModelFn.score_hak`, ``vmap``-ed over the members).
"""

from __future__ import annotations

import flax.struct as struct
import jax
import jax.numpy as jnp

from mqvae_jax.world.layers import centred, layer_norm, ln_tanh_centred, ln_tanh_fk, mlp_layers, rational_tanh
from mqvae_jax.world.model import WorldModelConfig
from mqvae_jax.world.pytrees import WorldEnsemble, WorldModel  # noqa: F401 - WorldModel: importable from here as before
from mqvae_jax.world.single_rollout import WorldModelFn
from mqvae_jax.world.training import train_world_models

#: The propagation methods of :class:`EnsembleModelFn` (``evaluate.propagation``).
PROPAGATIONS = ("expectation", "ts_inf")


def stack_world_models(wms) -> WorldEnsemble:
    """One :class:`WorldEnsemble` of the models ``wms`` (same shapes, mask and settings)."""
    wms = list(wms)
    if not wms:
        raise ValueError("wms: an ensemble needs at least one member")
    shape = wms[0].replace(dyn_params=None, rew_params=None)
    for i, m in enumerate(wms[1:], 1):
        if m.replace(dyn_params=None, rew_params=None) != shape or \
                jax.tree.structure((m.dyn_params, m.rew_params)) != jax.tree.structure((wms[0].dyn_params, wms[0].rew_params)):
            raise ValueError(f"wms[{i}]: its shape, mask or settings differ from member 0's")
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *[(m.dyn_params, m.rew_params) for m in wms])
    return WorldEnsemble(stacked=wms[0].replace(dyn_params=stacked[0], rew_params=stacked[1]))


def member_keys(key, size: int) -> list:
    """The PRNG keys of an ensemble's ``size`` members: ``fold_in(key, e)``. Each draws a member's
    initialisation, minibatch order and bootstrap resample."""
    return [jax.random.fold_in(jnp.asarray(key), e) for e in range(size)]


def train_world_ensembles(train, val, cfg: WorldModelConfig, keys, size: int, *, progress: bool = True, mask=None,
                          latent_dim: int | None = None):
    """One world model per key (``size == 1``: exactly what
    :func:`~mqvae_jax.world.training.train_world_models` trains with these keys, no resample -- the
    paper's models) or one :class:`WorldEnsemble` of ``size`` members per key (member ``e`` of key
    ``k`` trained from :func:`member_keys` ``(k)[e]`` on its own bootstrap resample). Every member
    of every key is one row of one ``vmap``-ed program. Returns ``(models, histories)``: per key a
    model and its history dict (``size == 1``) or an ensemble and its members' histories."""
    if size < 1:
        raise ValueError(f"size: an ensemble needs >= 1 member, got {size}")
    keys = list(keys)
    if size == 1:
        return train_world_models(train, val, cfg, keys, progress=progress, mask=mask, latent_dim=latent_dim)
    all_keys = [mk for k in keys for mk in member_keys(k, size)]
    wms, hists = train_world_models(train, val, cfg, all_keys, progress=progress, mask=mask, latent_dim=latent_dim,
                                    bootstrap=True)
    return ([stack_world_models(wms[i * size:(i + 1) * size]) for i in range(len(keys))],
            [hists[i * size:(i + 1) * size] for i in range(len(keys))])


# --------------------------------------------------------------------------- planning


@struct.dataclass
class EnsembleModelFn:
    """The planner's model interface for an ensemble (module docstring: propagation and score).

    ``members`` is the :class:`~mqvae_jax.world.single_rollout.WorldModelFn` of the stacked model (its
    weights carry the ``[E]`` member axis; ``vmap`` over it gives each member's rollout with the
    layout options it was built with). A pytree like the single model's: new weights of the same
    shapes reuse the compiled planner; ``propagation`` and ``disagreement_penalty`` are static.
    """

    members: WorldModelFn
    propagation: str = struct.field(pytree_node=False, default="expectation")
    disagreement_penalty: float = struct.field(pytree_node=False, default=0.0)

    @property
    def size(self) -> int:
        return int(jax.tree.leaves(self.members.wm.dyn_params)[0].shape[0])

    def __call__(self, s, a):
        """``(s [S], a [A]) -> (s' [S], r [])``: the mean over the members of their predicted
        means, one step of expectation propagation."""
        s_e, r_e = jax.vmap(lambda f: f(s, a))(self.members)
        return jnp.mean(s_e, axis=0), jnp.mean(r_e, axis=0)

    def member_returns_hak(self, s0, actions):
        """``(propagated [K], per_member [E, K] or None)`` for ``actions [H, A, K]``: the propagated
        return of each candidate and every member's reward sum along its trajectory (``None``
        when TS-inf needs no disagreement). With the members' ``chunk > 0`` the candidates are
        rolled out in sequential blocks of that many, as one model's are (each block's
        activations stay in cache over the horizon)."""
        H, A, K = actions.shape
        chunk = self.members.chunk
        if chunk and K > chunk and (self.propagation == "expectation" or self.disagreement_penalty > 0):
            nc = -(-K // chunk)
            a = jnp.pad(actions, ((0, 0), (0, 0), (0, nc * chunk - K)), mode="edge")
            a = jnp.moveaxis(a.reshape(H, A, nc, chunk), 2, 0)
            inner = self.replace(members=self.members.replace(chunk=0))
            own, per_member = jax.lax.map(lambda blk: inner.member_returns_hak(s0, blk), a)  # [nc, C], [nc, E, C]
            return own.reshape(-1)[:K], jnp.moveaxis(per_member, 0, 1).reshape(per_member.shape[1], -1)[:, :K]
        if self.propagation == "expectation":
            return self._expectation(s0, actions)
        return self._ts_inf(s0, actions, with_all=self.disagreement_penalty > 0)

    def score_hak(self, s0, actions):
        """``[K]`` scores of ``actions [H, A, K]``: propagated return ``- kappa * std_e R_e``."""
        own, per_member = self.member_returns_hak(s0, actions)
        if self.disagreement_penalty == 0:
            return own
        return own - self.disagreement_penalty * jnp.std(per_member, axis=0)

    def score(self, s0, actions):
        """``s0 [S]``, ``actions [K, H, A]`` -> ``[K]`` scores (as :meth:`score_hak`)."""
        return self.score_hak(s0, jnp.transpose(actions, (1, 2, 0)))

    # Each member's forward pass in the members' hidden-state layout: ``fk`` ([features, K],
    # candidates minor: the narrow stretch-reach networks fill the vector lanes) or ``kf``, with
    # the members' tanh (the rational one by default: XLA's tanh is the slower one on the CPU).
    def _fk(self) -> bool:
        return self.members.layout == "fk"

    def _mlp(self, params, n_hidden, x):
        hidden, (w, b) = mlp_layers(params, n_hidden)
        tanh = rational_tanh if self.members.tanh == "rational" else jnp.tanh
        if self._fk():
            for w_, b_, g, be in hidden:
                x = ln_tanh_fk(w_.T @ x + b_[:, None], g, be, tanh)
            return w.T @ x + b[:, None]
        for w_, b_, g, be in hidden:
            x = tanh(layer_norm(x @ w_ + b_, g, be))
        return x @ w + b

    def _next_state(self, f, s, a):  # one member: s [S, K] (fk) or [K, S]
        wm = f.wm
        x = jnp.concatenate([s, a], axis=0 if self._fk() else -1)
        return self._mlp(wm.dyn_params, len(wm.dyn_hidden), x) + (s if wm.predict_delta else 0.0)

    def _expectation(self, s0, actions):
        """Expectation propagation with the ``E`` members as one wide network
        (:class:`_WideMembers`): every member predicts from the shared state, the members' mean
        next state is carried, and each member's reward sum is kept. The same function as
        evaluating the members one by one and averaging (to float rounding), with their first
        layers and heads as single matmuls (measured: docs/performance.md). Hidden states are
        ``[features, K]`` (the vector lanes run over the candidates) whatever the members' layout."""
        K = actions.shape[2]
        E = self.size
        wide = _WideMembers(self.members, E)
        s = jnp.broadcast_to(jnp.asarray(s0)[:, None], (wide.S, K))

        def body(s, a):  # s [S, K], the members' shared (mean) state; a [A, K]
            pre = wide.first(s, a)
            return wide.next_state(pre, s), wide.reward(pre[wide.d1:])  # r [E, K]

        s, r = jax.lax.scan(body, s, actions[:-1], unroll=self.members.unroll)  # r [H-1, E, K]
        per_member = jnp.sum(r, axis=0) + wide.rewards_at(s, actions[-1])  # [E, K]
        return jnp.mean(per_member, axis=0), per_member

    def _ts_inf(self, s0, actions, with_all: bool):
        H, A, K = actions.shape
        E = self.size
        G = -(-K // E)  # candidates per member
        a = jnp.pad(actions, ((0, 0), (0, 0), (0, G * E - K)), mode="edge")
        # candidate k = g * E + e follows member e = k mod E: group e holds its G candidates
        groups = jnp.moveaxis(a.reshape(H, A, G, E), 3, 0)  # [E, H, A, G]

        def ungroup(x):  # [..., E, G] -> [..., K] in candidate order
            return jnp.swapaxes(x, -1, -2).reshape(x.shape[:-2] + (G * E,))[..., :K]

        if not with_all:
            own = jax.vmap(lambda f, g: f.score_hak(s0, g))(self.members, groups)  # [E, G]
            return ungroup(own), None
        fk = self._fk()
        wide = _WideMembers(self.members, E)
        s0 = jnp.asarray(s0)
        S = s0.shape[0]
        s = jnp.broadcast_to(s0[None, :, None], (E, S, G)) if fk else jnp.broadcast_to(s0, (E, G, S))

        def flat(x):  # every group's rows as one batch: [E, F, G] -> [F, E*G] / [E, G, F] -> [E*G, F]
            return jnp.moveaxis(x, 0, 1).reshape(x.shape[1], E * G) if fk else x.reshape(E * G, x.shape[2])

        def body(s, a):  # s: group e's states [E, S, G] / [E, G, S]; a [E, A, G]
            a = a if fk else jnp.swapaxes(a, 1, 2)
            # every member's reward at every group's states, the reward networks as one wide one: [E', E, G]
            fs, fa = flat(s), flat(a)
            r_all = (wide.rewards_at(fs, fa) if fk else wide.rewards_at(fs.T, fa.T)).reshape(E, E, G)
            s_next = jax.vmap(self._next_state)(self.members, s, a)  # each group by its own member
            return s_next, r_all

        _, r = jax.lax.scan(body, s, jnp.moveaxis(groups, 0, 1), unroll=self.members.unroll)  # [H, E', E, G]
        per_member = jnp.sum(r, axis=0)  # [E', E, G]
        own = jnp.diagonal(per_member, axis1=0, axis2=1).T  # [E, G]: each group's own member
        return ungroup(own), ungroup(per_member)


def _block_diagonal(w):
    """``[E, n, m]`` -> the ``[E n, E m]`` block-diagonal matrix of the ``E`` blocks."""
    E, n, m = w.shape
    return jnp.einsum("eij,ef->eifj", w, jnp.eye(E, dtype=w.dtype)).reshape(E * n, E * m)


class _WideMembers:
    """The ``E`` members' stacked weights as one wide network for
    :meth:`EnsembleModelFn._expectation` (and the disagreement penalty's rewards under TS-inf),
    hidden states ``[E h, K]`` (member ``e``'s units in rows
    ``e h : (e + 1) h``, candidates minor), built once per call outside the rollout's loop:

    * first layers, dynamics and reward of every member, side by side: one ``[E (d_1 + r_1), S + A]``
      matrix, so the shared state enters every member in one product;
    * deeper layers per member, ``[E, h', h]`` batched products (a block-diagonal matrix measured
      no faster for the narrow networks and is ``E`` times the FLOPs);
    * the dynamics mean heads divided by ``E`` side by side, ``[S, E d_L]``: one product gives the
      members' mean next state; the reward heads block-diagonal, ``[E, E r_L]``: one reward a member.

    Hidden layers are centred per member (:func:`~mqvae_jax.world.layers.centred`), so each
    member's LayerNorm reduces only ``mean(x^2)`` over its own units."""

    def __init__(self, members: WorldModelFn, E: int):
        wm = members.wm
        self.E, self.S = E, wm.state_dim
        self.tanh = rational_tanh if members.tanh == "rational" else jnp.tanh
        self.delta = wm.predict_delta
        dh, (wmean, bmean) = mlp_layers(wm.dyn_params, len(wm.dyn_hidden))  # leading [E] on every array
        rh, (wr, br) = mlp_layers(wm.rew_params, len(wm.rew_hidden))
        dh, rh = jax.vmap(centred)(dh), jax.vmap(centred)(rh)
        self.d1 = E * wm.dyn_hidden[0]

        def cols(w):  # [E, n, h] -> [n, E h]: member e's units in columns e h : (e + 1) h
            return jnp.moveaxis(w, 0, 1).reshape(w.shape[1], -1)

        w1 = jnp.concatenate([cols(dh[0][0]), cols(rh[0][0])], axis=1).T  # [E (d_1 + r_1), S + A]
        self.w1s, self.w1a = w1[:, :self.S], w1[:, self.S:]
        self.b1 = jnp.concatenate([dh[0][1].reshape(-1), rh[0][1].reshape(-1)])
        self.norm_d, self.norm_r = (dh[0][2], dh[0][3]), (rh[0][2], rh[0][3])
        # every matrix transposed once here: the loop multiplies from the left
        self.deep_d = [(jnp.swapaxes(w, 1, 2), b.reshape(-1), g, be) for w, b, g, be in dh[1:]]
        self.deep_r = [(jnp.swapaxes(w, 1, 2), b.reshape(-1), g, be) for w, b, g, be in rh[1:]]
        self.wmean = wmean.reshape(-1, self.S).T / E  # [S, E d_L]: the members' mean head
        self.bmean = jnp.mean(bmean, axis=0)
        self.wr, self.br = _block_diagonal(wr).T, br.reshape(-1)  # [E, E r_L], [E]: one row a member

    def ln(self, x, g, be):
        """Each member's LayerNorm + tanh over its own units of ``x [E h, K]`` (centred)."""
        K = x.shape[-1]
        return ln_tanh_centred(x.reshape(self.E, -1, K), g, be, self.tanh, 1).reshape(-1, K)

    def first(self, s, a, rows=slice(None)):
        """First-layer pre-activations of every member, dynamics then reward, ``[E (d_1 + r_1), K]``
        (``rows`` of them only)."""
        return self.w1s[rows] @ s + self.w1a[rows] @ a + self.b1[rows, None]

    def _deep(self, x, layers):
        K = x.shape[-1]
        for w, b, g, be in layers:  # per member: [E, h', h] @ [E, h, K]
            x = self.ln(jnp.matmul(w, x.reshape(self.E, -1, K)).reshape(-1, K) + b[:, None], g, be)
        return x

    def next_state(self, pre, s):
        """The members' mean predicted next state ``[S, K]``."""
        h = self._deep(self.ln(pre[:self.d1], *self.norm_d), self.deep_d)
        return self.wmean @ h + self.bmean[:, None] + (s if self.delta else 0.0)

    def reward(self, pre_r):
        """Every member's predicted reward ``[E, K]`` from the reward rows of :meth:`first`."""
        h = self._deep(self.ln(pre_r, *self.norm_r), self.deep_r)
        return self.wr @ h + self.br[:, None]

    def rewards_at(self, s, a):
        """Every member's predicted reward ``[E, N]`` at states ``s [S, N]``, actions ``a [A, N]``
        (the reward networks alone)."""
        return self.reward(self.first(s, a, slice(self.d1, None)))
