"""stretch-reach: the paper's Stretch RE1 reaching task, physics in MJX, images rendered in ``jit``.

Functional, brax-style API (pure; ``jit`` and ``vmap`` over keys/states/actions)::

    env = StretchReach()
    state = env.reset(key)                 # or env.reset_with_target(key, target_z=0.3)
    state = env.step(state, action)        # action [2] in [-1, 1]: (arm y, lift z)
    img, vec = env.observation(state)      # uint8 [64, 64, 3], float32 [4] = (y, z, vy, vz)

Observation ``state.obs = {"img", "vec"}``: ``img`` uint8 [n, n, 3], n = ``image_size`` (64), RGB
0-255 from the head camera; ``vec`` float32 [4] = (y, z, vy, vz) of the fingertip in the task frame,
y the arm's extension and z the lift height in m, their velocities in m/s, bounded by
:meth:`StretchReach.vec_bounds`: y in [0.86, 1.01], z in [-0.01, 0.51] (the joint limits, 1 cm
outside the workspace), vy in [-0.1, 0.1], vz in [-0.2, 0.2] (twice the velocity servos' command
range). Action float32 [2] in [-1, 1] (see "Action mapping" below). The gymnasium view is
``mqvae/StretchReach-v0`` (:mod:`envs.stretch_reach.gym_wrapper`); docs/envs.md tabulates both.

Task (paper, section "Experiment" and Table A5): the tip of the telescoping arm moves in
the y-z plane (y in [0.87, 1.0] m, z in [0, 0.5] m); an object is placed at height ``target_z`` in
[0.15, 0.45] m and the target point is 2 cm above it. Reward ``r = -(e + 0.3 v)``, e the y-z distance
from the tip to the target point, v the tip speed; success when ``r >= -0.02``; failure after 20
control steps without success. Control at 1 Hz.

Action mapping (a design choice, see docs/stretch_reach.md): ``a`` in [-1, 1]^2 is a velocity command,
``(vy, vz) = a * (0.05, 0.1)`` m/s, held for the 1 s control step and tracked by the MJCF's velocity
servos (0.25 s time constant), so the reached velocity is part of the state. Commands that would
carry the tip past the workspace within one control step are clipped (a software limit, as on the
real robot); the MJCF's joint limits, 1 cm outside, catch the residual overshoot.

State is brax's ``brax.envs.base.State`` when brax is installed (an identical ``flax.struct``
dataclass otherwise), and :class:`StretchReach` subclasses ``brax.envs.base.Env``, so brax's
wrappers work on it (brax is optional). The step count is ``info["task_steps"]``, a key brax's
``EpisodeWrapper`` does not also increment.
"""

from __future__ import annotations

import functools
import importlib.resources
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

ENV_VERSION = "stretch_reach-1.0"
XML_PATH = str(importlib.resources.files("envs.stretch_reach") / "stretch_reach.xml")

from envs.quiet import quiet_imports

from .render import Renderer

with quiet_imports():  # MJX's "Failed to import warp" lines and jaxopt's deprecation warning (envs/quiet.py)
    import mujoco
    from mujoco import mjx

    try:  # brax is optional: the env needs only MJX
        from brax.envs.base import Env as _BraxEnv
        from brax.envs.base import State as _BraxState
    except Exception:  # pragma: no cover - depends on the installation
        _BraxEnv, _BraxState = object, None

HAS_BRAX = _BraxEnv is not object

#: ``state.info`` key of the task's own step count. Not ``"steps"``: brax's ``EpisodeWrapper``
#: adds its ``action_repeat`` to ``info["steps"]`` after every step, so sharing the key would
#: count each step twice and end wrapped episodes at half their length.
STEP_KEY = "task_steps"

# paper numbers
Y_RANGE = (0.87, 1.0)
Z_RANGE = (0.0, 0.5)
TARGET_Z_RANGE = (0.15, 0.45)
TARGET_OFFSET = 0.02
MAX_STEPS = 20
SUCCESS_REWARD = -0.02
VELOCITY_WEIGHT = 0.3

DEFAULT_OPTIONS: dict[str, Any] = {
    "target_z_range": TARGET_Z_RANGE,  # object height (its top face), metres
    "target_y": 0.935,                 # object's y, metres (middle of the workspace)
    "x_jitter": 0.01,                  # object misaligned in x by U(-j, j) m: the paper's real-world noise
    "home": (0.87, 0.0),               # (y, z) of the tip at reset
    "random_init_prob": 0.0,           # probability to start instead at a uniform random tip position
    "v_max": (0.05, 0.1),              # (y, z) speed for |a| = 1, m/s
    "control_dt": 1.0,                 # seconds per control step (1 Hz)
    "substeps": 10,                    # physics steps per control step (timestep = control_dt / substeps)
    "max_steps": MAX_STEPS,
    "image_size": 64,
    "fovy": None,                      # None: the MJCF camera's 30 deg
    # Camera realism (all off by default: the clean render). A real camera's frame is the scene's
    # radiance times an exposure gain, with per-episode lighting changes and per-frame sensor
    # noise; docs/stretch_reach.md ("Minimal realization: measurements") measures what they do
    # to the q-VAE's loss terms.
    "exposure": 1.0,                   # gain on the rendered intensity before quantisation (< 1: darker)
    "light_jitter": 0.0,               # per-episode gain factor U(1 - j, 1 + j) on top of the exposure
    "sensor_noise": 0.0,               # per-frame, per-pixel N(0, s^2) added in [0, 1] units
}


@struct.dataclass
class _State:
    """One environment's state (the fields of ``brax.envs.base.State``; that class itself is
    used when brax is installed, so brax's wrappers and training code accept it).

    pipeline_state: ``mjx.Data``.
    obs: ``{"img": uint8 [H, W, 3], "vec": float32 [4]}`` with vec = (y, z, vy, vz).
    reward: float32 [] of the last transition (0 after reset).
    done: float32 [] 1.0 once the episode has ended (success or ``max_steps``).
    metrics: ``{"distance": e, "speed": v}``.
    info: ``{"success": float32 [], "target_z": object height [], "target": (y, z) target point [2],
      "object_x": object x [], STEP_KEY: int32 [] control steps taken}``.
    """

    pipeline_state: Any
    obs: Any
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


State = _BraxState if _BraxState is not None else _State


def _check_options(opts: Mapping[str, Any]) -> dict:
    unknown = sorted(set(opts) - set(DEFAULT_OPTIONS))
    if unknown:
        raise ValueError(f"StretchReach: unknown options {unknown}; known: {sorted(DEFAULT_OPTIONS)}")
    o = {**DEFAULT_OPTIONS, **opts}
    lo, hi = o["target_z_range"]
    if not (0.0 <= lo <= hi and hi + TARGET_OFFSET <= Z_RANGE[1]):
        raise ValueError(f"target_z_range: need 0 <= lo <= hi <= {Z_RANGE[1] - TARGET_OFFSET}, got {(lo, hi)}")
    if not Y_RANGE[0] <= o["target_y"] <= Y_RANGE[1]:
        raise ValueError(f"target_y: must lie in the workspace {Y_RANGE}, got {o['target_y']}")
    hy, hz = o["home"]
    if not (Y_RANGE[0] <= hy <= Y_RANGE[1] and Z_RANGE[0] <= hz <= Z_RANGE[1]):
        raise ValueError(f"home: (y, z) must lie in y {Y_RANGE}, z {Z_RANGE}, got {o['home']}")
    if not 0.0 <= o["random_init_prob"] <= 1.0:
        raise ValueError(f"random_init_prob: must be in [0, 1], got {o['random_init_prob']}")
    if o["x_jitter"] < 0:
        raise ValueError(f"x_jitter: must be >= 0, got {o['x_jitter']}")
    if min(o["v_max"]) <= 0 or len(o["v_max"]) != 2:
        raise ValueError(f"v_max: need two positive speeds (y, z), got {o['v_max']}")
    if int(o["substeps"]) < 1 or o["control_dt"] <= 0:
        raise ValueError(f"substeps >= 1 and control_dt > 0 required, got {o['substeps']}, {o['control_dt']}")
    if not o["exposure"] > 0:
        raise ValueError(f"exposure: must be > 0, got {o['exposure']}")
    if not 0.0 <= o["light_jitter"] < 1.0:
        raise ValueError(f"light_jitter: must be in [0, 1), got {o['light_jitter']}")
    if not o["sensor_noise"] >= 0:
        raise ValueError(f"sensor_noise: must be >= 0, got {o['sensor_noise']}")
    if int(o["max_steps"]) < 1 or int(o["image_size"]) < 8:
        raise ValueError(f"max_steps >= 1 and image_size >= 8 required, got {o['max_steps']}, {o['image_size']}")
    o["target_z_range"] = (float(lo), float(hi))
    o["home"] = (float(hy), float(hz))
    o["v_max"] = tuple(float(v) for v in o["v_max"])
    o["substeps"] = int(o["substeps"])
    o["max_steps"] = int(o["max_steps"])
    o["image_size"] = int(o["image_size"])
    return o


def load_mj_model(substeps: int = 10, control_dt: float = 1.0):
    """The reduced Stretch ``mujoco.MjModel`` with ``timestep = control_dt / substeps``."""
    m = mujoco.MjModel.from_xml_path(XML_PATH)
    m.opt.timestep = control_dt / substeps
    return m


class StretchReach(_BraxEnv):
    """The stretch-reach task; see the module docstring. ``options`` override :data:`DEFAULT_OPTIONS`."""

    def __init__(self, **options):
        self.options = _check_options(options)
        o = self.options
        self.mj_model = load_mj_model(o["substeps"], o["control_dt"])
        m = self.mj_model
        self.mjx_model = mjx.put_model(m)
        self._data0 = mjx.make_data(self.mjx_model)
        self._lift_q = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "lift")])
        self._arm_q = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "arm")])
        self._lift_v = int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "lift")])
        self._arm_v = int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "arm")])
        self._act_arm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "arm")
        self._act_lift = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "lift")
        self._tip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
        obj_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._mocap = int(m.body_mocapid[obj_body])
        self._object_x = float(m.body_pos[obj_body][0])
        n = o["image_size"]
        self.renderer = Renderer(m, "head_rgb", n, n, fovy=o["fovy"])
        self._v_max = jnp.asarray(o["v_max"], jnp.float32)
        self._carry = self._velocity_carry()
        # the camera-realism options need per-episode randomness, kept in info only when on
        self._camera_on = (o["exposure"] != 1.0 or o["light_jitter"] > 0 or o["sensor_noise"] > 0)

    def _velocity_carry(self) -> np.ndarray:
        """Displacement over one control step per unit initial velocity with zero command, (y, z).

        The servo lag lets the previous velocity carry on after a new command: over a step,
        displacement = (1 - c) v_cmd + c v0 (exact for this linear servo). Measured once on the
        CPU MuJoCo model, so the software limit stays exact under any timestep or servo gains.
        """
        m = self.mj_model
        d = mujoco.MjData(m)
        d.qpos[self._arm_q], d.qpos[self._lift_q] = 0.93, 0.25
        d.qvel[self._arm_v], d.qvel[self._lift_v] = 1.0, 1.0
        q0 = d.qpos.copy()
        for _ in range(self.options["substeps"]):
            mujoco.mj_step(m, d)
        c = np.array([d.qpos[self._arm_q] - q0[self._arm_q], d.qpos[self._lift_q] - q0[self._lift_q]])
        return (c / self.options["control_dt"]).astype(np.float32)

    # --- brax Env interface ---------------------------------------------------------------------
    @property
    def observation_size(self):
        n = self.options["image_size"]
        return {"img": (n, n, 3), "vec": (4,)}

    @property
    def action_size(self) -> int:
        return 2

    def vec_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the observation vec (y, z, vy, vz): the MJCF's joint ranges for the
        positions (hard limits, 1 cm outside the workspace) and twice the velocity servos'
        command range for the velocities (a first-order servo tracking a command inside its
        ctrlrange stays inside it; the factor 2 covers transients at the joint limits)."""
        m = self.mj_model
        jid = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ("arm", "lift")}
        pos = np.array([m.jnt_range[jid["arm"]], m.jnt_range[jid["lift"]]], np.float32)
        vel = 2.0 * np.array([m.actuator_ctrlrange[self._act_arm], m.actuator_ctrlrange[self._act_lift]], np.float32)
        return (np.concatenate([pos[:, 0], vel[:, 0]]).astype(np.float32),
                np.concatenate([pos[:, 1], vel[:, 1]]).astype(np.float32))

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self):
        return self

    @property
    def dt(self) -> float:
        return self.options["control_dt"]

    # jitted entry points, compiled once per env object (``jax.jit(env.step)`` on a fresh bound method
    # would not hit the cache across calls)
    @functools.cached_property
    def jit_reset(self):
        return jax.jit(self.reset)

    @functools.cached_property
    def jit_reset_with_target(self):
        return jax.jit(self.reset_with_target)

    @functools.cached_property
    def jit_step(self):
        return jax.jit(self.step)

    # --- task -----------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> State:
        """New episode: object height ~ U(target_z_range), x jitter, home (or random) tip."""
        k_t, k_rest = jax.random.split(key)
        lo, hi = self.options["target_z_range"]
        target_z = jax.random.uniform(k_t, (), minval=lo, maxval=hi)
        return self.reset_with_target(k_rest, target_z)

    def reset_with_target(self, key: jax.Array, target_z) -> State:
        """New episode with the object's height fixed to ``target_z`` (m); the key draws the rest."""
        o = self.options
        k_x, k_init, k_y, k_z = jax.random.split(key, 4)
        k_cam = jax.random.fold_in(key, 5)  # apart from the split: the other draws stay as they were
        target_z = jnp.asarray(target_z, jnp.float32)
        x = self._object_x + jax.random.uniform(k_x, (), minval=-o["x_jitter"], maxval=o["x_jitter"])
        home = jnp.asarray(o["home"], jnp.float32)
        rand = jnp.stack([jax.random.uniform(k_y, (), minval=Y_RANGE[0], maxval=Y_RANGE[1]),
                          jax.random.uniform(k_z, (), minval=Z_RANGE[0], maxval=Z_RANGE[1])])
        use_rand = jax.random.uniform(k_init, ()) < o["random_init_prob"]
        yz = jnp.where(use_rand, rand, home)
        return self._reset_at(yz, target_z, x, k_cam)

    def _reset_at(self, yz, target_z, object_x, camera_key=None) -> State:
        d = self._data0
        qpos = d.qpos.at[self._arm_q].set(yz[0]).at[self._lift_q].set(yz[1])
        mocap = d.mocap_pos.at[self._mocap].set(jnp.stack([object_x, jnp.float32(self.options["target_y"]), target_z]))
        d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), mocap_pos=mocap, ctrl=jnp.zeros_like(d.ctrl))
        d = mjx.kinematics(self.mjx_model, d)
        target = jnp.stack([jnp.float32(self.options["target_y"]), target_z + TARGET_OFFSET])
        reward, e, v = self._reward(d, target)
        info = {"success": jnp.float32(0.0), "target_z": target_z, "target": target,
                "object_x": jnp.asarray(object_x, jnp.float32), STEP_KEY: jnp.int32(0)}
        if self._camera_on:
            k = jax.random.PRNGKey(0) if camera_key is None else camera_key
            k_gain, k_noise = jax.random.split(k)
            j = self.options["light_jitter"]
            info["camera_gain"] = self.options["exposure"] * jax.random.uniform(k_gain, (), minval=1.0 - j, maxval=1.0 + j)
            info["camera_key"] = k_noise
        return State(pipeline_state=d, obs=self._obs(d, info), reward=jnp.float32(0.0), done=jnp.float32(0.0),
                     metrics={"distance": e, "speed": v}, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One 1 s control step: velocity command from ``action`` [2] (clipped to [-1, 1])."""
        o = self.options
        d = state.pipeline_state
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        v_cmd = a * self._v_max
        yz = self._yz(d)
        v0 = self._vyz(d)
        lo = jnp.asarray([Y_RANGE[0], Z_RANGE[0]], jnp.float32)
        hi = jnp.asarray([Y_RANGE[1], Z_RANGE[1]], jnp.float32)
        # software limit: displacement over the step = dt ((1 - c) v_cmd + c v0) must stay in [lo, hi]
        c = jnp.asarray(self._carry)
        dt = o["control_dt"]
        v_lo = ((lo - yz) / dt - c * v0) / (1.0 - c)
        v_hi = ((hi - yz) / dt - c * v0) / (1.0 - c)
        v_cmd = jnp.clip(v_cmd, jnp.minimum(v_lo, v_hi), jnp.maximum(v_lo, v_hi))
        ctrl = d.ctrl.at[self._act_arm].set(v_cmd[0]).at[self._act_lift].set(v_cmd[1])
        d = d.replace(ctrl=ctrl)

        def substep(dd, _):
            return mjx.step(self.mjx_model, dd), None

        d, _ = jax.lax.scan(substep, d, None, length=o["substeps"])
        # mjx.step leaves positions-derived fields at the pre-integration pose; refresh them for the camera
        d = mjx.kinematics(self.mjx_model, d)
        reward, e, v = self._reward(d, state.info["target"])
        steps = state.info[STEP_KEY] + 1
        success = (reward >= SUCCESS_REWARD).astype(jnp.float32)
        done = jnp.maximum(success, (steps >= o["max_steps"]).astype(jnp.float32))
        info = {**state.info, "success": success, STEP_KEY: steps}
        return state.replace(pipeline_state=d, obs=self._obs(d, info), reward=reward, done=done,
                             metrics={"distance": e, "speed": v}, info=info)

    def observation(self, state: State):
        """``(img uint8 [H, W, 3], vec float32 [4])`` of a state (batched states give batched arrays)."""
        return state.obs["img"], state.obs["vec"]

    def render(self, state: State, size: int | None = None):
        """RGB frame of a state, optionally at another resolution (for pictures and videos; not jitted
        at the env size when ``size`` differs)."""
        d = state.pipeline_state
        if size is None or size == self.options["image_size"]:
            return self.renderer.render(d.geom_xpos, d.geom_xmat)
        return Renderer(self.mj_model, "head_rgb", size, size, fovy=self.options["fovy"]).render(
            d.geom_xpos, d.geom_xmat)

    # --- helpers ----------------------------------------------------------------------------------
    def _yz(self, d):
        return jnp.stack([d.qpos[self._arm_q], d.qpos[self._lift_q]])

    def _vyz(self, d):
        return jnp.stack([d.qvel[self._arm_v], d.qvel[self._lift_v]])

    def _obs(self, d, info=None):
        vec = jnp.concatenate([self._yz(d), self._vyz(d)]).astype(jnp.float32)
        if not self._camera_on:
            return {"img": self.renderer.render(d.geom_xpos, d.geom_xmat), "vec": vec}
        return {"img": self._camera_image(d, info), "vec": vec}

    def _camera_image(self, d, info):
        """The render through the camera model: gain (exposure x the episode's lighting), then
        sensor noise (a fresh draw per frame: the key is folded with the step), then 8-bit."""
        img = self.renderer.render_float(d.geom_xpos, d.geom_xmat) * info["camera_gain"]
        sigma = self.options["sensor_noise"]
        if sigma > 0:
            k = jax.random.fold_in(info["camera_key"], info[STEP_KEY])
            img = img + sigma * jax.random.normal(k, img.shape, img.dtype)
        return jnp.round(jnp.clip(img, 0.0, 1.0) * 255.0).astype(jnp.uint8)

    def _reward(self, d, target):
        e = jnp.linalg.norm(self._yz(d) - target)
        v = jnp.linalg.norm(self._vyz(d))
        return (-(e + VELOCITY_WEIGHT * v)).astype(jnp.float32), e, v

    def tip_position(self, state: State) -> jax.Array:
        """World (x, y, z) of the fingertip midpoint (the MJCF's ``tip`` site)."""
        return state.pipeline_state.site_xpos[self._tip_site]


# --- collection controller ----------------------------------------------------------------------

FEEDBACK_GAIN = 0.8        # 1/s: commanded speed per metre of error
FEEDBACK_DAMPING = 0.3     # cancels the servo lag's carry-over of the previous velocity


def feedback_action(state_or_obs, target=None, v_max=DEFAULT_OPTIONS["v_max"]) -> jax.Array:
    """The data-collection controller: velocity command toward the explicit target point.

    Args:
      state_or_obs: a :class:`State` (target read from ``info["target"]`` if ``target`` is None) or the
        arm observation vec [..., 4] = (y, z, vy, vz).
      target: target point (y, z) [..., 2]; required with a vec.
      v_max: the env's ``v_max`` option (the action scale).
    Returns:
      action [..., 2] in [-1, 1]: ``clip((K (target - p) - c v) / v_max)``.
    """
    if isinstance(state_or_obs, State):
        vec = state_or_obs.obs["vec"]
        if target is None:
            target = state_or_obs.info["target"]
    else:
        vec = jnp.asarray(state_or_obs)
        if target is None:
            raise ValueError("feedback_action: target (y, z) is required when given an observation vector")
    if vec.shape[-1] != 4:
        raise ValueError(f"feedback_action: vec must be [..., 4] = (y, z, vy, vz), got shape {vec.shape}")
    target = jnp.asarray(target, jnp.float32)
    u = FEEDBACK_GAIN * (target - vec[..., :2]) - FEEDBACK_DAMPING * vec[..., 2:]
    return jnp.clip(u / jnp.asarray(v_max, jnp.float32), -1.0, 1.0)
