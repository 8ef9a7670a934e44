"""Expert data collection for the highway task (``mqvae collect highway``).

The expert (:class:`envs.highway.expert.ExpertPolicy`: CEM on the true state under the JAX
kinematics, plus ``N(0, noise_std^2 I)`` action noise, clipped) drives highway-env; every
control step gives one tuple ``(img, vec, action, next_img, next_vec, reward, done)`` where
``action`` is the executed (noisy, clipped) action and ``done`` marks the last transition of
an episode (crash, off-road or the 200-step limit). Each tuple also holds the ego's true
situation ``state`` / ``next_state`` (float32 ``[N, 15]``,
:func:`envs.highway.truestate.ego_features`, names in meta.json's ``state_names``).

Resumable chunks: each split is collected as chunks of ``chunk_episodes`` whole episodes,
written atomically to ``out_dir/chunks/{split}-{k:05d}.npz``. Episode ``i`` of a split uses the
simulator seed ``episode_seed(seed, split, i)`` and the same seed for the expert's CEM key and
noise, so a chunk's content depends only on ``(options, k)``: a killed collection keeps its
finished chunks and a rerun collects the missing ones, producing the same dataset as an
uninterrupted run. The split takes the first ``size`` tuples of its chunks in order (the last
episode is cut if needed). ``chunks/config.json`` pins the options; a rerun with different
options is refused rather than mixing data.

Parallel collection (``workers`` > 1, default: the machine's core count): episodes run
concurrently in worker processes (:mod:`envs.highway.vector`, driven by the runners of
:mod:`envs.highway.runners`), chunks finish in any order and each is written when its last
episode is done. ``planner`` picks where the expert plans:

* ``"batched"``: the workers only step the simulators; the parent plans every worker's step
  in one jitted call (:class:`envs.highway.expert.BatchedExpert`, ``vmap`` over envs). The
  default when JAX's default backend is an accelerator.
* ``"workers"``: each worker plans its own episode on its CPU core (the serial code per
  episode). The default on a CPU-only machine, where one XLA program runs on one core
  whether it is batched or not (measured: docs/highway.md).

Neither ``workers`` nor ``planner`` changes the data (same episodes, same seeds, the same
per-env computation; tested tuple for tuple against the serial path on the CPU), so neither is
pinned: a collection may be resumed with other values.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from envs.highway.adapter import default_env_config, episode_seed, make_env
from envs.highway.runners import (  # noqa: F401 - LANE_WIDTH, EpisodeRows, collect_episode: importable from here
    LANE_WIDTH, BatchedRunner, EpisodeRows, EpisodeRunner, SerialRunner, collect_episode,
)
from envs.highway.truestate import STATE_NAMES, state_size
from envs.highway.vector import EnvWorkers, default_workers
from mqvae_jax.core.data import (
    KEYS, SPLITS, DatasetError, atomic_write, save_meta, validate_split,
)

PRESETS: dict[str, dict] = {
    # a few minutes on a 2-core CPU
    "quick": {"sizes": {"train": 1000, "val": 100, "test": 200}, "chunk_episodes": 4},
    # paper appendix: 52,365 / 971 / 2,863 tuples
    "paper": {"sizes": {"train": 52365, "val": 971, "test": 2863}, "chunk_episodes": 10},
}
DEFAULT_OPTIONS = {
    "vehicles_count": 10, "max_steps": 200, "noise_std": 1.0,
    "num_candidates": 500, "horizon": 10, "iterations": 5, "init_std": 0.5, "smoothing": 0.4,
}
PLANNERS = ("auto", "batched", "workers")
#: The optional true-state arrays of a highway split (float32 [N, len(state_names)]).
STATE_KEYS = ("state", "next_state")


def resolve_options(preset: str, seed: int, **overrides) -> dict:
    """The full, JSON-able collection options of a preset (``overrides`` replace defaults)."""
    if preset not in PRESETS:
        raise ValueError(f"preset: must be one of {sorted(PRESETS)}, got {preset!r}")
    opts = {**DEFAULT_OPTIONS, **{k: v for k, v in PRESETS[preset].items()}}
    unknown = set(overrides) - set(opts)
    if unknown:
        raise ValueError(f"options: unknown {sorted(unknown)}; known {sorted(opts)}")
    opts.update(overrides)
    opts["sizes"] = {s: int(opts["sizes"][s]) for s in SPLITS}
    for s, n in opts["sizes"].items():
        if n < 1:
            raise ValueError(f"sizes.{s}: must be >= 1, got {n}")
    if opts["chunk_episodes"] < 1:
        raise ValueError(f"chunk_episodes: must be >= 1, got {opts['chunk_episodes']}")
    opts.update(preset=preset, seed=int(seed))
    return opts


# --------------------------------------------------------------------------- split files


def check_state(arrays, name: str, n_features: int) -> None:
    """Validate a split's ``state`` / ``next_state``: float32 ``[N, n_features]``, finite.
    Raises :class:`~mqvae_jax.core.data.DatasetError` naming the array."""
    n = np.asarray(arrays["reward"]).shape[0]
    for k in STATE_KEYS:
        if k not in arrays:
            raise DatasetError(f"{name}/{k}: missing; a highway split needs {list(STATE_KEYS)}")
        a = np.asarray(arrays[k])
        if a.dtype != np.float32:
            raise DatasetError(f"{name}/{k}: dtype must be float32, got {a.dtype}")
        if a.shape != (n, n_features):
            raise DatasetError(f"{name}/{k}: shape must be {(n, n_features)}, got {a.shape}")
        if not np.isfinite(a).all():
            raise DatasetError(f"{name}/{k}: {int((~np.isfinite(a)).sum())} NaN/inf values")


def _n_features() -> int:
    return len(STATE_NAMES)


def save_arrays(path, arrays) -> None:
    """Validate and write a split with its state arrays atomically (uncompressed npz)."""
    path = Path(path)
    data = validate_split(arrays, name=path.stem)
    check_state(arrays, path.stem, _n_features())
    data.update({k: np.asarray(arrays[k]) for k in STATE_KEYS})

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **data)

    atomic_write(path, write)


def load_arrays(path) -> dict:
    """Load and validate a split written by :func:`save_arrays` (with its state arrays)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from e
    data = validate_split(arrays, name=path.stem)
    check_state(arrays, path.stem, _n_features())
    data.update({k: arrays[k] for k in STATE_KEYS})
    return data


def concat(parts) -> dict:
    keys = KEYS + STATE_KEYS
    return {k: np.concatenate([np.asarray(p[k]) for p in parts], axis=0) for k in keys}


# --------------------------------------------------------------------------- scheduling


def _collect_split(runner, split: str, need: int, E: int, seed: int, chunk_dir: Path, log) -> tuple[list, int]:
    """The first chunks of ``split`` whose tuples cover ``need``: loaded when on disk, else
    collected through ``runner`` (episodes in index order, as many at once as it has slots;
    a chunk is written when its ``E`` episodes are done). Returns ``(parts, chunks used)``."""
    parts: dict[int, dict] = {}
    pending: dict[int, dict[int, dict]] = {}
    lengths: list[int] = []
    next_i, inflight = 0, 0

    def covered():
        have, k = 0, 0
        while k in parts:
            have += len(parts[k]["reward"])
            k += 1
            if have >= need:
                return k
        return None

    def expected() -> float:
        # tuples done + what the running episodes will probably add (mean length so far)
        done = sum(len(p["reward"]) for p in parts.values()) + sum(len(e["reward"]) for c in pending.values()
                                                                   for e in c.values())
        return done + inflight * (np.mean(lengths) if lengths else np.inf)

    while (kc := covered()) is None:
        while runner.free() > 0:
            k, first = divmod(next_i, E)
            if first == 0:
                path = chunk_dir / f"{split}-{k:05d}.npz"
                if path.exists():
                    parts[k] = load_arrays(path)
                    next_i += E
                    log(split, k, parts, need, loaded=True)
                    if covered() is not None:
                        break
                    continue
                # start a new chunk only if the running episodes will probably not suffice
                if inflight and lengths and expected() >= need:
                    break
            runner.submit((split, next_i, episode_seed(seed, split, next_i)))
            next_i += 1
            inflight += 1
        if covered() is not None:
            break
        for (_, i, _), arrays in runner.wait():
            inflight -= 1
            lengths.append(len(arrays["reward"]))
            k = i // E
            chunk = pending.setdefault(k, {})
            chunk[i] = arrays
            if len(chunk) == E:
                part = concat([chunk[j] for j in range(k * E, (k + 1) * E)])
                save_arrays(chunk_dir / f"{split}-{k:05d}.npz", part)
                parts[k] = part
                del pending[k]
                log(split, k, parts, need, loaded=False)
    if inflight:
        runner.drop()
    kc = covered()
    return [parts[k] for k in range(kc)], kc


class _Progress:
    """One line per finished chunk on stderr, at most every ``every_s`` seconds (plain lines,
    so a log cut by a timeout still shows how far the collection got)."""

    def __init__(self, enabled: bool, sizes: dict, every_s: float = 5.0):
        self.enabled, self.sizes, self.every_s = enabled, sizes, every_s
        self.t0 = time.perf_counter()
        self.last = -np.inf
        self.loaded = self.new = 0

    def __call__(self, split, k, parts, need, loaded: bool) -> None:
        n = len(parts[k]["reward"])
        if loaded:
            self.loaded += n
        else:
            self.new += n
        now = time.perf_counter()
        if not self.enabled or now - self.last < self.every_s:
            return
        self.last = now
        have = sum(len(p["reward"]) for p in parts.values())
        dt = now - self.t0
        self.line(f"{split}: {min(have, need):,}/{need:,} tuples ({len(parts)} chunks) | on disk before: "
                  f"{self.loaded:,} | new: {self.new:,} in {dt:.0f} s ({self.new / max(dt, 1e-9):.1f} tuples/s)")

    def line(self, text: str) -> None:
        if self.enabled:
            print(f"[highway collect] {text}", file=sys.stderr, flush=True)


def _check_config(chunk_dir: Path, config: dict) -> None:
    path = chunk_dir / "config.json"
    if path.exists():
        old = json.loads(path.read_text())
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
        if diff:
            raise DatasetError(
                f"{path}: existing chunks were collected with different options ({', '.join(diff)}); "
                f"use another out_dir or delete {chunk_dir}"
            )
    else:
        chunk_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(config, indent=2, sort_keys=True))
        tmp.replace(path)


def resolve_parallel(workers: int | None, planner: str = "auto") -> tuple[int, str]:
    """``(workers, planner)`` with the defaults filled in: ``workers`` None or 0 is the core
    count; ``planner="auto"`` is ``"batched"`` on an accelerator, ``"workers"`` on a CPU
    (``"serial"`` when ``workers`` is 1)."""
    if planner not in PLANNERS:
        raise ValueError(f"planner: must be one of {list(PLANNERS)}, got {planner!r}")
    workers = default_workers() if not workers else int(workers)
    if workers < 1:
        raise ValueError(f"workers: must be >= 1 (0 for the core count), got {workers}")
    if workers == 1:
        return 1, "serial"
    if planner == "auto":
        import jax  # JAX (~1.5 s) loads only to ask for the backend: envs.highway imports without it

        planner = "workers" if jax.default_backend() == "cpu" else "batched"
    return workers, planner


def collect(out_dir, preset: str = "quick", seed: int = 0, progress: bool = True, workers: int | None = None,
            planner: str = "auto", **overrides) -> dict:
    """Collect (or finish collecting) the highway dataset into ``out_dir``; returns its meta.

    The dataset is ``train/val/test.npz`` (the :mod:`mqvae_jax.core.data` arrays plus ``state`` /
    ``next_state``) and ``meta.json`` with ``task="highway"``, ``preset``, ``seed``,
    ``env_version``, ``options``, ``state_names`` and collection statistics. ``overrides``
    change options of the preset (e.g. ``sizes={"train": 50, "val": 10, "test": 10}``,
    ``noise_std=0.5``). ``workers`` / ``planner``: see the module docstring (they do not change
    the data).
    """
    import highway_env  # highway-env (and pygame) load only when data is collected: the GPU host lacks it

    from envs.highway.expert import _options, cem_config  # the expert pulls in JAX and the planner (~1.9 s)

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    opts = resolve_options(preset, seed, **overrides)
    workers, planner = resolve_parallel(workers, planner)
    env_kwargs = {"vehicles_count": int(opts["vehicles_count"]), "max_steps": opts["max_steps"]}
    env_config = default_env_config(**env_kwargs)
    cem = cem_config(opts["num_candidates"], opts["horizon"], opts["iterations"], None, opts["smoothing"],
                     opts["init_std"])
    chunk_dir = out_dir / "chunks"
    config = {"options": opts, "env_config": env_config,
              "expert": _options(cem, opts["iterations"], opts["noise_std"]),
              "env_version": highway_env.__version__, "state_names": list(STATE_NAMES)}
    config = json.loads(json.dumps(config))
    _check_config(chunk_dir, config)

    log = _Progress(progress, opts["sizes"])
    on_disk = len(list(chunk_dir.glob("*.npz")))
    log.line(f"{out_dir}: {on_disk} chunks on disk; {workers} worker(s), planner {planner}")
    runner = _make_runner(planner, workers, seed, env_kwargs, _expert_kwargs(opts), env_config)
    startup = time.perf_counter() - t_start
    splits, stats, new_time, cpu = _collect_splits(runner, opts, seed, chunk_dir, log)
    meta = {
        "task": "highway", "preset": preset, "seed": int(seed), "env_version": highway_env.__version__,
        "options": opts, "env_config": config["env_config"], "expert": config["expert"],
        "img_shape": [64, 64, 3], "vec": ["vx", "vy"], "action": ["acceleration", "steering"],
        "state_names": list(STATE_NAMES), "stats": stats,
        "collection": _collection_stats(log.new, new_time, startup, cpu, workers, planner),
    }
    for s in SPLITS:
        save_arrays(out_dir / f"{s}.npz", splits[s])
    meta["sizes"] = {s: opts["sizes"][s] for s in SPLITS}
    save_meta(out_dir, meta)  # last: its presence marks a complete dataset
    return meta


def _expert_kwargs(opts: dict) -> dict:
    """The expert's keyword arguments (the CEM and the action noise) from the options."""
    return {"num_candidates": opts["num_candidates"], "horizon": opts["horizon"],
            "iterations": opts["iterations"], "init_std": opts["init_std"],
            "smoothing": opts["smoothing"], "noise_std": opts["noise_std"]}


def _make_runner(planner: str, workers: int, seed: int, env_kwargs: dict, expert_kwargs: dict, env_config: dict):
    """The runner of ``planner``: serial, worker processes that plan, or workers planned in batch."""
    nv = env_kwargs["vehicles_count"]
    if planner == "serial":
        from envs.highway.expert import ExpertPolicy  # the expert pulls in JAX and the planner (~1.9 s)

        env = make_env(**env_kwargs)
        expert = ExpertPolicy(env, seed=seed, **expert_kwargs)
        expert.warm_up()  # compile now, as the workers do: collection speed is measured after start-up
        return SerialRunner(env, expert, nv)
    if planner == "workers":
        return EpisodeRunner(EnvWorkers(workers, env_kwargs, expert_kwargs, nv))
    from envs.highway.expert import BatchedExpert  # the expert pulls in JAX and the planner (~1.9 s)

    return BatchedRunner(EnvWorkers(workers, env_kwargs, None, nv), BatchedExpert(env_config, workers, **expert_kwargs),
                         env_config["lanes_count"], state_size(nv))


def _collect_splits(runner, opts: dict, seed: int, chunk_dir: Path, log: _Progress):
    """Every split through ``runner`` (closed at the end): ``(splits, stats, seconds, cpu seconds)``
    of the collection, start-up excluded."""
    t_collect, cpu_collect = time.perf_counter(), time.process_time()
    log.t0 = t_collect
    splits, stats = {}, {}
    try:
        for split in SPLITS:
            need = opts["sizes"][split]
            parts, k = _collect_split(runner, split, need, opts["chunk_episodes"], seed, chunk_dir, log)
            data = {key: v[:need] for key, v in concat(parts).items()}
            splits[split] = data
            stats[split] = _split_stats(data, need, k)
            log.line(f"{split}: done, {need:,} tuples from {k} chunks")
        new_time = time.perf_counter() - t_collect
        # CPU time of the collection (this process and the workers' jobs; start-up excluded):
        # a measure of the work per tuple that a busy machine does not inflate as it does wall time
        cpu = time.process_time() - cpu_collect + getattr(getattr(runner, "w", None), "cpu_s", 0.0)
    finally:
        runner.close()
    return splits, stats, new_time, cpu


def _split_stats(data: dict, need: int, chunks: int) -> dict:
    """A split's entry of ``meta["stats"]``: tuples, episodes, chunks, episode length, done rate, reward."""
    lengths = np.bincount(data["episode"])
    lengths = lengths[lengths > 0]
    return {
        "tuples": need, "episodes": int(len(lengths)), "chunks": chunks,
        "mean_episode_length": float(lengths.mean()),
        "done_fraction": float(data["done"].mean()), "mean_reward": float(data["reward"].mean()),
    }


def _collection_stats(new: int, new_time: float, startup: float, cpu: float, workers: int, planner: str) -> dict:
    """``meta["collection"]``: the new tuples of this call, their wall and CPU time, the parallel setup."""
    return {"new_tuples": new, "seconds": round(new_time, 2), "startup_s": round(startup, 2),
            "tuples_per_s": round(new / new_time, 3) if new and new_time > 0 else None,
            "cpu_s": round(cpu, 2),
            "cpu_ms_per_tuple": round(1e3 * cpu / new, 2) if new else None,
            "workers": workers, "planner": planner}


def collect_main(argv=None) -> int:
    """``mqvae collect highway --preset quick|paper --out DIR --seed 0 [--workers N]``."""
    argv = list(argv or [])
    if argv and argv[0] == "highway":
        argv = argv[1:]
    p = argparse.ArgumentParser(prog="mqvae collect highway", description="Collect the highway-env expert dataset.")
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (chunks/ inside it make it resumable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-std", type=float, default=None, help=f"action noise std (default {DEFAULT_OPTIONS['noise_std']})")
    p.add_argument("--workers", type=int, default=0, help="worker processes (default 0: the core count; 1: serial)")
    p.add_argument("--planner", choices=PLANNERS, default="auto", help="where the expert plans (see collect.py)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    overrides = {} if a.noise_std is None else {"noise_std": a.noise_std}
    meta = collect(a.out, preset=a.preset, seed=a.seed, progress=not a.no_progress, workers=a.workers,
                   planner=a.planner, **overrides)
    print(json.dumps({"out": str(a.out), "sizes": meta["sizes"], "stats": meta["stats"],
                      "collection": meta["collection"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(collect_main())
