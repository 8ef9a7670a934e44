"""The dataset artifact shared by both tasks.

A dataset is a folder holding ``train.npz``, ``val.npz``, ``test.npz`` and ``meta.json``.
Each split holds transition tuples ``(x, a, x', r, done)`` as these arrays (N tuples,
``Dv`` = 2 for highway velocity, 4 for the stretch arm state):

==============  =========  ================  ==========================================
key             dtype      shape             meaning
==============  =========  ================  ==========================================
``img``         uint8      [N, 64, 64, 3]    image observation x_img
``vec``         float32    [N, Dv]           vector observation x_vec / x_arm
``action``      float32    [N, A]            action in [-1, 1]
``next_img``    uint8      [N, 64, 64, 3]    x'_img
``next_vec``    float32    [N, Dv]           x'_vec
``reward``      float32    [N]               r
``done``        bool       [N]               episode ended with this transition
``episode``     int32      [N]               episode id (contiguous steps share it)
``step``        int32      [N]               time step within the episode
``state``       float32    [N, F]            optional: the simulator's true state at x
``next_state``  float32    [N, F]            optional: the true state at x'
==============  =========  ================  ==========================================

``state`` / ``next_state`` (both or neither) hold the task's true factors, named in order by
``meta["state_names"]`` (F names); a split without them is still valid (datasets from before
they existed). They are what a probe regresses latent dims onto
(:mod:`mqvae_jax.core.latent`), never a VAE input.

``meta.json`` records at least ``task``, ``preset``, ``seed``, ``env_version`` and the
split sizes. Loading validates every array (presence, dtype, shape, NaN/inf, range) and
raises :class:`DatasetError` naming the array and the problem. Writing goes through a
temporary file and a rename, so a killed writer leaves no partial split.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Mapping

import numpy as np

SPLITS = ("train", "val", "test")
IMAGE_KEYS = ("img", "next_img")
FLOAT_KEYS = ("vec", "next_vec", "action", "reward")
KEYS = ("img", "vec", "action", "next_img", "next_vec", "reward", "done", "episode", "step")
#: Optional arrays: the simulator's true state before / after each transition, [N, F] float32.
STATE_KEYS = ("state", "next_state")


class DatasetError(ValueError):
    """A dataset file is missing, malformed, or holds invalid values."""


def validate_split(arrays: Mapping[str, np.ndarray], name: str = "split", img_shape=(64, 64, 3)) -> dict:
    """Check one split; return it as a dict of numpy arrays. Raises :class:`DatasetError`."""
    missing = [k for k in KEYS if k not in arrays]
    if missing:
        raise DatasetError(f"{name}: missing arrays {missing}; a split needs {list(KEYS)}")
    out = {k: np.asarray(arrays[k]) for k in KEYS}
    has_state = [k for k in STATE_KEYS if k in arrays]
    if has_state and len(has_state) != len(STATE_KEYS):
        raise DatasetError(f"{name}/{has_state[0]}: {list(STATE_KEYS)} come together; "
                           f"missing {sorted(set(STATE_KEYS) - set(has_state))}")
    for k in has_state:
        out[k] = np.asarray(arrays[k])
    n = out["img"].shape[0] if out["img"].ndim else -1
    if n <= 0:
        raise DatasetError(f"{name}/img: empty or scalar array, shape {out['img'].shape}")
    for k in IMAGE_KEYS:
        a = out[k]
        if a.dtype != np.uint8:
            raise DatasetError(f"{name}/{k}: dtype must be uint8, got {a.dtype}")
        if a.shape != (n,) + tuple(img_shape):
            raise DatasetError(f"{name}/{k}: shape must be {(n,) + tuple(img_shape)}, got {a.shape}")
    for k in FLOAT_KEYS:
        a = out[k]
        if a.dtype != np.float32:
            raise DatasetError(f"{name}/{k}: dtype must be float32, got {a.dtype}")
        if a.shape[:1] != (n,):
            raise DatasetError(f"{name}/{k}: leading dimension must be N={n}, got shape {a.shape}")
        bad = ~np.isfinite(a)
        if bad.any():
            idx = int(np.argwhere(bad.reshape(n, -1).any(-1))[0, 0])
            raise DatasetError(f"{name}/{k}: {int(bad.sum())} NaN/inf values (first at tuple {idx})")
    if out["vec"].ndim != 2 or out["next_vec"].shape != out["vec"].shape:
        raise DatasetError(f"{name}/vec: vec and next_vec must both be [N, Dv], got {out['vec'].shape}, {out['next_vec'].shape}")
    if out["action"].ndim != 2:
        raise DatasetError(f"{name}/action: must be [N, A], got {out['action'].shape}")
    if np.abs(out["action"]).max() > 1.0 + 1e-6:
        raise DatasetError(f"{name}/action: values must lie in [-1, 1], max |a| = {np.abs(out['action']).max():.4g}")
    if out["reward"].shape != (n,):
        raise DatasetError(f"{name}/reward: shape must be ({n},), got {out['reward'].shape}")
    if out["done"].dtype != np.bool_ or out["done"].shape != (n,):
        raise DatasetError(f"{name}/done: must be bool [N], got {out['done'].dtype} {out['done'].shape}")
    for k in ("episode", "step"):
        if out[k].dtype != np.int32 or out[k].shape != (n,):
            raise DatasetError(f"{name}/{k}: must be int32 [N], got {out[k].dtype} {out[k].shape}")
        if (out[k] < 0).any():
            raise DatasetError(f"{name}/{k}: values must be >= 0")
    if has_state:
        _validate_state(out, name, n)
    return out


def _validate_state(out: Mapping[str, np.ndarray], name: str, n: int) -> None:
    """``state`` and ``next_state``: float32 [N, F] with the same F >= 1, finite."""
    for k in STATE_KEYS:
        a = out[k]
        if a.dtype != np.float32:
            raise DatasetError(f"{name}/{k}: dtype must be float32, got {a.dtype}")
        if a.ndim != 2 or a.shape[0] != n or a.shape[1] < 1:
            raise DatasetError(f"{name}/{k}: shape must be [N={n}, F >= 1], got {a.shape}")
        bad = ~np.isfinite(a)
        if bad.any():
            idx = int(np.argwhere(bad.any(-1))[0, 0])
            raise DatasetError(f"{name}/{k}: {int(bad.sum())} NaN/inf values (first at tuple {idx})")
    if out["next_state"].shape != out["state"].shape:
        raise DatasetError(f"{name}/next_state: shape must equal state's {out['state'].shape}, "
                           f"got {out['next_state'].shape}")


def check_state_names(meta: Mapping, splits: Mapping[str, Mapping[str, np.ndarray]]) -> None:
    """``meta["state_names"]`` must name every column of each split's ``state`` (when present)."""
    with_state = {s: a for s, a in splits.items() if "state" in a}
    if not with_state:
        return
    names = meta.get("state_names")
    if not isinstance(names, (list, tuple)) or not all(isinstance(v, str) for v in names):
        raise DatasetError(f"meta.json/state_names: needs a list of factor names when the splits hold "
                           f"'state', got {names!r}")
    if len(set(names)) != len(names):
        raise DatasetError(f"meta.json/state_names: duplicate names in {list(names)}")
    for s, a in with_state.items():
        f = a["state"].shape[1]
        if len(names) != f:
            raise DatasetError(f"meta.json/state_names: {len(names)} names for {s}/state with F={f} columns")
    if len(with_state) != len(splits):
        raise DatasetError(f"state: present in splits {sorted(with_state)} but not in "
                           f"{sorted(set(splits) - set(with_state))}; all splits or none")


def _umask() -> int:
    """The process umask (read without changing it where /proc allows)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0)  # no /proc: the classic read-and-restore
    os.umask(mask)
    return mask


def _tmp_prefix(name: str) -> str:
    return f".{name}.{os.getpid()}."


def atomic_write(path, write_fn) -> None:
    """Write ``path`` through ``write_fn(tmp_path)`` into a temporary file beside it, then
    rename: a killed writer leaves the old file (or none), never a partial one. The one
    atomic-write helper of the project (datasets, configs, metrics, world models).

    The file gets the mode a plain ``open(path, "w")`` would give it (the old file's mode, or
    0666 less the umask; ``mkstemp`` alone would make it 0600). The temporary file's name
    carries the writer's pid, so :func:`remove_stale_temp_files` can tell a dead writer's
    leftover from a live one's."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_tmp_prefix(path.name), suffix=".tmp")
    try:
        mode = os.stat(path).st_mode & 0o7777 if path.exists() else 0o666 & ~_umask()
        os.fchmod(fd, mode)
    finally:
        os.close(fd)
    try:
        write_fn(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_stale_temp_files(folder) -> list[Path]:
    """Delete the temporary files :func:`atomic_write` left in ``folder`` when its process was
    killed (SIGKILL leaves no chance to clean up); files of a writer that is still running are
    kept. Returns the deleted paths."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.glob(".*.tmp"):
        parts = p.name.split(".")  # ['', name..., pid, random, 'tmp']
        try:
            pid = int(parts[-3])
        except (ValueError, IndexError):
            pid = None  # not written by atomic_write's naming: nobody can be writing it
        if pid is not None and (pid == os.getpid() or _pid_alive(pid)):
            continue
        try:
            p.unlink()
            removed.append(p)
        except FileNotFoundError:
            pass
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def atomic_write_text(path, text: str) -> None:
    """:func:`atomic_write` for a text file."""
    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    atomic_write(path, write)


def save_split(path, arrays: Mapping[str, np.ndarray]) -> None:
    """Validate and write one split atomically (uncompressed npz: fast to load)."""
    path = Path(path)
    data = validate_split(arrays, name=path.stem)

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **data)

    atomic_write(path, write)


def load_split(path, img_shape=(64, 64, 3)) -> dict:
    """Load and validate one split file; :class:`DatasetError` names what is wrong."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from e
    return validate_split(arrays, name=path.stem, img_shape=img_shape)


def save_meta(folder, meta: Mapping) -> None:
    folder = Path(folder)

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(dict(meta), f, indent=2, sort_keys=True, default=str)

    atomic_write(folder / "meta.json", write)


def load_meta(folder) -> dict:
    p = Path(folder) / "meta.json"
    if not p.exists():
        raise DatasetError(f"{p}: file not found")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{p}: invalid JSON ({e})") from e


def save_dataset(folder, splits: Mapping[str, Mapping[str, np.ndarray]], meta: Mapping) -> None:
    """Write ``{train,val,test}.npz`` and ``meta.json`` (meta last: its presence marks completion)."""
    folder = Path(folder)
    for s in SPLITS:
        if s not in splits:
            raise DatasetError(f"splits: missing split {s!r}")
    check_state_names(meta, {s: splits[s] for s in SPLITS})
    remove_stale_temp_files(folder)  # a killed earlier writer's leftovers
    sizes = {}
    for s in SPLITS:
        save_split(folder / f"{s}.npz", splits[s])
        sizes[s] = int(np.asarray(splits[s]["img"]).shape[0])
    save_meta(folder, {**dict(meta), "sizes": sizes})


def load_dataset(folder, splits=SPLITS) -> tuple[dict, dict]:
    """Return ``({split: arrays}, meta)`` for a dataset folder, validated."""
    folder = Path(folder)
    meta = load_meta(folder)
    out = {s: load_split(folder / f"{s}.npz") for s in splits}
    check_state_names(meta, out)
    return out, meta


def state_names(meta: Mapping) -> list[str]:
    """The true-state factor names of a dataset (``[]`` for a dataset without ``state``)."""
    return list(meta.get("state_names") or [])


def concat_splits(parts) -> dict:
    """Concatenate a list of split dicts along the tuple axis (``state`` / ``next_state``
    too when every part has them)."""
    parts = list(parts)
    keys = KEYS + (STATE_KEYS if parts and all("state" in p for p in parts) else ())
    return {k: np.concatenate([np.asarray(p[k]) for p in parts], axis=0) for k in keys}


def synthetic_dataset(n: int, vec_dim: int = 2, seed: int = 0, n_episodes: int | None = None) -> dict:
    """A small synthetic split: a coloured square whose position is driven by a 2-D action.

    The image and vector are functions of a latent 2-D position, so a VAE has real structure
    to learn. Used by tests and smoke runs.
    """
    rng = np.random.default_rng(seed)
    n_episodes = n_episodes or max(1, n // 20)
    ep_len = int(np.ceil(n / n_episodes))
    imgs, vecs, acts, nimgs, nvecs, rews, dones, eps, steps = ([] for _ in range(9))

    def render(p):
        img = np.zeros((64, 64, 3), np.uint8)
        img[..., 2] = 40
        cx, cy = (np.clip(p, -1, 1) * 24 + 32).astype(int)
        img[max(cy - 5, 0): cy + 5, max(cx - 5, 0): cx + 5, 0] = 230
        img[max(cy - 5, 0): cy + 5, max(cx - 5, 0): cx + 5, 1] = 200
        return img

    for e in range(n_episodes):
        p = rng.uniform(-0.8, 0.8, size=2)
        vel = np.zeros(2)
        for t in range(ep_len):
            a = np.clip(rng.normal(0, 0.5, size=2), -1, 1)
            p2 = np.clip(p + 0.1 * a, -1, 1)
            vel2 = p2 - p
            imgs.append(render(p)); vecs.append(np.concatenate([p, vel])[:vec_dim]); acts.append(a)
            nimgs.append(render(p2)); nvecs.append(np.concatenate([p2, vel2])[:vec_dim])
            rews.append(-np.linalg.norm(p2)); dones.append(t == ep_len - 1); eps.append(e); steps.append(t)
            p, vel = p2, vel2
    sl = slice(0, n)
    return {
        "img": np.stack(imgs)[sl], "vec": np.asarray(vecs, np.float32)[sl],
        "action": np.asarray(acts, np.float32)[sl], "next_img": np.stack(nimgs)[sl],
        "next_vec": np.asarray(nvecs, np.float32)[sl], "reward": np.asarray(rews, np.float32)[sl],
        "done": np.asarray(dones, bool)[sl], "episode": np.asarray(eps, np.int32)[sl],
        "step": np.asarray(steps, np.int32)[sl],
    }
