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
import numpy as np

from envs.highway import kinematics


class ExpertPolicy:
    """CEM expert over a :class:`~envs.highway.adapter.HighwayAdapter`.

    ``reset(seed=None)`` starts an episode (re-seeds the CEM key and the noise generator when
    ``seed`` is given); ``__call__(img, vec) -> (action [2] float32, info)`` ignores the
    observations and plans from ``adapter.true_state()``. ``info`` holds ``iterations``,
    ``best_score`` (planned return over the horizon) and ``planned_action`` (before noise).
    """

    def __init__(self, adapter, num_candidates: int = 500, horizon: int = 10, iterations: int = 5,
                 elite_ratio: float | None = None, smoothing: float = 0.4, init_std: float = 0.5,
                 noise_std: float = 0.0, seed: int = 0):
        from mqvae_jax.plan import cem as planning

        if iterations < 1:
            raise ValueError(f"iterations: must be >= 1, got {iterations}")
        if noise_std < 0:
            raise ValueError(f"noise_std: must be >= 0, got {noise_std}")
        self._planning = planning
        self.adapter = adapter
        # the paper's nu = 0.01 leaves too few elites at the expert's small K; keep >= 10
        elite_ratio = max(0.01, 10.0 / num_candidates) if elite_ratio is None else elite_ratio
        self.cem = planning.CEMConfig(
            num_candidates=int(num_candidates), horizon=int(horizon), max_iterations=int(iterations),
            elite_ratio=float(elite_ratio), smoothing=float(smoothing), init_std=float(init_std),
            action_low=-1.0, action_high=1.0, action_dim=2,
        )
        self.iterations = int(iterations)
        self.noise_std = float(noise_std)
        self.model_cfg = kinematics.ModelConfig.from_env_config(adapter.config)
        self.model_fn = kinematics.make_model_fn(self.model_cfg)
        self._warm = jax.jit(planning.warm_start, static_argnums=0)
        self.seed = int(seed)
        self.reset(seed)

    def options(self) -> dict:
        """Resolved settings (recorded in the dataset's meta.json)."""
        c = self.cem
        return {"num_candidates": c.num_candidates, "horizon": c.horizon, "iterations": self.iterations,
                "elite_ratio": c.elite_ratio, "smoothing": c.smoothing, "init_std": list(c.init_std),
                "noise_std": self.noise_std}

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = int(seed)
        self._state = None
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED]))
        self._key = self.seed

    def plan(self) -> tuple[np.ndarray, dict]:
        """Noise-free CEM action from the adapter's current true state."""
        s0 = kinematics.to_vector(self.adapter.true_state())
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
        action = planned
        if self.noise_std > 0:
            action = planned + self.noise_std * self._rng.standard_normal(planned.shape)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        return action, {**info, "planned_action": planned}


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
