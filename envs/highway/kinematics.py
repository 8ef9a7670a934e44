"""A pure-JAX model of highway-env's kinematics on the true state (the expert's world model).

The paper collects its highway data with "CEM under the true world model with the true
state". This module is that world model, written for highway-env 1.12's straight
``highway-v0`` road (``lanes_count`` lanes of width 4 m along +x, lane ``i`` centred at
``y = 4 i``, 10 km long, speed limit 30 m/s):

* **Ego** (highway-env ``Vehicle``, kinematic bicycle with slip angle): with steering
  ``delta`` and acceleration ``a``, ``beta = atan(tan(delta) / 2)``,
  ``p += v [cos(h + beta), sin(h + beta)] dt``, ``h += v sin(beta) / (L / 2) dt``,
  ``v += a dt``, with ``a`` limited so that ``v`` stays in ``[-40, 40]`` m/s.
* **Other cars** (highway-env ``IDMVehicle``): IDM longitudinal control against the nearest
  car ahead in their lane (and in their target lane while changing lanes, taking the
  smaller acceleration), and the cascaded lateral-position / heading controller that
  steers them to the centre of their *target* lane, then the same bicycle step. A crashed
  car brakes to a stop with zero steering.
* **Collision**: separating-axis test of the ego's 5 m x 2 m rectangle against each car,
  as highway-env does after every frame: overlapping now -> crashed now; overlapping once
  displaced by the relative velocity times ``dt`` -> crashed at the next frame (highway-env's
  "impact").
* **Reward** (``HighwayEnv._reward`` with default weights): ``-1`` collision, ``0.1`` times
  the lane index over ``lanes_count - 1``, ``0.4`` times the forward speed mapped from
  ``[20, 30]`` m/s to ``[0, 1]`` (clipped); normalised from ``[-1, 0.5]`` to ``[0, 1]``
  and multiplied by "on road". An episode ends on a crash or off-road; rewards after the
  end are zero, so the planner's score counts survival.

Not modelled (see docs/highway.md for the measured effect): MOBIL lane-change *decisions*
(a car's target lane stays what it was when the state was read; lane changes already under
way are followed), collisions between two other cars, and the small position jump
highway-env applies at an impact.

Everything is float32 and pure: ``step(config, state, action) -> (state, reward)`` is
jit/vmap-able; :func:`make_model_fn` closes over the static config for the CEM planner. This
module owns the state, one frame of the whole road, the reward and the model's interfaces
(flat vectors, rollouts, the check against highway-env); the per-vehicle rules it applies
(bicycle step, IDM, steering control, collision test) are :mod:`envs.highway.vehicles`, and the
constants both read, :class:`ModelConfig`, are :mod:`envs.highway.model_config` (re-exported here).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.highway.model_config import ModelConfig
from envs.highway.truestate import CAR_FIELDS as _CAR_FIELDS
from envs.highway.truestate import EGO_FIELDS as _EGO_FIELDS
from envs.highway.truestate import read_env, state_size  # noqa: F401 - state_size: part of the model's API
from envs.highway.vehicles import (
    bicycle_step, boxes_overlap, idm, lane_index, leader, on_road, slip_of_steering, steering_slip,
)


@struct.dataclass
class TrueState:
    """Positions and velocities of every car (a pytree; leading batch axes allowed).

    Ego fields are scalars, other-car fields are ``[N]`` (N = ``vehicles_count``).
    ``impact``: highway-env has registered a future collision that marks the ego crashed at
    the next frame. ``done``: the episode has ended (crash or off-road).
    """

    ego_x: jax.Array
    ego_y: jax.Array
    ego_heading: jax.Array
    ego_speed: jax.Array
    ego_crashed: jax.Array      # bool
    impact: jax.Array           # bool
    done: jax.Array             # bool
    x: jax.Array                # [N]
    y: jax.Array
    heading: jax.Array
    speed: jax.Array
    target_y: jax.Array         # centre of the target lane [m]
    target_speed: jax.Array
    delta: jax.Array            # IDM velocity exponent (randomised per car)
    crashed: jax.Array          # bool [N]
    valid: jax.Array            # bool [N]; padding slots are inert

    @property
    def ego_position(self) -> jax.Array:
        return jnp.stack([self.ego_x, self.ego_y], -1)

    @property
    def positions(self) -> jax.Array:
        """``[..., N, 2]`` positions of the other cars."""
        return jnp.stack([self.x, self.y], -1)

    @property
    def ego_velocity(self) -> jax.Array:
        """``(vx, vy)`` as highway-env reports it: speed along the heading (no slip angle)."""
        return jnp.stack([self.ego_speed * jnp.cos(self.ego_heading), self.ego_speed * jnp.sin(self.ego_heading)], -1)


def state_from_env(env, num_vehicles: int | None = None) -> TrueState:
    """Read the true state of a highway-env ``HighwayEnv`` (unwrapped or gymnasium-wrapped).

    Args:
        env: the simulator; ``env.vehicle`` is the ego, the other ``env.road.vehicles`` (in
            road order) become the ``N`` slots.
        num_vehicles: pad (inert, far behind) or refuse to truncate to this many slots; default
            ``len(road.vehicles) - 1``.
    """
    e, f = read_env(env, num_vehicles)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return TrueState(
        ego_x=f32(e[0]), ego_y=f32(e[1]), ego_heading=f32(e[2]), ego_speed=f32(e[3]),
        ego_crashed=jnp.asarray(e[4] > 0.5), impact=jnp.asarray(e[5] > 0.5), done=jnp.asarray(e[6] > 0.5),
        x=f32(f[0]), y=f32(f[1]), heading=f32(f[2]), speed=f32(f[3]), target_y=f32(f[4]),
        target_speed=f32(f[5]), delta=f32(f[6]), crashed=jnp.asarray(f[7] > 0.5), valid=jnp.asarray(f[8] > 0.5),
    )


# --------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------
def _frame(cfg: ModelConfig, state: TrueState, ego_sin_beta, ego_cos_beta, acceleration) -> TrueState:
    """One physics frame: every car decides (road.act), then all step, then collisions."""
    s = state
    n = s.x.shape[0]
    ech, esh = jnp.cos(s.ego_heading), jnp.sin(s.ego_heading)
    och, osh = jnp.cos(s.heading), jnp.sin(s.heading)
    # all cars, ego first (road.vehicles order): [V = N + 1]
    cat = lambda e, o: jnp.concatenate([e[None], o])  # noqa: E731
    all_x, all_y, all_speed = cat(s.ego_x, s.x), cat(s.ego_y, s.y), cat(s.ego_speed, s.speed)
    all_cos, all_sin = cat(ech, och), cat(esh, osh)
    all_valid = jnp.concatenate([jnp.ones((1,), bool), s.valid])
    self_mask = jnp.eye(n, n + 1, k=1, dtype=bool)

    # IDM: lateral control towards the target lane, longitudinal against the leader(s)
    cur_lane_y = lane_index(cfg, s.y) * cfg.lane_width
    sin_b, cos_b = steering_slip(cfg, s.y, s.heading, s.speed, s.target_y)
    lead = (all_x, all_y, all_valid, self_mask, all_speed, all_cos, all_sin)
    acc_o = idm(cfg, s.speed, och, osh, s.target_speed, s.delta, *leader(cfg, cur_lane_y, s.x, *lead))
    acc_tgt = idm(cfg, s.speed, och, osh, s.target_speed, s.delta, *leader(cfg, s.target_y, s.x, *lead))
    changing = jnp.abs(cur_lane_y - s.target_y) > 1e-3
    acc_o = jnp.clip(jnp.where(changing, jnp.minimum(acc_o, acc_tgt), acc_o), -cfg.idm_acc_max, cfg.idm_acc_max)
    # a crashed car brakes to a halt, wheels straight (Vehicle.clip_actions)
    stopped = s.crashed | ~s.valid
    sin_b, cos_b = jnp.where(stopped, 0.0, sin_b), jnp.where(stopped, 1.0, cos_b)
    acc_o = jnp.where(s.crashed, -s.speed, jnp.where(s.valid, acc_o, 0.0))

    ego_sin_beta = jnp.where(s.ego_crashed, 0.0, ego_sin_beta)
    ego_cos_beta = jnp.where(s.ego_crashed, 1.0, ego_cos_beta)
    acceleration = jnp.where(s.ego_crashed, -s.ego_speed, acceleration)

    ex, ey, eh, ev = bicycle_step(cfg, s.ego_x, s.ego_y, s.ego_heading, s.ego_speed, ego_sin_beta, ego_cos_beta,
                                  acceleration, cfg.dt, ech, esh)
    ox, oy, oh, ov = bicycle_step(cfg, s.x, s.y, s.heading, s.speed, sin_b, cos_b, acc_o, cfg.dt, och, osh)
    ego_crashed = s.ego_crashed | s.impact  # a registered impact lands during this frame's step

    # RoadObject.handle_collisions(ego, other, dt): bounding-circle pre-check, then SAT
    ech2, esh2, och2, osh2 = jnp.cos(eh), jnp.sin(eh), jnp.cos(oh), jnp.sin(oh)
    diag = math.hypot(cfg.length, cfg.width)
    near = jnp.hypot(ox - ex, oy - ey) <= diag + ev * cfg.dt
    disp = jnp.stack([ev * ech2 - ov * och2, ev * esh2 - ov * osh2], -1) * cfg.dt
    inter, will = boxes_overlap(cfg, ex, ey, ech2, esh2, ox, oy, och2, osh2, disp)
    inter &= near & s.valid
    will &= near & s.valid
    hit_now = jnp.any(inter)
    # a predicted overlap ("impact") marks the ego crashed at the next frame; for the other car
    # it is not tracked, since the ego's crash ends the episode anyway
    impact = jnp.any(will)
    crashed_o = s.crashed | inter
    return s.replace(
        ego_x=ex, ego_y=ey, ego_heading=eh, ego_speed=ev,
        ego_crashed=ego_crashed | hit_now, impact=impact,
        x=ox, y=oy, heading=oh, speed=ov, crashed=crashed_o,
    )


def reward_and_done(cfg: ModelConfig, state: TrueState):
    """``HighwayEnv._reward`` and ``_is_terminated`` of a state (after a step)."""
    lane = lane_index(cfg, state.ego_y)
    right = lane / max(cfg.lanes_count - 1, 1)
    fwd = state.ego_speed * jnp.cos(state.ego_heading)
    lo, hi = cfg.reward_speed_range
    speed_r = jnp.clip((fwd - lo) / (hi - lo), 0.0, 1.0)
    crashed = state.ego_crashed.astype(jnp.float32)
    r = cfg.collision_reward * crashed + cfg.right_lane_reward * right + cfg.high_speed_reward * speed_r
    if cfg.normalize_reward:
        lo_r, hi_r = cfg.collision_reward, cfg.high_speed_reward + cfg.right_lane_reward
        r = (r - lo_r) / (hi_r - lo_r)
    road = on_road(cfg, state.ego_x, state.ego_y)
    r = r * road.astype(jnp.float32)
    done = state.ego_crashed | (~road if cfg.offroad_terminal else False)
    return r, done


def step(cfg: ModelConfig, state: TrueState, action) -> tuple[TrueState, jax.Array]:
    """One 0.1 s control step with a normalised action ``[acceleration, steering]`` in ``[-1, 1]``.

    Returns ``(next_state, reward)``; after the episode has ended the reward is 0.
    """
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    a_lo, a_hi = cfg.acceleration_range
    s_lo, s_hi = cfg.steering_range
    acceleration = a_lo + (action[0] + 1.0) * 0.5 * (a_hi - a_lo)
    steering = s_lo + (action[1] + 1.0) * 0.5 * (s_hi - s_lo)
    sin_beta, cos_beta = slip_of_steering(steering)

    def body(st, _):
        return _frame(cfg, st, sin_beta, cos_beta, acceleration), None

    nxt, _ = jax.lax.scan(body, state, None, length=cfg.frames)
    r, done = reward_and_done(cfg, nxt)
    r = jnp.where(state.done, 0.0, r)
    return nxt.replace(done=state.done | done), r


_BOOL_FIELDS = ("ego_crashed", "impact", "done", "crashed", "valid")


def to_vector(state: TrueState) -> jax.Array:
    """Flatten to float32 ``[..., S]`` (flags as 0/1): the planner takes array states."""
    ego = [jnp.asarray(getattr(state, k), jnp.float32)[..., None] for k in _EGO_FIELDS]
    cars = [jnp.asarray(getattr(state, k), jnp.float32) for k in _CAR_FIELDS]
    return jnp.concatenate(ego + cars, axis=-1)


def from_vector(vec) -> TrueState:
    """Inverse of :func:`to_vector` for ``[..., S]`` with ``S = 7 + 9 N``."""
    vec = jnp.asarray(vec, jnp.float32)
    S = vec.shape[-1]
    n, rem = divmod(S - len(_EGO_FIELDS), len(_CAR_FIELDS))
    if rem or n < 0:
        raise ValueError(f"state: last dimension must be 7 + 9 N, got {S}")
    out = {}
    for i, k in enumerate(_EGO_FIELDS):
        out[k] = vec[..., i]
    base = len(_EGO_FIELDS)
    for i, k in enumerate(_CAR_FIELDS):
        out[k] = vec[..., base + i * n: base + (i + 1) * n]
    for k in _BOOL_FIELDS:
        out[k] = out[k] > 0.5
    return TrueState(**out)


@struct.dataclass
class KinematicsModel:
    """The model as the CEM planner's ``model_fn``: a pytree (no array leaves; the config is
    static) callable as ``(state [S], action [2]) -> (next_state [S], reward [])`` on flat
    states (:mod:`mqvae_jax.plan.cem` takes array states), with a fused ``score`` that
    unpacks the state once instead of at every step of the horizon."""

    cfg: ModelConfig = struct.field(pytree_node=False)

    def __call__(self, state_vec, action):
        nxt, r = step(self.cfg, from_vector(state_vec), action)
        return to_vector(nxt), r

    def score(self, s0, candidates):
        """``s0 [S]``, ``candidates [K, H, 2]`` -> ``[K]`` sums of rewards over the horizon."""
        st = from_vector(s0)

        def one(actions):
            def body(carry, a):
                nxt, r = step(self.cfg, carry, a)
                return nxt, r

            _, r = jax.lax.scan(body, st, actions)
            return jnp.sum(r)

        return jax.vmap(one)(candidates)


def make_model_fn(cfg: ModelConfig) -> KinematicsModel:
    """The planner's ``model_fn`` for this config (see :class:`KinematicsModel`)."""
    return KinematicsModel(cfg)


def rollout(cfg: ModelConfig, state: TrueState, actions) -> tuple[TrueState, jax.Array]:
    """Apply ``actions [T, 2]``; return the stacked states ``[T, ...]`` and rewards ``[T]``."""
    def body(st, a):
        nxt, r = step(cfg, st, a)
        return nxt, (nxt, r)

    _, (states, rewards) = jax.lax.scan(body, state, jnp.asarray(actions, jnp.float32))
    return states, rewards


# --------------------------------------------------------------------------------------
# validation against highway-env
# --------------------------------------------------------------------------------------
def validate_against_env(adapter, seed: int = 0, steps: int = 40, horizon: int = 10, action_seed: int = 0,
                         action_scale: float = 0.3) -> dict:
    """Position errors of the model against highway-env's own step.

    Drives one episode of ``adapter`` (a :class:`~envs.highway.adapter.HighwayAdapter`) with
    random actions ``U(-action_scale, action_scale)^2`` for up to ``steps`` steps, reading the
    true state every step. From every state it predicts 1 and ``horizon`` steps ahead with
    the real actions and measures the Euclidean position error [m] of the ego and of every
    other car. Cars whose target lane changed inside a window (a new MOBIL decision, which the
    model does not predict) are reported separately.

    Returns a dict of ``ego_1``, ``ego_h``, ``others_1``, ``others_h`` (each ``{"max", "mean"}``),
    ``others_1_lane_keeping`` / ``others_h_lane_keeping`` (same, excluding cars with a new lane
    decision), ``mobil_fraction`` (share of car-windows with one), ``windows`` (number of
    ``horizon``-step windows) and ``reward_1_max_abs_error`` (model vs env one-step reward,
    every step including the last).
    """
    cfg = ModelConfig.from_env_config(adapter.config)
    rng = np.random.default_rng(action_seed)
    adapter.reset(seed)
    states, actions, env_rewards = [adapter.true_state()], [], []
    for _ in range(steps):
        a = rng.uniform(-action_scale, action_scale, size=2).astype(np.float32)
        _, r, term, trunc, _ = adapter.step(a)
        actions.append(a)
        env_rewards.append(r)
        states.append(adapter.true_state())
        if term or trunc:
            break
    actions = np.stack(actions)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    roll = jax.jit(lambda st, acts: rollout(cfg, st, acts)[0])

    def errors(k):
        """Errors of k-step predictions from every start t with t + k <= T."""
        e_ego, e_oth, new_lane = [], [], []
        for t in range(len(actions) - k + 1):
            s0 = jax.tree.map(lambda a: a[t], stacked)
            pred = jax.tree.map(lambda a: a[-1], roll(s0, actions[t: t + k]))
            true = jax.tree.map(lambda a: a[t + k], stacked)
            if bool(true.done) or bool(pred.done):
                continue  # an impact shifts positions the model does not reproduce
            e_ego.append(float(jnp.linalg.norm(pred.ego_position - true.ego_position)))
            valid = np.asarray(true.valid)
            e = np.linalg.norm(np.asarray(pred.positions - true.positions), axis=-1)[valid]
            tgt = np.asarray(stacked.target_y[t: t + k + 1])[:, valid]
            e_oth.append(e)
            new_lane.append(np.any(np.abs(tgt - tgt[0]) > 1e-3, axis=0))
        if not e_ego:
            raise RuntimeError(f"validate_against_env: no {k}-step window without a crash (seed {seed})")
        e_oth, new_lane = np.concatenate(e_oth), np.concatenate(new_lane)
        keep = e_oth[~new_lane] if (~new_lane).any() else np.zeros(1)
        stat = lambda a: {"max": float(np.max(a)), "mean": float(np.mean(a))}  # noqa: E731
        return stat(e_ego), stat(e_oth), stat(keep), float(new_lane.mean()), len(e_ego)

    one_step = jax.jit(lambda st, a: step(cfg, st, a))
    rew_err = [abs(float(one_step(jax.tree.map(lambda a: a[t], stacked), actions[t])[1]) - env_rewards[t])
               for t in range(len(actions))]
    ego1, oth1, oth1k, _, _ = errors(1)
    egoh, othh, othhk, mobil, windows = errors(horizon)
    return {
        "seed": seed, "steps": int(len(actions)), "horizon": horizon, "windows": windows,
        "ego_1": ego1, "others_1": oth1, "others_1_lane_keeping": oth1k,
        "ego_h": egoh, "others_h": othh, "others_h_lane_keeping": othhk, "mobil_fraction": mobil,
        "reward_1_max_abs_error": float(np.max(rew_err)),
    }
