"""highway-env's per-vehicle rules, vectorised, for the kinematics model (:mod:`envs.highway.kinematics`).

Lane geometry of the straight ``highway-v0`` road (:func:`lane_index`, :func:`on_road`), the
kinematic bicycle step of ``Vehicle`` (:func:`bicycle_step`, with the slip angle as its sine
and cosine: :func:`slip_of_steering`), ``IDMVehicle``'s longitudinal control (:func:`idm`
against the car :func:`leader` finds ahead) and ``ControlledVehicle``'s steering towards a lane
(:func:`steering_slip`), and the separating-axis collision test of two rectangles
(:func:`boxes_overlap`). Every function is elementwise / batched float32 JAX and reads its
constants from a :class:`~envs.highway.model_config.ModelConfig`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs.highway.model_config import ModelConfig


def _not_zero(x, eps=1e-2):
    """``x``, or ``+-eps`` where it is closer to 0 (highway-env's ``utils.not_zero``)."""
    return jnp.where(jnp.abs(x) > eps, x, jnp.where(x >= 0, eps, -eps))


def _wrap_to_pi(x):
    """An angle wrapped to ``[-pi, pi)``."""
    return jnp.mod(x + jnp.pi, 2 * jnp.pi) - jnp.pi


def lane_index(cfg: ModelConfig, y):
    """Closest lane of a straight ``highway-v0`` road (all lanes share the heading)."""
    return jnp.clip(jnp.round(y / cfg.lane_width), 0, cfg.lanes_count - 1)


def on_road(cfg: ModelConfig, x, y):
    """Whether ``(x, y)`` lies within half a lane of its lane's centre and along the road."""
    lane_y = lane_index(cfg, y) * cfg.lane_width
    return (jnp.abs(y - lane_y) <= cfg.lane_width / 2) & (x >= -cfg.length) & (x < cfg.road_length + cfg.length)


def bicycle_step(cfg: ModelConfig, x, y, heading, speed, sin_beta, cos_beta, acceleration, dt, cos_h=None, sin_h=None):
    """``Vehicle.step`` (clip_actions + kinematic bicycle), elementwise, given the slip angle
    ``beta = atan(tan(delta) / 2)`` as its sine and cosine (saves transcendentals in the planner)."""
    acceleration = jnp.where(speed > cfg.max_speed, jnp.minimum(acceleration, cfg.max_speed - speed), acceleration)
    acceleration = jnp.where(speed < cfg.min_speed, jnp.maximum(acceleration, cfg.min_speed - speed), acceleration)
    cos_h = jnp.cos(heading) if cos_h is None else cos_h
    sin_h = jnp.sin(heading) if sin_h is None else sin_h
    x = x + speed * (cos_h * cos_beta - sin_h * sin_beta) * dt    # cos(h + beta)
    y = y + speed * (sin_h * cos_beta + cos_h * sin_beta) * dt    # sin(h + beta)
    heading = heading + speed * sin_beta / (cfg.length / 2) * dt
    speed = speed + acceleration * dt
    return x, y, heading, speed


def slip_of_steering(steering):
    """``(sin beta, cos beta)`` of the slip angle ``beta = atan(tan(steering) / 2)``."""
    t = 0.5 * jnp.tan(steering)
    c = jax.lax.rsqrt(1.0 + t * t)
    return t * c, c


def idm(cfg: ModelConfig, speed, cos_h, sin_h, target_speed, delta, has_front, front_dist, front_speed, front_cos,
         front_sin):
    """``IDMVehicle.acceleration`` for one follower / leader pair (elementwise)."""
    vt = jnp.clip(target_speed, 0.0, cfg.speed_limit)
    acc = cfg.idm_comfort_acc_max * (1.0 - jnp.power(jnp.maximum(speed, 0.0) / jnp.abs(_not_zero(vt)), delta))
    ab = -cfg.idm_comfort_acc_max * cfg.idm_comfort_acc_min
    # dv = (v_ego - v_front) . direction_ego, with velocity = speed * direction (no slip)
    dv = speed - front_speed * (front_cos * cos_h + front_sin * sin_h)
    d_star = cfg.idm_distance_wanted + speed * cfg.idm_time_wanted + speed * dv / (2 * math.sqrt(ab))
    brake = cfg.idm_comfort_acc_max * jnp.square(d_star / _not_zero(front_dist))
    return jnp.where(has_front, acc - brake, acc)


def leader(cfg: ModelConfig, lane_y, s, all_x, all_y, all_valid, self_mask, *attrs):
    """Nearest car ahead (``s <= s_v``) among those within ``width/2 + 1`` m of ``lane_y``.

    ``lane_y``, ``s``: ``[M]`` (followers); ``all_*`` and ``attrs``: ``[V]``; ``self_mask``:
    ``[M, V]`` True where candidate == follower. Returns ``(has, dist, *attrs[leader])``.
    """
    in_lane = (jnp.abs(all_y[None, :] - lane_y[:, None]) <= cfg.lane_width / 2 + 1.0) & all_valid[None, :]
    in_lane &= (all_x[None, :] >= -cfg.length) & (all_x[None, :] < cfg.road_length + cfg.length)
    ahead = in_lane & (all_x[None, :] >= s[:, None]) & ~self_mask
    gap = jnp.where(ahead, all_x[None, :] - s[:, None], jnp.inf)
    j = jnp.argmin(gap, axis=1)
    dist = jnp.min(gap, axis=1)
    has = jnp.isfinite(dist)
    return (has, jnp.where(has, dist, 1.0)) + tuple(a[j] for a in attrs)


def steering_slip(cfg: ModelConfig, y, heading, speed, target_y):
    """``ControlledVehicle.steering_control`` towards a straight lane centred at ``target_y``,
    returned as the resulting slip angle's ``(sin beta, cos beta)``.

    highway-env computes ``slip = asin(...)``, ``steering = atan(2 tan(slip))`` clipped to
    +-pi/3, and the bicycle step takes ``beta = atan(tan(steering) / 2)``: that is ``slip``
    clipped to ``atan(tan(pi/3) / 2)``, so the sine is a clip and no arctan/tan is needed.
    """
    lateral_speed_command = -cfg.kp_lateral * (y - target_y)
    heading_command = jnp.arcsin(jnp.clip(lateral_speed_command / _not_zero(speed), -1, 1))
    heading_ref = jnp.clip(heading_command, -jnp.pi / 4, jnp.pi / 4)
    heading_rate_command = cfg.kp_heading * _wrap_to_pi(heading_ref - heading)
    sin_max = math.sin(math.atan(0.5 * math.tan(cfg.max_steering_angle)))
    sin_b = jnp.clip(cfg.length / 2 / _not_zero(speed) * heading_rate_command, -sin_max, sin_max)
    return sin_b, jnp.sqrt(1.0 - sin_b * sin_b)


def boxes_overlap(cfg: ModelConfig, ax, ay, ac, as_, bx, by, bc, bs, disp):
    """Separating-axis test of two ``length x width`` rectangles (a scalar, b ``[N]``), given
    the cosine/sine of their headings. ``disp``: ``[N, 2]`` displacement of a relative to b.
    Returns ``(intersecting, will_intersect)``, as ``utils.are_polygons_intersecting``."""
    l2, w2 = cfg.length / 2, cfg.width / 2
    n = bx.shape[0]
    ac_b, as_b = jnp.broadcast_to(ac, (n,)), jnp.broadcast_to(as_, (n,))
    # axes: both rectangles' edge normals, [N, 4, 2]
    axes = jnp.stack([
        jnp.stack([ac_b, as_b], -1), jnp.stack([-as_b, ac_b], -1),
        jnp.stack([bc, bs], -1), jnp.stack([-bs, bc], -1),
    ], 1)

    def interval(cx, cy, c, s):
        # a rectangle projects to centre.axis +- (l2 |dir.axis| + w2 |perp.axis|)
        centre = cx[..., None] * axes[..., 0] + cy[..., None] * axes[..., 1]
        r = l2 * jnp.abs(c[..., None] * axes[..., 0] + s[..., None] * axes[..., 1]) \
            + w2 * jnp.abs(-s[..., None] * axes[..., 0] + c[..., None] * axes[..., 1])
        return centre - r, centre + r

    min_a, max_a = interval(jnp.broadcast_to(ax, (n,)), jnp.broadcast_to(ay, (n,)), ac_b, as_b)
    min_b, max_b = interval(bx, by, bc, bs)

    def interval_distance(min_a, max_a, min_b, max_b):
        return jnp.where(min_a < min_b, min_b - max_a, min_a - max_b)

    intersecting = jnp.all(interval_distance(min_a, max_a, min_b, max_b) <= 0, axis=1)
    vp = jnp.einsum("nd,nad->na", disp, axes)
    min_a2 = jnp.where(vp < 0, min_a + vp, min_a)
    max_a2 = jnp.where(vp < 0, max_a, max_a + vp)
    will = jnp.all(interval_distance(min_a2, max_a2, min_b, max_b) <= 0, axis=1)
    return intersecting, will
