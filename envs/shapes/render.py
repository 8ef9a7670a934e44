"""The shapes benchmark's renderer: one coloured shape on black, 64x64x3 uint8, from six
independent factors (numpy only, deterministic).

A factor row is ``(shape, scale, orientation, x, y, hue)`` (:data:`FACTORS`):

* ``shape``: class index into :data:`SHAPES` (square, ellipse, heart: dSprites' classes), stored
  as a float (the dataset's ``state`` is float32);
* ``scale``: in :data:`SCALE_RANGE`; the shape fits a disc of radius ``scale * R_MAX`` pixels, so
  it stays inside the frame at any orientation;
* ``orientation``: radians in :data:`ORIENTATION_RANGE` = [0, pi/4). The square has a 90 degree
  rotational symmetry (the ellipse 180, the heart none), so an angle drawn over a full turn is
  determined by the image only up to that symmetry, and as a circle it would need two latent
  dims and wrap around in a regression probe. Half of the smallest period keeps the recorded
  angle one-to-one with the image for every shape, and its two ends (0 and 45 degrees) are the
  most different orientations of a square, not neighbours;
* ``x``, ``y``: the centre in [0, 1] of the positions that keep a shape of scale 1 inside the
  frame (x grows to the right, y downward, as image columns and rows);
* ``hue``: in :data:`HUE_RANGE` = [0, 2/3) at full saturation and value: red through green to
  blue. Hue is circular (1 is red again); the range stops before it wraps for the same reason
  as the orientation.

Anti-aliasing: each shape is a signed distance function ``d`` (pixels, negative inside) and a
pixel's coverage is ``clip(0.5 - d, 0, 1)``, the area of a one-pixel box filter cut by a
straight edge through it, so edges move smoothly with sub-pixel changes of every factor. One
evaluation per pixel: thousands of images per second on one core.
"""

from __future__ import annotations

import math

import numpy as np

SIZE = 64
SHAPES = ("square", "ellipse", "heart")
FACTORS = ("shape", "scale", "orientation", "x", "y", "hue")
R_MAX = 12.0  # pixels: the radius of the disc a shape of scale 1 fits in
MARGIN = R_MAX + 1.0  # pixels from the border to the nearest centre, so no shape is cut off
SCALE_RANGE = (0.5, 1.0)
ORIENTATION_RANGE = (0.0, math.pi / 4)
POSITION_RANGE = (0.0, 1.0)
HUE_RANGE = (0.0, 2.0 / 3.0)
#: Each continuous factor's range (uniform draws); ``shape`` is uniform over the classes.
RANGES = {"scale": SCALE_RANGE, "orientation": ORIENTATION_RANGE, "x": POSITION_RANGE, "y": POSITION_RANGE,
          "hue": HUE_RANGE}
ELLIPSE_AXES = (1.0, 0.5)  # semi-axes in units of the shape's radius: a 2:1 ellipse
# The heart SDF below (Inigo Quilez's) has its tip at the origin and lobes of radius sqrt(2)/4
# centred at (+-0.25, 0.75): its vertical middle is at 0.552 and every point lies within 0.673
# of it, so these map the unit disc onto it.
HEART_CENTRE, HEART_RADIUS = 0.5518, 0.6730
WINDOW = 2 * math.ceil(R_MAX) + 4  # pixels: the square evaluated around a centre (a shape and its edge)
CHUNK = 512  # images rendered per numpy pass (bounds the temporaries to a few tens of MB)


def sample_factors(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 6]`` float32 factor rows (:data:`FACTORS`), each factor drawn independently and
    uniformly (the shape over its classes, the others over their ranges)."""
    if n < 0:
        raise ValueError(f"n: must be >= 0, got {n}")
    cols = [rng.integers(0, len(SHAPES), n).astype(np.float64)]
    cols += [rng.uniform(*RANGES[f], n) for f in FACTORS[1:]]
    return np.stack(cols, axis=1).astype(np.float32)


def check_factors(factors: np.ndarray) -> np.ndarray:
    """``factors`` as float64 ``[N, 6]``, or ``ValueError`` naming the factor out of its range."""
    f = np.asarray(factors, np.float64)
    if f.ndim != 2 or f.shape[1] != len(FACTORS):
        raise ValueError(f"factors: expected [N, {len(FACTORS)}] rows of {FACTORS}, got shape {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("factors: hold NaN/inf values")
    shape = f[:, 0]
    if np.any((shape != np.round(shape)) | (shape < 0) | (shape >= len(SHAPES))):
        raise ValueError(f"factors: shape must be a class index in 0..{len(SHAPES) - 1} ({', '.join(SHAPES)})")
    for i, name in enumerate(FACTORS[1:], start=1):
        lo, hi = RANGES[name]
        tol = 1e-6 * max(1.0, abs(hi))  # a float32 row (the dataset's state) rounds an end outward
        if np.any((f[:, i] < lo - tol) | (f[:, i] > hi + tol)):
            raise ValueError(f"factors: {name} must lie in [{lo:.6g}, {hi:.6g}], got [{f[:, i].min():.6g}, "
                             f"{f[:, i].max():.6g}]")
    return f


def hue_to_rgb(hue: np.ndarray) -> np.ndarray:
    """``[N, 3]`` RGB in [0, 1] of hues in [0, 1) at full saturation and value (HSV's hexcone)."""
    h6 = np.asarray(hue, np.float64)[:, None] * 6.0
    return np.clip(np.stack([np.abs(h6[:, 0] - 3.0) - 1.0, 2.0 - np.abs(h6[:, 0] - 2.0),
                             2.0 - np.abs(h6[:, 0] - 4.0)], axis=1), 0.0, 1.0)


def _sdf_square(u, v):
    """Box of half-side 1/sqrt(2) (corners on the unit circle), exact signed distance."""
    a = 1.0 / math.sqrt(2.0)
    qx, qy = np.abs(u) - a, np.abs(v) - a
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0)


def _sdf_ellipse(u, v):
    """Ellipse of semi-axes :data:`ELLIPSE_AXES`: the first-order distance ``k0 (k0 - 1) / k1``
    (exact on the boundary, where the coverage is decided)."""
    a, b = ELLIPSE_AXES
    k0 = np.hypot(u / a, v / b)
    k1 = np.hypot(u / (a * a), v / (b * b))
    with np.errstate(invalid="ignore", divide="ignore"):
        d = k0 * (k0 - 1.0) / k1
    return np.where(k1 > 1e-9, d, -b)  # the centre: deep inside


def _sdf_heart(u, v):
    """Upright heart inscribed in the unit disc (Inigo Quilez's exact heart SDF, rescaled); the
    image's y grows downward, so the heart's y axis is flipped to put the lobes on top."""
    x = np.abs(u) * HEART_RADIUS
    y = HEART_CENTRE - v * HEART_RADIUS
    lobe = np.hypot(x - 0.25, y - 0.75) - math.sqrt(2.0) / 4.0
    t = 0.5 * np.maximum(x + y, 0.0)
    body = np.sqrt(np.minimum(x * x + (y - 1.0) ** 2, (x - t) ** 2 + (y - t) ** 2)) * np.sign(x - y)
    return np.where(y + x > 1.0, lobe, body) / HEART_RADIUS


SDFS = {"square": _sdf_square, "ellipse": _sdf_ellipse, "heart": _sdf_heart}


def centre_pixels(xy: np.ndarray) -> np.ndarray:
    """Pixel coordinates (pixel centres at ``i + 0.5``) of factor positions in [0, 1]."""
    return MARGIN + np.asarray(xy, np.float64) * (SIZE - 2.0 * MARGIN)


def coverage(factors: np.ndarray) -> np.ndarray:
    """``[N, 64, 64]`` float64 coverage in [0, 1] of each row's shape (no colour).

    Only a :data:`WINDOW`-pixel square around each centre is evaluated: a shape lies within
    ``R_MAX`` pixels of its centre, so every pixel outside is 0 (a sixth of the frame's work)."""
    f = check_factors(factors)
    out = np.zeros((f.shape[0], SIZE, SIZE))
    span = np.arange(WINDOW)
    for k, name in enumerate(SHAPES):
        idx = np.flatnonzero(f[:, 0] == k)
        if idx.size == 0:
            continue
        radius = f[idx, 1] * R_MAX
        cx, cy = centre_pixels(f[idx, 3]), centre_pixels(f[idx, 4])
        # each window's first column / row, inside the frame
        ox = np.clip(np.floor(cx).astype(int) - WINDOW // 2, 0, SIZE - WINDOW)
        oy = np.clip(np.floor(cy).astype(int) - WINDOW // 2, 0, SIZE - WINDOW)
        cols, rows = ox[:, None] + span, oy[:, None] + span  # [n, WINDOW] pixel indices
        dx = (cols[:, None, :] + 0.5 - cx[:, None, None]) / radius[:, None, None]
        dy = (rows[:, :, None] + 0.5 - cy[:, None, None]) / radius[:, None, None]
        c, s = np.cos(f[idx, 2])[:, None, None], np.sin(f[idx, 2])[:, None, None]
        # the shape's own frame: the pixel offset rotated back by the orientation
        u, v = c * dx + s * dy, -s * dx + c * dy
        d_px = SDFS[name](u, v) * radius[:, None, None]
        out[idx[:, None, None], rows[:, :, None], cols[:, None, :]] = np.clip(0.5 - d_px, 0.0, 1.0)
    return out


def render(factors: np.ndarray) -> np.ndarray:
    """``[N, 64, 64, 3]`` uint8 images of factor rows (:data:`FACTORS`), in chunks of
    :data:`CHUNK`."""
    f = check_factors(factors)
    out = np.empty((f.shape[0], SIZE, SIZE, 3), np.uint8)
    for start in range(0, f.shape[0], CHUNK):
        part = f[start:start + CHUNK]
        img = coverage(part)[..., None] * hue_to_rgb(part[:, 5])[:, None, None, :]
        out[start:start + CHUNK] = np.round(img * 255.0).astype(np.uint8)
    return out
