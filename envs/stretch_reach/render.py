"""Camera images inside ``jit``: one ray per pixel, analytic ray-primitive intersection.

Nothing here needs an OpenGL context: a frame is a pure function of the geoms' poses, so it
``jit``s, ``vmap``s and runs on the accelerator with the physics. Supported geoms are planes,
boxes and spheres (the reduced Stretch MJCF uses only these); any other type is refused at
construction with the geom's name.

Geoms on the world body never move, so their depth and shaded colour are computed once per
camera (the *background*); each frame intersects only the moving geoms (on bodies with joints
or mocap bodies) and keeps whichever is nearer per pixel. Shading is ambient + one directional
light + a headlight term, from the geoms' ``rgba``.

Conventions follow MuJoCo's cameras: the camera looks along its local -z, x is image right,
y is image up, ``fovy`` is the vertical field of view; image row 0 is the top.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_PLANE, _SPHERE, _BOX = 0, 2, 6  # mujoco.mjtGeom values
_SUPPORTED = {_PLANE: "plane", _SPHERE: "sphere", _BOX: "box"}
_FAR = 1e6


class Camera(NamedTuple):
    """Pinhole camera: ``pos`` [3], ``mat`` [3, 3] (columns = camera x, y, z axes in world), ``fovy`` degrees."""

    pos: np.ndarray
    mat: np.ndarray
    fovy: float
    height: int
    width: int


class GeomGroup(NamedTuple):
    """Static description of the geoms of one primitive type (arrays over the group's G geoms)."""

    ids: np.ndarray      # [G] int, MuJoCo geom ids
    size: np.ndarray     # [G, 3]
    rgb: np.ndarray      # [G, 3] in [0, 1]


def camera_from_model(mj_model, name: str, height: int, width: int, fovy: float | None = None) -> Camera:
    """The named camera's world pose, read with MuJoCo's own forward kinematics (CPU, once).

    Only cameras fixed to the world body are accepted: the image pipeline treats the camera as
    a constant of the scene.
    """
    cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        raise ValueError(f"camera: no camera named {name!r} in the model")
    if mj_model.cam_bodyid[cid] != 0:
        raise ValueError(f"camera {name!r}: must be attached to the world body (static) for the analytic renderer")
    if height <= 0 or width <= 0:
        raise ValueError(f"camera: height and width must be positive, got {height}x{width}")
    d = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, d)
    fovy = float(mj_model.cam_fovy[cid] if fovy is None else fovy)
    if not 0.0 < fovy < 180.0:
        raise ValueError(f"camera: fovy must be in (0, 180) degrees, got {fovy}")
    return Camera(np.array(d.cam_xpos[cid], np.float64), np.array(d.cam_xmat[cid], np.float64).reshape(3, 3),
                  fovy, int(height), int(width))


def pixel_rays(cam: Camera) -> np.ndarray:
    """World-frame unit ray directions through each pixel centre, [H*W, 3] in row-major order."""
    t = np.tan(np.deg2rad(cam.fovy) / 2.0)
    aspect = cam.width / cam.height
    u = ((np.arange(cam.width) + 0.5) / cam.width * 2.0 - 1.0) * t * aspect
    v = (1.0 - (np.arange(cam.height) + 0.5) / cam.height * 2.0) * t
    uu, vv = np.meshgrid(u, v)  # [H, W]
    d_cam = np.stack([uu, vv, -np.ones_like(uu)], -1).reshape(-1, 3)
    d = d_cam @ cam.mat.T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(cam: Camera, points) -> jnp.ndarray:
    """Pixel coordinates (row, col), continuous, of world points [..., 3]; pixel centres are at k + 0.5.

    Points behind the camera give non-finite values.
    """
    p = (jnp.asarray(points) - cam.pos) @ jnp.asarray(cam.mat)  # camera-frame coordinates
    t = np.tan(np.deg2rad(cam.fovy) / 2.0)
    aspect = cam.width / cam.height
    x = p[..., 0] / (-p[..., 2]) / (t * aspect)
    y = p[..., 1] / (-p[..., 2]) / t
    col = (x + 1.0) / 2.0 * cam.width
    row = (1.0 - y) / 2.0 * cam.height
    z_ok = p[..., 2] < 0
    return jnp.stack([jnp.where(z_ok, row, jnp.nan), jnp.where(z_ok, col, jnp.nan)], -1)


# --- ray-primitive intersection --------------------------------------------------------------------
# Layout: geoms first, pixels last ([G, P] and [G, 3, P]) so the per-pixel work vectorises; a trailing
# axis of 3 would not.

def _safe(d):
    return jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)


def _local_dirs(xmat, rays_t):
    """Ray directions in each geom's frame: xmat [G, 3, 3], rays_t [3, P] -> [G, 3, P]."""
    return jnp.einsum("gji,jp->gip", xmat, rays_t)


def _box_hits(o, d, inv, size, to_light_local):
    """Boxes: entry distance [G, P] (FAR: miss), n.light [G, P] and -n.ray [G, P] of the entry face.

    o: ray origin in the geom frames [G, 3]; d, inv: local directions and inverses [G, 3, P];
    to_light_local: direction to the light in each geom frame [G, 3].
    """
    tn = tf = lam = head = None
    for a in range(3):
        t1 = (-size[:, a] - o[:, a])[:, None] * inv[:, a]
        t2 = (size[:, a] - o[:, a])[:, None] * inv[:, a]
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        # entry face normal = -sign(d_a) e_a: n.light = -sign(d_a) l_a, -n.ray = |d_a|
        lam_a = -jnp.sign(d[:, a]) * to_light_local[:, a:a + 1]
        head_a = jnp.abs(d[:, a])
        if tn is None:
            tn, tf, lam, head = lo, hi, lam_a, head_a
        else:
            newer = lo > tn
            lam = jnp.where(newer, lam_a, lam)
            head = jnp.where(newer, head_a, head)
            tn, tf = jnp.maximum(tn, lo), jnp.minimum(tf, hi)
    return jnp.where((tf >= tn) & (tn > 0), tn, _FAR), lam, head


def _sphere_hits(orig, rays_t, xpos, radius, to_light):
    oc = orig[None, :] - xpos                      # [G, 3]
    b = oc @ rays_t                                # [G, P]
    c = jnp.sum(oc * oc, -1) - radius ** 2
    disc = b * b - c[:, None]
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    t = jnp.where((disc >= 0) & (t > 0), t, _FAR)
    # n = (oc + t ray) / r
    r = radius[:, None]
    lam = ((oc @ to_light)[:, None] + t * (to_light @ rays_t)[None]) / r
    head = -(b + t) / r
    return t, lam, head


def _plane_hits(o, d, inv, size, to_light_local):
    t = -o[:, 2:3] * inv[:, 2]
    x = o[:, 0:1] + t * d[:, 0]
    y = o[:, 1:2] + t * d[:, 1]
    inside = ((size[:, 0:1] <= 0) | (jnp.abs(x) <= size[:, 0:1])) & ((size[:, 1:2] <= 0) | (jnp.abs(y) <= size[:, 1:2]))
    t = jnp.where((t > 0) & inside, t, _FAR)
    lam = jnp.broadcast_to(to_light_local[:, 2:3], t.shape)
    return t, lam, jnp.abs(d[:, 2])


def _nearest(groups, orig, rays_t, xpos, xmat, to_light, fixed_dirs=None):
    """Nearest hit over all groups, per pixel: depth [P], geom id [P], n.light [P], -n.ray [P], rgb [P, 3].

    fixed_dirs: per group, precomputed (local dirs, inverses) [G, 3, P] for geoms whose orientation
    never changes; None computes them from ``xmat``.
    """
    ts, lams, heads, ids_all, rgbs = [], [], [], [], []
    for i, (gtype, g) in enumerate(groups):
        ids = np.asarray(g.ids)
        gp, gm = xpos[ids], xmat[ids]
        size = jnp.asarray(g.size, rays_t.dtype)
        if gtype == _SPHERE:
            t, lam, head = _sphere_hits(orig, rays_t, gp, size[:, 0], to_light)
        else:
            o = jnp.einsum("gji,gj->gi", gm, orig[None, :] - gp)
            if fixed_dirs is not None and fixed_dirs[i] is not None:
                d, inv = fixed_dirs[i]
            else:
                d = _local_dirs(gm, rays_t)
                inv = 1.0 / _safe(d)
            l_loc = jnp.einsum("gji,j->gi", gm, to_light)
            fn = _box_hits if gtype == _BOX else _plane_hits
            t, lam, head = fn(o, d, inv, size, l_loc)
        ts.append(t), lams.append(lam), heads.append(head)
        ids_all.append(ids), rgbs.append(np.asarray(g.rgb))
    t = jnp.concatenate(ts, 0)                      # [G, P]
    k = jnp.argmin(t, 0)                            # [P]
    onehot = (jnp.arange(t.shape[0])[:, None] == k[None]).astype(rays_t.dtype)
    tk = jnp.min(t, 0)
    lam = jnp.sum(onehot * jnp.concatenate(lams, 0), 0)
    head = jnp.sum(onehot * jnp.concatenate(heads, 0), 0)
    rgb = onehot.T @ jnp.asarray(np.concatenate(rgbs, 0), rays_t.dtype)
    gid = jnp.asarray(np.concatenate(ids_all).astype(np.int32))[k]
    gid = jnp.where(tk < _FAR, gid, -1)
    return tk, gid, lam, head, rgb


class Renderer:
    """Renders a MuJoCo model's geoms from one static camera, as a pure JAX function.

    Args:
      mj_model: ``mujoco.MjModel`` (the scene description; read once on the host).
      camera: camera name (attached to the world body).
      height, width: image size in pixels.
      fovy: optional override of the camera's vertical field of view (degrees).
      light_dir: direction the directional light travels (world), default from the model's first light.
      ambient, diffuse, headlight: shading weights.

    ``render(geom_xpos [ngeom, 3], geom_xmat [ngeom, 3, 3]) -> uint8 [H, W, 3]``; vmap it for batches.
    """

    def __init__(self, mj_model, camera: str = "head_rgb", height: int = 64, width: int = 64,
                 fovy: float | None = None, light_dir=None, ambient: float = 0.35, diffuse: float = 0.65,
                 headlight: float = 0.6, background_rgb=(0.0, 0.0, 0.0)):
        self.cam = camera_from_model(mj_model, camera, height, width, fovy)
        self.height, self.width = int(height), int(width)
        if light_dir is None:
            light_dir = mj_model.light_dir[0] if mj_model.nlight else np.array([0.0, 0.0, -1.0])
        ld = np.asarray(light_dir, np.float64)
        self.to_light = -ld / np.linalg.norm(ld)
        self.ambient, self.diffuse, self.headlight = float(ambient), float(diffuse), float(headlight)
        self.background_rgb = np.asarray(background_rgb, np.float32)

        static, dynamic = {}, {}
        # a body is static if it has no joint, is not mocap, and its parent is static (bodies are parent-first)
        body_static = np.zeros(mj_model.nbody, bool)
        body_static[0] = True
        for b in range(1, mj_model.nbody):
            body_static[b] = (mj_model.body_jntnum[b] == 0 and mj_model.body_mocapid[b] < 0
                              and body_static[mj_model.body_parentid[b]])
        for g in range(mj_model.ngeom):
            gtype = int(mj_model.geom_type[g])
            name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
            if mj_model.geom_rgba[g, 3] <= 0:
                continue  # invisible
            if gtype not in _SUPPORTED:
                raise ValueError(
                    f"geom {name!r}: type {mujoco.mjtGeom(gtype).name} is not supported by the analytic renderer "
                    f"(use {sorted(_SUPPORTED.values())})")
            target = static if body_static[mj_model.geom_bodyid[g]] else dynamic
            target.setdefault(gtype, []).append(g)

        def groups(d):
            return [(t, GeomGroup(np.array(ids), np.array(mj_model.geom_size[ids], np.float32),
                                  np.array(mj_model.geom_rgba[ids, :3], np.float32)))
                    for t, ids in sorted(d.items())]

        self._static_groups = groups(static)
        self._dynamic_groups = groups(dynamic)
        self.dynamic_geom_ids = np.array(sorted(g for ids in dynamic.values() for g in ids), np.int32)
        self._rays = pixel_rays(self.cam).astype(np.float32)       # [P, 3]
        self._rays_t = np.ascontiguousarray(self._rays.T)           # [3, P]
        self._orig = self.cam.pos.astype(np.float32)

        d = mujoco.MjData(mj_model)
        mujoco.mj_forward(mj_model, d)
        xmat0 = d.geom_xmat.reshape(-1, 3, 3).astype(np.float32)
        # Bodies that only translate (slide joints, mocap bodies whose orientation we never set) keep
        # their geoms' orientation: their per-pixel local ray directions are constants of the camera.
        self.fixed_orientation = bool(np.all(mj_model.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE))
        self._fixed_dirs = None
        if self.fixed_orientation:
            self._fixed_dirs = []
            for gtype, g in self._dynamic_groups:
                if gtype == _SPHERE:
                    self._fixed_dirs.append(None)
                    continue
                dl = np.einsum("gji,jp->gip", xmat0[g.ids], self._rays_t)
                dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl).astype(np.float32)
                self._fixed_dirs.append((dl, (1.0 / dl).astype(np.float32)))
            self._xmat0 = xmat0

        # background from the model's reference poses (static geoms never move)
        if self._static_groups:
            t, gid, lam, head, rgb = jax.jit(lambda xp, xm: _nearest(
                self._static_groups, jnp.asarray(self._orig), jnp.asarray(self._rays_t), xp, xm,
                jnp.asarray(self.to_light, jnp.float32)))(
                jnp.asarray(d.geom_xpos, jnp.float32), jnp.asarray(xmat0))
            self._bg_t = np.asarray(t)
            self._bg_id = np.asarray(gid)
            self._bg_rgb = np.asarray(self._shade(t, lam, head, rgb))
        else:
            p = self._rays.shape[0]
            self._bg_t = np.full(p, _FAR, np.float32)
            self._bg_id = np.full(p, -1, np.int32)
            self._bg_rgb = np.broadcast_to(self.background_rgb, (p, 3)).copy()

    def _shade(self, t, lam, head, rgb):
        c = rgb * (self.ambient + self.diffuse * jnp.maximum(lam, 0.0) + self.headlight * jnp.maximum(head, 0.0))[:, None]
        return jnp.where((t < _FAR)[:, None], jnp.clip(c, 0.0, 1.0), jnp.asarray(self.background_rgb))

    def _dynamic(self, geom_xpos, geom_xmat):
        xpos = jnp.asarray(geom_xpos, jnp.float32)
        if self.fixed_orientation:
            # the model cannot rotate these geoms; use the reference orientation (exact, and constant)
            xmat = jnp.asarray(self._xmat0)
            fixed = [None if f is None else (jnp.asarray(f[0]), jnp.asarray(f[1])) for f in self._fixed_dirs]
        else:
            xmat = jnp.asarray(geom_xmat, jnp.float32).reshape(-1, 3, 3)
            fixed = None
        return _nearest(self._dynamic_groups, jnp.asarray(self._orig), jnp.asarray(self._rays_t), xpos, xmat,
                        jnp.asarray(self.to_light, jnp.float32), fixed)

    def render_float(self, geom_xpos, geom_xmat) -> jnp.ndarray:
        """float32 [H, W, 3] in [0, 1]."""
        t, _, lam, head, rgb = self._dynamic(geom_xpos, geom_xmat)
        c = self._shade(t, lam, head, rgb)
        img = jnp.where((t < jnp.asarray(self._bg_t))[:, None], c, jnp.asarray(self._bg_rgb))
        return img.reshape(self.height, self.width, 3)

    def render(self, geom_xpos, geom_xmat) -> jnp.ndarray:
        """uint8 [H, W, 3] image of the scene for one pose of the geoms (``geom_xpos`` [ngeom, 3])."""
        return jnp.round(self.render_float(geom_xpos, geom_xmat) * 255.0).astype(jnp.uint8)

    def render_ids(self, geom_xpos, geom_xmat):
        """Per-pixel MuJoCo geom id (-1: no hit) and depth along the ray, [H, W] each."""
        t, gid, _, _, _ = self._dynamic(geom_xpos, geom_xmat)
        front = t < jnp.asarray(self._bg_t)
        ids = jnp.where(front, gid, jnp.asarray(self._bg_id))
        depth = jnp.where(front, t, jnp.asarray(self._bg_t))
        return ids.reshape(self.height, self.width), depth.reshape(self.height, self.width)

    def project(self, points) -> jnp.ndarray:
        """(row, col) of world points under this renderer's camera model, see :func:`project`."""
        return project(self.cam, points)

    @property
    def rays(self) -> np.ndarray:
        """Per-pixel world ray directions [H*W, 3]."""
        return self._rays
