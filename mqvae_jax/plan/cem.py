"""Cross-entropy method (Botev et al.) for model predictive control, real-time version.

One CEM iteration: draw ``K`` action sequences ``a_{t:t+H}^k ~ N(mu, sigma)`` clipped to the
action bounds, roll each out through the model (``jax.lax.scan`` over the horizon,
vectorised over candidates), score ``R^k = sum_h r_{t+h}``, take the top ``ceil(nu K)`` as
elites (``lax.top_k``: no full sort) and smooth ``theta <- eta theta + (1 - eta) theta_elite``
for ``theta = [mu, sigma]``. The best sequence seen so far is kept alongside.

The model: the plug-in contract
------------------------------
``model_fn(state, action) -> (next_state, reward)`` is any pure JAX function of one state
(an array, ``[S]`` here, any fixed shape) and one action ``[A]`` (float32, within the
config's bounds), returning the next state (same shape and dtype: it is the ``scan`` carry)
and a scalar reward ``[]``. The planner maps it over the ``K`` candidates (``vmap``) and the
horizon (``scan``) and *maximises* the return ``sum_h r_h`` (a cost ``c`` is the reward ``-c``);
a NaN / inf return counts as the worst. ``s0`` is the state at the start of the plan.

It is passed to the jitted functions as a *pytree argument*, so that weights it carries are
traced rather than baked in as constants: a new model of the same shapes reuses the compiled
planner. Two ways to get that:

* :func:`mqvae_jax.world.rollout.model_fn` returns such a pytree-callable for a learned model;
* any other function: wrap its parameters as ``jax.tree_util.Partial(f, params)`` where
  ``f(params, state, action)``. A plain function (e.g. a true simulator step) also works; it
  is wrapped in ``Partial`` here and recompiles only when the function object changes.

The score hook: if ``model_fn`` has a ``score_hak(s0 [S], actions [H, A, K]) -> [K]`` (or
``score(s0 [S], actions [K, H, A]) -> [K]``) method, the planner calls it for the candidates'
returns (higher is better) instead of the generic scan; the learned world model provides a
fused rollout there. Internally candidates are ``[H, A, K]``.

Terminal value and termination: ``plan``, ``plan_and_act``, ``iterate``, ``lower_plan``,
``RealtimeCEM`` and ``BatchedCEM`` take ``terminal_fn(final_state [S]) -> value []`` (added to
the return) and ``termination_fn(state [S], action [A], next_state [S]) -> bool []`` (the
candidate's later rewards masked, no terminal value after it), both optional (``None``: the
plan without them, the same program). They run in the generic rollout: :mod:`mqvae_jax.plan.hooks`.

Keys: ``CEMState.key`` advances with every refit. :func:`sample_hak` / :func:`sample` without
a key draw with ``split(state.key)[1]``, and :func:`update` / :func:`update_hak` /
:func:`refit` return the state with ``key = split(state.key)[0]``, so a hand-written loop
``cand = sample(config, st); st = update(config, st, cand, scores)`` draws fresh noise every
iteration and is exactly :func:`iteration`'s recipe. A key given to ``sample`` is the caller's
and is used as it is (split it yourself between calls).

Static configuration (``K``, ``H``, ``nu``, ``eta``, bounds) is the hashable
:class:`CEMConfig`; the planner's mutable parameters are the :class:`CEMState` pytree.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.plan.hooks import HookedModelFn, with_hooks  # noqa: F401  (public here too)
from mqvae_jax.world.rollout import rollout_scores, scores_hak  # noqa: F401  (rollout_scores: public here too)


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """Static CEM settings (Tables A4, A5).

    ``action_low`` / ``action_high`` are scalars or length-``action_dim`` tuples.
    ``init_std`` (scalar or tuple) is the proposal's std at the start of each plan; ``None``
    gives a quarter of the action range (mbrl-lib's default). ``return_mean`` picks the
    returned sequence: the final proposal mean instead of the best candidate seen (both are
    the paper's options). ``key_impl`` is the PRNG implementation of the state's key.
    ``selection`` picks how elites are found: ``"top_k"`` (``lax.top_k``) or ``"pallas"``
    (:func:`mqvae_jax.plan.pallas_select.elite_mask`, one program and no sort, for GPUs, where
    ``top_k`` of 10,000 is a sort); both take the same elite set.
    """

    horizon: int = 10
    max_iterations: int = 10
    action_dim: int = 2
    action_low: float | tuple[float, ...] = -1.0
    action_high: float | tuple[float, ...] = 1.0
    num_candidates: int = 10_000
    elite_ratio: float = 0.01
    smoothing: float = 0.4
    init_std: float | tuple[float, ...] | None = None
    return_mean: bool = False
    key_impl: str = "threefry2x32"
    selection: str = "top_k"

    def __post_init__(self):
        self._broadcast()
        self.validate()

    def _broadcast(self):
        """The per-component tuples of the action bounds and ``init_std`` (a scalar applies to every
        component; ``init_std`` None is a quarter of the range)."""
        def vec(name, v):
            try:
                t = tuple(float(x) for x in np.broadcast_to(np.asarray(v, np.float64), (self.action_dim,)))
            except ValueError:
                raise ValueError(f"{name}: needs 1 or action_dim = {self.action_dim} values, got {v}") from None
            object.__setattr__(self, name, t)

        if self.action_dim < 1:
            raise ValueError(f"action_dim: must be >= 1, got {self.action_dim}")
        vec("action_low", self.action_low)
        vec("action_high", self.action_high)
        if self.init_std is None:
            object.__setattr__(self, "init_std", tuple((h - l) / 4.0 for l, h in zip(self.action_low, self.action_high)))
        else:
            vec("init_std", self.init_std)

    @property
    def num_elites(self) -> int:
        return max(1, math.ceil(self.elite_ratio * self.num_candidates - 1e-9))

    def validate(self) -> "CEMConfig":
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: must be >= 1, got {self.max_iterations}")
        if self.num_candidates < 2:
            raise ValueError(f"num_candidates: must be >= 2, got {self.num_candidates}")
        if not 0.0 < self.elite_ratio <= 1.0:
            raise ValueError(f"elite_ratio: must be in (0, 1], got {self.elite_ratio}")
        if not 0.0 <= self.smoothing < 1.0:
            raise ValueError(f"smoothing: eta must be in [0, 1), got {self.smoothing}")
        if any(not l < h for l, h in zip(self.action_low, self.action_high)):
            raise ValueError(f"action_low < action_high required, got {self.action_low}, {self.action_high}")
        if any(not s > 0 for s in self.init_std):
            raise ValueError(f"init_std: must be > 0, got {self.init_std}")
        if self.key_impl not in ("threefry2x32", "rbg", "unsafe_rbg"):
            raise ValueError(f"key_impl: unknown PRNG implementation {self.key_impl!r}")
        if self.selection not in ("top_k", "pallas"):
            raise ValueError(f"selection: must be 'top_k' or 'pallas', got {self.selection!r}")
        return self

    def bounds(self):
        return jnp.asarray(self.action_low, jnp.float32), jnp.asarray(self.action_high, jnp.float32)


@struct.dataclass
class CEMState:
    """Planner parameters: proposal ``mean``/``std`` ``[H, A]``, best sequence ``[H, A]`` seen
    since the last (warm) start with its score ``[]``, and the PRNG ``key``."""

    mean: jax.Array
    std: jax.Array
    best_seq: jax.Array
    best_score: jax.Array
    key: jax.Array


def _key(config: CEMConfig, key):
    if key is None:
        key = 0
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key), impl=config.key_impl)
    key = jnp.asarray(key) if not jax.dtypes.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key) else key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    # raw uint32 key data (jax.random.PRNGKey): derive a key of the configured impl from it
    return jax.random.key(jax.random.randint(jax.random.wrap_key_data(key), (), 0, 2**31 - 1), impl=config.key_impl)


def init_state(config: CEMConfig, key=None) -> CEMState:
    """Fresh proposal: mean at the centre of the bounds, std ``init_std``."""
    lo, hi = config.bounds()
    H, A = config.horizon, config.action_dim
    mean = jnp.broadcast_to((lo + hi) / 2, (H, A))
    std = jnp.broadcast_to(jnp.asarray(config.init_std, jnp.float32), (H, A))
    return CEMState(mean=mean, std=std, best_seq=mean, best_score=jnp.asarray(-jnp.inf, jnp.float32),
                    key=_key(config, key))


def sample_key(state: CEMState) -> jax.Array:
    """The key this iteration's candidates are drawn with: ``split(state.key)[1]`` (the refit
    moves ``state.key`` on to ``split(state.key)[0]``, :func:`next_key`)."""
    return jax.random.split(state.key)[1]


def next_key(state: CEMState) -> jax.Array:
    """``state.key`` after this iteration: ``split(state.key)[0]``, never :func:`sample_key`'s."""
    return jax.random.split(state.key)[0]


def sample_hak(config: CEMConfig, state: CEMState, key=None) -> jax.Array:
    """``[H, A, K]`` candidates ``clip(mean + std * eps, low, high)``, the planner's internal
    layout, drawn with ``key`` (``None``: :func:`sample_key` of the state). Candidates are
    drawn and kept candidates-minor: with ``A = 2`` minor, every elementwise op on
    ``[K, H, A]`` runs at a fraction of the vector width on CPU."""
    key = sample_key(state) if key is None else key
    lo, hi = config.bounds()
    eps = jax.random.normal(key, (config.horizon, config.action_dim, config.num_candidates), state.mean.dtype)
    return jnp.clip(state.mean[..., None] + state.std[..., None] * eps, lo[:, None], hi[:, None])


def sample(config: CEMConfig, state: CEMState, key=None) -> jax.Array:
    """``[K, H, A]`` candidates ``clip(mean + std * eps, low, high)`` (``key``: as :func:`sample_hak`)."""
    return jnp.transpose(sample_hak(config, state, key), (2, 0, 1))


def refit(config: CEMConfig, state: CEMState, elite_mean, elite_std, best_seq, best_score) -> CEMState:
    """The CEM refit, the one place it is written: ``theta <- eta theta + (1 - eta) theta_elite``
    for ``theta = [mean, std]`` (``elite_mean`` / ``elite_std [H, A]``), and the best sequence
    seen replaced by ``best_seq [H, A]`` when ``best_score`` beats the one kept. The refit ends
    an iteration, so it also moves the key on (:func:`next_key`): the next :func:`sample`
    draws fresh noise."""
    eta = config.smoothing
    better = best_score > state.best_score
    return state.replace(key=next_key(state), mean=eta * state.mean + (1 - eta) * elite_mean,
                         std=eta * state.std + (1 - eta) * elite_std,
                         best_seq=jnp.where(better, best_seq, state.best_seq),
                         best_score=jnp.where(better, best_score, state.best_score))


def _elites_top_k(config: CEMConfig, cand, scores):
    """Elite moments, best sequence and score by ``lax.top_k`` and a gather of the elites."""
    top, idx = jax.lax.top_k(scores, config.num_elites)  # partial selection, no full sort
    elites = jnp.take(cand, idx, axis=2)  # [H, A, n_elite]
    # The best is top[0] / elites[..., 0], but slicing element 0 out of top_k's results lets
    # XLA fold the slice into the selection, which then no longer matches its top-k pattern
    # and becomes a full sort of all K scores (XLA:CPU: 1.7 ms instead of 0.08 ms per
    # iteration at K = 10,000). Reductions over the whole top-k keep it a top-k.
    j = jnp.argmax(top)
    return (jnp.mean(elites, axis=2), jnp.std(elites, axis=2), jax.lax.dynamic_index_in_dim(elites, j, 2, False),
            jnp.max(top))


def _elites_masked(config: CEMConfig, cand, scores, w):
    """Elite moments from an elite mask ``w [K]`` (exactly ``num_elites`` ones): masked sums
    instead of a gather (the sort-free ``pallas`` selection)."""
    n = config.num_elites
    mean_e = jnp.sum(cand * w, axis=2) / n
    var_e = jnp.sum(jnp.square(cand - mean_e[..., None]) * w, axis=2) / n
    j = jnp.argmax(scores)  # the first of the highest, as top_k's first
    return mean_e, jnp.sqrt(var_e), jax.lax.dynamic_index_in_dim(cand, j, 2, False), jnp.max(scores)


def _finite_scores(scores):
    """``scores`` with NaN / inf as the worst score (-inf), before any elite selection."""
    return jnp.where(jnp.isfinite(scores), scores, -jnp.inf)


def update_hak(config: CEMConfig, state: CEMState, candidates, scores) -> CEMState:
    """Elite selection and :func:`refit` for ``candidates [H, A, K]`` (the planner's layout)
    and ``scores [K]`` (higher is better; NaN / inf count as the worst score).
    ``config.selection`` picks how the elites are found (``top_k``: gather of ``lax.top_k``'s
    indices; ``pallas``: the sort-free elite mask and masked sums); the key moves on as in
    :func:`refit`. (A population split over devices selects per shard first: :func:`iteration`.)"""
    scores = _finite_scores(scores)
    if config.selection == "pallas":
        # Pallas and its Triton backend (~50 ms) load only when this selection is asked for
        from mqvae_jax.plan.pallas_select import elite_mask

        moments = _elites_masked(config, candidates, scores, elite_mask(scores, config.num_elites))
    else:
        moments = _elites_top_k(config, candidates, scores)
    return refit(config, state, *moments)


def update(config: CEMConfig, state: CEMState, candidates, scores) -> CEMState:
    """Elite refit and smoothing. ``candidates [K,H,A]``, ``scores [K]`` (higher is better;
    NaN / inf count as the worst score); the key moves on as in :func:`refit`."""
    return update_hak(config, state, jnp.transpose(candidates, (1, 2, 0)), scores)


def as_pytree(model_fn):
    """A registered pytree (Partial, flax struct, ...) passes through; a bare function (a
    pytree leaf, which jit cannot take as an argument) is wrapped in ``Partial``."""
    if not callable(model_fn):
        raise TypeError(f"model_fn: expected a callable (state, action) -> (state', reward), got {type(model_fn)}")
    if jax.tree_util.all_leaves([model_fn]):
        return jax.tree_util.Partial(model_fn)
    return model_fn


def as_model(model_fn, terminal_fn=None, termination_fn=None):
    """What the jitted planner takes as its model: :func:`as_pytree` of ``model_fn``, wrapped
    with the terminal value / termination hooks when either is given
    (:func:`~mqvae_jax.plan.hooks.with_hooks`; both ``None``: the model alone, so the program
    is the one without hooks)."""
    return with_hooks(as_pytree(model_fn), terminal_fn, termination_fn)


def iteration(config: CEMConfig, model_fn, state: CEMState, s0, sharding=None) -> CEMState:
    """One CEM iteration (sample, score, :func:`update_hak`), traceable: what :func:`plan`
    loops over and the real-time driver compiles. The key: drawn with :func:`sample_key`,
    moved on to :func:`next_key` by the refit."""
    cand = sample_hak(config, state)
    if sharding is None:
        return update_hak(config, state, cand, scores_hak(model_fn, s0, cand))
    # The population split over the devices of sharding's mesh: each device draws (threefry
    # is partitionable, so the numbers are the unsharded ones), rolls out its own K / n
    # candidates and keeps its own top num_elites; those few (scores and sequences, packed
    # into one array) are the only thing gathered, in one collective per iteration. The
    # global elites are the top num_elites of the gathered ones: every global elite is among
    # its shard's top, and the shards are gathered in candidate order, so ties resolve as
    # in the one-device top_k and the refit below is the one-device one.
    elites, scores = _shard_elites(config, model_fn, s0, cand, sharding)
    return refit(config, state, *_elites_top_k(config, elites, scores))


def _shard_elites(config: CEMConfig, model_fn, s0, cand, sharding):
    """``(elites [H, A, n D], scores [n D])``: each of the ``D`` devices' top ``n =
    num_elites`` candidates of its shard of ``cand [H, A, K]`` with their scores (NaN / inf
    as the worst), gathered onto every device in shard order."""
    P_ = jax.sharding.PartitionSpec
    (axis,) = sharding.mesh.axis_names
    n, (H, A) = config.num_elites, (config.horizon, config.action_dim)

    def local(m, s, c):
        top, idx = jax.lax.top_k(_finite_scores(scores_hak(m, s, c)), n)
        packed = jnp.concatenate([jnp.take(c, idx, axis=2).reshape(H * A, n), top[None]], axis=0)
        return jax.lax.all_gather(packed, axis, axis=1, tiled=True)

    cand = jax.lax.with_sharding_constraint(cand, sharding)
    packed = jax.shard_map(local, mesh=sharding.mesh, in_specs=(P_(), P_(), P_(None, None, axis)), out_specs=P_(),
                           check_vma=False)(model_fn, s0, cand)
    return packed[:-1].reshape(H, A, -1), packed[-1]


def population_sharding(config: CEMConfig, devices) -> jax.sharding.NamedSharding | None:
    """Sharding of the ``[H, A, K]`` candidates over ``devices`` (a 1-D mesh on K), or
    ``None`` for one device. ``K`` must be a multiple of the device count."""
    devices = list(devices)
    if len(devices) <= 1:
        return None
    if config.num_candidates % len(devices):
        raise ValueError(f"num_candidates: {config.num_candidates} is not a multiple of the {len(devices)} devices "
                         "the population is split over")
    mesh = jax.sharding.Mesh(np.array(devices), ("k",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, None, "k"))


_iterate_jit = jax.jit(iteration, static_argnums=0)


def iterate(config: CEMConfig, model_fn, state: CEMState, s0, terminal_fn=None, termination_fn=None) -> CEMState:
    """One CEM iteration (sample, evaluate, refit), jit-compiled; hooks as in :func:`plan`."""
    return _iterate_jit(config, as_model(model_fn, terminal_fn, termination_fn), state, jnp.asarray(s0))


def _plan(config, model_fn, state, s0, iterations, sharding=None):
    return jax.lax.fori_loop(0, iterations, lambda i, st: iteration(config, model_fn, st, s0, sharding), state)


_plan_jit = jax.jit(_plan, static_argnums=(0, 5))


def _plan_act(config, model_fn, state, s0, iterations, sharding=None):
    state = _plan(config, model_fn, state, s0, iterations, sharding)
    return state, solution(config, state)[0]


_plan_act_jit = jax.jit(_plan_act, static_argnums=(0, 5))

# Iteration counts already on the device: putting a fresh int32 there on every call is a
# host-to-device copy (~0.3 ms on the GPU machine, against ~0.3 ms per iteration).
_COUNTS: dict[int, jax.Array] = {}


def _count(iterations: int) -> jax.Array:
    c = _COUNTS.get(iterations)
    if c is None:
        if len(_COUNTS) > 256:
            _COUNTS.clear()
        c = _COUNTS[iterations] = jax.device_put(np.int32(iterations))
    return c


def _plan_args(config, model_fn, s0, state, iterations, key, hooks):
    state = init_state(config, key) if state is None else state
    iterations = config.max_iterations if iterations is None else int(iterations)
    if iterations < 0:
        raise ValueError(f"iterations: must be >= 0, got {iterations}")
    return as_model(model_fn, *hooks), state, jnp.asarray(s0), _count(iterations)


def plan(config: CEMConfig, model_fn, s0, state: CEMState | None = None, iterations: int | None = None,
         key=None, devices=None, terminal_fn=None, termination_fn=None) -> CEMState:
    """Run ``iterations`` (default ``max_iterations``) CEM iterations in one dispatch (a
    ``fori_loop`` inside one jit; the count is a traced value, so changing it does not
    recompile) from ``state`` (``None``: :func:`init_state` of ``key``, which is then the only
    use of ``key``; to plan the next control period from a previous plan, pass
    ``warm_start(config, state)``). Read the result with :func:`solution`.

    ``devices``: split the ``K`` candidates over these devices (:func:`population_sharding`;
    ``jax.devices()`` for all); the weights, state and ``s0`` are replicated. The numbers
    are the one-device plan's up to float summation order.

    ``terminal_fn(final_state) -> value`` / ``termination_fn(state, action, next_state) ->
    bool``: optional terminal value and termination of the rollout (:mod:`mqvae_jax.plan.hooks`)."""
    m, state, s0, n = _plan_args(config, model_fn, s0, state, iterations, key, (terminal_fn, termination_fn))
    return _plan_jit(config, m, state, s0, n, split_sharding(config, devices, m))


def plan_and_act(config: CEMConfig, model_fn, s0, state: CEMState | None = None, iterations: int | None = None,
                 key=None, devices=None, terminal_fn=None, termination_fn=None) -> tuple[CEMState, np.ndarray]:
    """:func:`plan` and the first action of its :func:`solution`, as one compiled program
    and one device-to-host copy: what a controller needs per control period.
    Returns ``(state, action np [A])``; the next period passes ``warm_start(config, state)``."""
    m, state, s0, n = _plan_args(config, model_fn, s0, state, iterations, key, (terminal_fn, termination_fn))
    state, action = _plan_act_jit(config, m, state, s0, n, split_sharding(config, devices, m))
    return state, np.asarray(jax.device_get(action))


def lower_plan(config: CEMConfig, model_fn, s0, state: CEMState | None = None, iterations: int | None = None,
               key=None, devices=None, terminal_fn=None, termination_fn=None) -> jax.stages.Lowered:
    """The program :func:`plan` runs for these arguments, lowered (``.compile().as_text()``
    is its optimised HLO): how tests and benchmarks inspect what a plan compiles to."""
    m, state, s0, n = _plan_args(config, model_fn, s0, state, iterations, key, (terminal_fn, termination_fn))
    return _plan_jit.lower(config, m, state, s0, n, split_sharding(config, devices, m))


def split_sharding(config: CEMConfig, devices, model_fn=None):
    """:func:`population_sharding` of a plan of ``model_fn`` split over ``devices`` (None for
    one device), refusing the splits that would change the plan: the one-device ``pallas``
    selection, shards smaller than the elite count (each selects its own elites), and TS-inf
    with a shard size that is no multiple of the ensemble's ``E`` (each shard numbers its
    candidates from 0, and candidate k follows member k mod E)."""
    if devices is None:
        return None
    devices = list(devices)
    sh = population_sharding(config, devices)
    if sh is None:
        return None
    if config.selection == "pallas":
        raise ValueError("selection: 'pallas' is a one-device kernel; a population split over devices uses top_k")
    members = getattr(model_fn, "size", None) if getattr(model_fn, "propagation", None) == "ts_inf" else None
    shard = config.num_candidates // len(devices)
    if shard < config.num_elites:
        raise ValueError(f"num_candidates: {config.num_candidates} over {len(devices)} devices gives shards of "
                         f"{shard}, fewer than the {config.num_elites} elites each shard selects")
    if members and shard % members:
        raise ValueError(f"num_candidates: {config.num_candidates} over {len(devices)} devices gives shards of "
                         f"{shard}, no multiple of the {members} ensemble members TS-inf assigns candidates to")
    return sh


def solution(config: CEMConfig, state: CEMState) -> jax.Array:
    """``[H, A]`` planned sequence: best candidate seen, or the proposal mean if
    ``config.return_mean`` (or if no candidate has been scored yet)."""
    if config.return_mean:
        return state.mean
    return jnp.where(jnp.isfinite(state.best_score), state.best_seq, state.mean)


def warm_start(config: CEMConfig, state: CEMState) -> CEMState:
    """Shift the previous solution by one step for the next control period: ``mean`` and
    ``best_seq`` drop their first action and repeat the centre of the bounds at the end,
    ``std`` returns to ``init_std`` and ``best_score`` to ``-inf`` (the old scores were for
    the old state)."""
    lo, hi = config.bounds()
    mid = ((lo + hi) / 2)[None]

    def shift(x):
        return jnp.concatenate([x[1:], mid.astype(x.dtype)], axis=0)

    std = jnp.broadcast_to(jnp.asarray(config.init_std, jnp.float32), state.std.shape)
    return state.replace(mean=shift(state.mean), std=std, best_seq=shift(solution(config, state)),
                         best_score=jnp.full_like(state.best_score, -jnp.inf))
