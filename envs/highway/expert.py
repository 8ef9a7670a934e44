"""The data-collecting expert: CEM on the true state under the JAX kinematics model.

Paper appendix: "CEM under the true world model with the true state (i.e. position and
velocity of each car) is utilized ... noise eps ~ N(0, I) is injected to the action from CEM
for generating various data." The expert plans with :func:`mqvae_jax.plan.cem.plan` over
:func:`envs.highway.kinematics.make_model_fn` from the simulator's true state, then adds
``noise_std * N(0, I)`` to the normalised action and clips to ``[-1, 1]``.

Unlike the evaluated controllers (the real-time CEM with a 0.1 s budget), the expert runs a
*fixed* number of iterations: collected data must not depend on how busy the machine was.
Its defaults (``K = 500``, 5 iterations, ``H = 10``, at least 10 elites) are chosen for
collection speed on a CPU; see docs/highway.md for the measured survival and cost.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.highway import kinematics, truestate
from mqvae_jax.plan import cem as planning


def cem_config(num_candidates: int = 500, horizon: int = 10, iterations: int = 5, elite_ratio: float | None = None,
               smoothing: float = 0.4, init_std: float = 0.5):
    """The expert's :class:`~mqvae_jax.plan.cem.CEMConfig` (one place for the serial and the
    batched expert): the paper's nu = 0.01 leaves too few elites at the expert's small K, so at
    least 10 are kept."""
    if iterations < 1:
        raise ValueError(f"iterations: must be >= 1, got {iterations}")
    elite_ratio = max(0.01, 10.0 / num_candidates) if elite_ratio is None else elite_ratio
    return planning.CEMConfig(
        num_candidates=int(num_candidates), horizon=int(horizon), max_iterations=int(iterations),
        elite_ratio=float(elite_ratio), smoothing=float(smoothing), init_std=float(init_std),
        action_low=-1.0, action_high=1.0, action_dim=2,
    )


def _options(cem, iterations: int, noise_std: float) -> dict:
    return {"num_candidates": cem.num_candidates, "horizon": cem.horizon, "iterations": int(iterations),
            "elite_ratio": cem.elite_ratio, "smoothing": cem.smoothing, "init_std": list(cem.init_std),
            "noise_std": float(noise_std)}


def noise_rng(seed: int) -> np.random.Generator:
    """The action-noise generator of the episode with simulator seed ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))


def noisy_action(planned: np.ndarray, rng: np.random.Generator, noise_std: float) -> np.ndarray:
    """The executed action: ``clip(planned + noise_std * N(0, I), -1, 1)`` as float32 [2]
    (one draw of ``rng`` per step, none when ``noise_std`` is 0)."""
    action = planned
    if noise_std > 0:
        action = planned + noise_std * rng.standard_normal(planned.shape)
    return np.clip(action, -1.0, 1.0).astype(np.float32)


class ExpertPolicy:
    """CEM expert over a :class:`~envs.highway.adapter.HighwayAdapter`.

    ``reset(seed=None)`` starts an episode (re-seeds the CEM key and the noise generator when
    ``seed`` is given); ``__call__(img, vec) -> (action [2] float32, info)`` ignores the
    observations and plans from the adapter's true state. ``info`` holds ``iterations``,
    ``best_score`` (planned return over the horizon) and ``planned_action`` (before noise).
    """

    def __init__(self, adapter, num_candidates: int = 500, horizon: int = 10, iterations: int = 5,
                 elite_ratio: float | None = None, smoothing: float = 0.4, init_std: float = 0.5,
                 noise_std: float = 0.0, seed: int = 0):
        if noise_std < 0:
            raise ValueError(f"noise_std: must be >= 0, got {noise_std}")
        self._planning = planning
        self.adapter = adapter
        self.cem = cem_config(num_candidates, horizon, iterations, elite_ratio, smoothing, init_std)
        self.iterations = int(iterations)
        self.noise_std = float(noise_std)
        self.model_cfg = kinematics.ModelConfig.from_env_config(adapter.config)
        self.model_fn = kinematics.make_model_fn(self.model_cfg)
        self._warm = jax.jit(planning.warm_start, static_argnums=0)
        self.seed = int(seed)
        self.reset(seed)

    def options(self) -> dict:
        """Resolved settings (recorded in the dataset's meta.json)."""
        return _options(self.cem, self.iterations, self.noise_std)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = int(seed)
        self._state = None
        self._rng = noise_rng(self.seed)
        self._key = self.seed

    def warm_up(self) -> None:
        """Compile the plan on a throw-away episode (seed 0) of the adapter, so that timing
        starts after compilation. The next episode's ``adapter.reset(seed)`` and
        ``reset(seed)`` re-seed the scene, the CEM key and the noise: the data do not change."""
        self.adapter.reset(0)
        self.reset(0)
        self.plan()

    def plan(self) -> tuple[np.ndarray, dict]:
        """Noise-free CEM action from the adapter's current true state."""
        s0 = truestate.state_vector_from_env(self.adapter.env, self.adapter.config.get("vehicles_count"))
        P = self._planning
        if self._state is None:
            state = P.init_state(self.cem, self._key)
        else:
            state = self._warm(self.cem, self._state)
        state = P.plan(self.cem, self.model_fn, s0, state=state, iterations=self.iterations)
        self._state = state
        action = np.asarray(P.solution(self.cem, state)[0], np.float32)
        return action, {"iterations": self.iterations, "best_score": float(state.best_score)}

    def __call__(self, img=None, vec=None) -> tuple[np.ndarray, dict]:
        planned, info = self.plan()
        return noisy_action(planned, self._rng, self.noise_std), {**info, "planned_action": planned}


def _plan_batch(cem, model_fn, states, s0, fresh, key_data, iterations):
    """Every slot's plan in one program: ``vmap`` over slots of (fresh start from the slot's
    key, or :func:`~mqvae_jax.plan.cem.warm_start` of its previous plan) then ``iterations``
    CEM iterations on ``s0 [B, S]``. Per slot it is the serial expert's computation, so the
    numbers are the serial ones (checked bit for bit on the CPU by the parallel-collection test)."""
    def one(state, s, is_fresh, kd):
        init = planning.init_state(cem, jax.random.wrap_key_data(kd, impl=cem.key_impl))
        warm = planning.warm_start(cem, state)
        state = jax.tree.map(lambda a, b: jnp.where(is_fresh, a, b), init, warm)
        state = planning._plan(cem, model_fn, state, s, iterations)
        return state, planning.solution(cem, state)[0]

    return jax.vmap(one)(states, s0, fresh, key_data)


_plan_batch_jit = jax.jit(_plan_batch, static_argnums=0)


class BatchedExpert:
    """The expert for ``batch`` environments (slots) at once: one jitted call plans every
    slot's step (:func:`_plan_batch`, the kinematics model ``vmap``-ed over slots).

    ``reset(slot, seed)`` starts an episode in a slot, with the serial expert's seeding (CEM
    key ``seed``, noise generator :func:`noise_rng`); ``act(s0 [B, S], active [B]) ->
    actions [B, 2]`` plans all slots and adds each active slot's noise (idle slots are planned
    too, so the program keeps one shape, and their rows are left at zero).
    """

    def __init__(self, env_config: dict, batch: int, num_candidates: int = 500, horizon: int = 10,
                 iterations: int = 5, elite_ratio: float | None = None, smoothing: float = 0.4,
                 init_std: float = 0.5, noise_std: float = 0.0):
        if batch < 1:
            raise ValueError(f"batch: must be >= 1, got {batch}")
        if noise_std < 0:
            raise ValueError(f"noise_std: must be >= 0, got {noise_std}")
        self.cem = cem_config(num_candidates, horizon, iterations, elite_ratio, smoothing, init_std)
        self.iterations = int(iterations)
        self.noise_std = float(noise_std)
        self.batch = int(batch)
        self.model_fn = kinematics.make_model_fn(kinematics.ModelConfig.from_env_config(env_config))
        one = planning.init_state(self.cem, 0)
        self._states = jax.tree.map(lambda a: jnp.stack([a] * self.batch), one)
        self._fresh = np.ones(self.batch, bool)
        self._key_data = np.zeros((self.batch,) + jax.random.key_data(one.key).shape, np.uint32)
        self._rngs: list = [None] * self.batch
        self._count = planning._count(self.iterations)
        # compile now (collection speed is measured from the first step); every slot is
        # reset() before its first episode, which overwrites what this leaves behind
        self.act(np.zeros((self.batch, truestate.state_size(env_config["vehicles_count"])), np.float32),
                 np.zeros(self.batch, bool))

    def options(self) -> dict:
        return _options(self.cem, self.iterations, self.noise_std)

    def reset(self, slot: int, seed: int) -> None:
        self._key_data[slot] = np.asarray(jax.random.key_data(jax.random.key(int(seed), impl=self.cem.key_impl)))
        self._fresh[slot] = True
        self._rngs[slot] = noise_rng(seed)

    def act(self, s0: np.ndarray, active: np.ndarray) -> np.ndarray:
        self._states, planned = _plan_batch_jit(self.cem, self.model_fn, self._states, np.asarray(s0, np.float32),
                                                self._fresh, self._key_data, self._count)
        planned = np.asarray(planned, np.float32)
        self._fresh[:] = False
        out = np.zeros((self.batch, 2), np.float32)
        for i in np.flatnonzero(active):
            out[i] = noisy_action(planned[i], self._rngs[i], self.noise_std)
        return out


class RandomPolicy:
    """Uniform random actions in ``[-1, 1]^2`` (the baseline the expert must beat)."""

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, img=None, vec=None) -> tuple[np.ndarray, dict]:
        return self._rng.uniform(-1.0, 1.0, size=2).astype(np.float32), {}
