"""The simulator's true state in numpy: the flat state layout, reading it from highway-env,
and the ego's situation recorded in datasets. No JAX here: worker processes that only step
the simulator import this module (:mod:`envs.highway.vector`), not the JAX model.

Flat state ``[S]``, ``S = 7 + 9 N`` (the layout :mod:`envs.highway.kinematics` plans on):
:data:`EGO_FIELDS`, then each of :data:`CAR_FIELDS` for the ``N`` other cars; flags as 0/1.
"""

from __future__ import annotations

import numpy as np

EGO_FIELDS = ("ego_x", "ego_y", "ego_heading", "ego_speed", "ego_crashed", "impact", "done")
CAR_FIELDS = ("x", "y", "heading", "speed", "target_y", "target_speed", "delta", "crashed", "valid")


def state_size(num_vehicles: int) -> int:
    """Length ``S = 7 + 9 N`` of the flat state vector."""
    return len(EGO_FIELDS) + len(CAR_FIELDS) * int(num_vehicles)


def read_env(env, num_vehicles: int | None):
    """The true state of a highway-env ``HighwayEnv`` as numpy: ``(ego [7] float64, cars [9, N]
    float64)`` in the order of :data:`EGO_FIELDS` / :data:`CAR_FIELDS` (flags as 0/1)."""
    env = getattr(env, "unwrapped", env)
    ego = env.vehicle
    others = [v for v in env.road.vehicles if v is not ego]
    n = len(others) if num_vehicles is None else int(num_vehicles)
    if len(others) > n:
        raise ValueError(f"num_vehicles: the road has {len(others)} other cars, more than num_vehicles={n}")
    f = np.zeros((9, n), np.float64)
    f[0] = -1e4  # padding: far behind everything, never a leader, never in collision range
    for i, v in enumerate(others):
        tli = getattr(v, "target_lane_index", None) or v.lane_index
        target_lane = env.road.network.get_lane(tli)
        f[:, i] = (
            v.position[0], v.position[1], v.heading, v.speed,
            float(target_lane.position(0.0, 0.0)[1]), float(getattr(v, "target_speed", v.speed)),
            float(getattr(v, "DELTA", 4.0)), float(bool(v.crashed)), 1.0,
        )
    impact = ego.impact is not None
    ended = bool(ego.crashed) or (bool(env.config.get("offroad_terminal", False)) and not bool(ego.on_road))
    e = np.array([ego.position[0], ego.position[1], ego.heading, ego.speed, float(bool(ego.crashed)),
                  float(impact), float(ended)], np.float64)
    return e, f


def state_vector_from_env(env, num_vehicles: int | None = None) -> np.ndarray:
    """The flat true state, float32 ``[S]``: the same bits as
    ``kinematics.to_vector(kinematics.state_from_env(env, num_vehicles))`` (float64 -> float32
    rounds to nearest in both), without JAX."""
    e, f = read_env(env, num_vehicles)
    return np.concatenate([e, f.reshape(-1)]).astype(np.float32)


# --------------------------------------------------------------------------------------
# the ego's situation, for datasets (``state`` / ``next_state``)
# --------------------------------------------------------------------------------------
#: Gap [m] reported when a lane holds no car in that direction within this distance (or the
#: lane does not exist); the relative speed is then :data:`REL_SPEED_FILL`.
GAP_FILL = 100.0
REL_SPEED_FILL = 0.0
_NEIGHBOURS = tuple((lane, side) for lane in ("same", "left", "right") for side in ("ahead", "behind"))
#: Names of :func:`ego_features`' columns (a dataset's ``state_names``).
STATE_NAMES = ("ego_speed", "ego_heading", "ego_lane_offset") + tuple(
    f"{q}_{side}_{lane}" for lane, side in _NEIGHBOURS for q in ("gap", "rel_speed"))


def ego_features(state_vec, lanes_count: int = 4, lane_width: float = 4.0) -> np.ndarray:
    """The ego's situation from flat true states ``[..., S]`` (the module's layout): float32
    ``[..., 15]``, columns :data:`STATE_NAMES`.

    * ``ego_speed`` [m/s], ``ego_heading`` [rad], ``ego_lane_offset`` = ``y`` minus the centre of
      the closest lane [m] (beyond +-2 m once off the road).
    * For the ego's lane (``same``), the lane of index - 1 (``left``, towards lane 0) and + 1
      (``right``): the nearest valid car ``ahead`` (``x >= ego_x``) and ``behind``
      (``x < ego_x``), as the centre-to-centre gap along x [m] (>= 0) and its forward speed
      minus the ego's, ``v cos(h)`` [m/s] (> 0: pulling away ahead / closing in behind is < 0).
      A car is in the lane whose centre is closest to its ``y``. No such car within
      :data:`GAP_FILL` m, or no such lane: gap :data:`GAP_FILL`, relative speed
      :data:`REL_SPEED_FILL`.
    """
    v = np.asarray(state_vec, np.float64)
    n, rem = divmod(v.shape[-1] - len(EGO_FIELDS), len(CAR_FIELDS))
    if rem or n < 0:
        raise ValueError(f"state: last dimension must be 7 + 9 N, got {v.shape[-1]}")
    base = len(EGO_FIELDS)
    car = {k: v[..., base + i * n: base + (i + 1) * n] for i, k in enumerate(CAR_FIELDS)}
    ex, ey, eh, es = (v[..., i] for i in range(4))

    def lane_of(y):
        return np.clip(np.round(y / lane_width), 0, lanes_count - 1)

    ego_lane = lane_of(ey)
    car_lane = lane_of(car["y"])
    fwd = car["speed"] * np.cos(car["heading"])
    ego_fwd = es * np.cos(eh)
    valid = car["valid"] > 0.5
    dx = car["x"] - ex[..., None]
    cols = [es, eh, ey - ego_lane * lane_width]
    for lane, side in _NEIGHBOURS:
        target = ego_lane + {"same": 0, "left": -1, "right": 1}[lane]
        sel = valid & (car_lane == target[..., None])
        gap = np.where(sel & (dx >= 0), dx, np.inf) if side == "ahead" else np.where(sel & (dx < 0), -dx, np.inf)
        if n:
            j = np.argmin(gap, axis=-1)[..., None]
            g = np.take_along_axis(gap, j, -1)[..., 0]
            rel = np.take_along_axis(fwd, j, -1)[..., 0] - ego_fwd
        else:
            g, rel = np.full(ex.shape, np.inf), np.zeros(ex.shape)
        found = g <= GAP_FILL
        cols += [np.where(found, g, GAP_FILL), np.where(found, rel, REL_SPEED_FILL)]
    return np.stack(cols, -1).astype(np.float32)
