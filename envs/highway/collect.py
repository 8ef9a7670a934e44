"""Expert data collection for the highway task (``mqvae collect highway``).

The expert (:class:`envs.highway.expert.ExpertPolicy`: CEM on the true state under the JAX
kinematics, plus ``N(0, noise_std^2 I)`` action noise, clipped) drives highway-env; every
control step gives one tuple ``(img, vec, action, next_img, next_vec, reward, done)`` where
``action`` is the executed (noisy, clipped) action and ``done`` marks the last transition of
an episode (crash, off-road or the 200-step limit).

Resumable chunks: each split is collected as chunks of ``chunk_episodes`` whole episodes,
written atomically to ``out_dir/chunks/{split}-{k:05d}.npz``. Episode ``i`` of a split uses the
simulator seed ``episode_seed(seed, split, i)`` and the same seed for the expert's CEM key and
noise, so a chunk's content depends only on ``(options, k)``: a killed collection keeps its
finished chunks and a rerun continues with the next one, producing the same dataset as an
uninterrupted run. The split takes the first ``size`` tuples of its chunks in order (the last
episode is cut if needed). ``chunks/config.json`` pins the options; a rerun with different
options is refused rather than mixing data.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mqvae_jax.core.data import SPLITS, DatasetError, concat_splits, load_split, save_dataset, save_split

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


def _collect_episode(env, expert, episode_seed: int, episode_id: int) -> dict:
    obs = env.reset(episode_seed)
    expert.reset(episode_seed)
    rows = {k: [] for k in ("img", "vec", "action", "next_img", "next_vec", "reward", "done", "episode", "step")}
    t = 0
    while True:
        action, _ = expert(obs["img"], obs["vec"])
        nxt, reward, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
        for k, v in (("img", obs["img"]), ("vec", obs["vec"]), ("action", action), ("next_img", nxt["img"]),
                     ("next_vec", nxt["vec"]), ("reward", reward), ("done", done), ("episode", episode_id), ("step", t)):
            rows[k].append(v)
        obs, t = nxt, t + 1
        if done:
            break
    return {
        "img": np.stack(rows["img"]).astype(np.uint8), "vec": np.stack(rows["vec"]).astype(np.float32),
        "action": np.stack(rows["action"]).astype(np.float32), "next_img": np.stack(rows["next_img"]).astype(np.uint8),
        "next_vec": np.stack(rows["next_vec"]).astype(np.float32), "reward": np.asarray(rows["reward"], np.float32),
        "done": np.asarray(rows["done"], bool), "episode": np.asarray(rows["episode"], np.int32),
        "step": np.asarray(rows["step"], np.int32),
    }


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


def collect(out_dir, preset: str = "quick", seed: int = 0, progress: bool = True, **overrides) -> dict:
    """Collect (or finish collecting) the highway dataset into ``out_dir``; returns its meta.

    The dataset is written by :func:`mqvae_jax.core.data.save_dataset` (``train/val/test.npz`` +
    ``meta.json`` with ``task="highway"``, ``preset``, ``seed``, ``env_version``, ``options``
    and collection statistics). ``overrides`` change options of the preset (e.g.
    ``sizes={"train": 50, "val": 10, "test": 10}``, ``noise_std=0.5``).
    """
    import highway_env

    from envs.highway.adapter import episode_seed, make_env
    from envs.highway.expert import ExpertPolicy

    out_dir = Path(out_dir)
    opts = resolve_options(preset, seed, **overrides)
    env = make_env(vehicles_count=opts["vehicles_count"], max_steps=opts["max_steps"])
    expert = ExpertPolicy(env, num_candidates=opts["num_candidates"], horizon=opts["horizon"],
                          iterations=opts["iterations"], init_std=opts["init_std"],
                          smoothing=opts["smoothing"], noise_std=opts["noise_std"], seed=seed)
    chunk_dir = out_dir / "chunks"
    config = {"options": opts, "env_config": env.config, "expert": expert.options(),
              "env_version": highway_env.__version__}
    config = json.loads(json.dumps(config))
    _check_config(chunk_dir, config)

    total = sum(opts["sizes"].values())
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="highway collect", unit="tuple")
    splits, stats = {}, {}
    new_tuples, new_time = 0, 0.0
    E = opts["chunk_episodes"]
    try:
        for split in SPLITS:
            need = opts["sizes"][split]
            parts, have, k = [], 0, 0
            while have < need:
                path = chunk_dir / f"{split}-{k:05d}.npz"
                if path.exists():
                    part = load_split(path)
                else:
                    t0 = time.perf_counter()
                    eps = [_collect_episode(env, expert, episode_seed(seed, split, i), i)
                           for i in range(k * E, (k + 1) * E)]
                    part = concat_splits(eps)
                    save_split(path, part)
                    new_time += time.perf_counter() - t0
                    new_tuples += len(part["reward"])
                parts.append(part)
                got = min(len(part["reward"]), need - have)
                have += len(part["reward"])
                k += 1
                if bar is not None:
                    bar.update(got)
                    bar.set_postfix(split=split, chunks=k)
            data = {key: v[:need] for key, v in concat_splits(parts).items()}
            splits[split] = data
            lengths = np.bincount(data["episode"])
            lengths = lengths[lengths > 0]
            stats[split] = {
                "tuples": need, "episodes": int(len(lengths)), "chunks": k,
                "mean_episode_length": float(lengths.mean()),
                "done_fraction": float(data["done"].mean()), "mean_reward": float(data["reward"].mean()),
            }
    finally:
        if bar is not None:
            bar.close()
        env.close()

    meta = {
        "task": "highway", "preset": preset, "seed": int(seed), "env_version": highway_env.__version__,
        "options": opts, "env_config": config["env_config"], "expert": config["expert"],
        "img_shape": [64, 64, 3], "vec": ["vx", "vy"], "action": ["acceleration", "steering"],
        "stats": stats,
        "collection": {"new_tuples": new_tuples, "seconds": round(new_time, 2),
                       "tuples_per_s": round(new_tuples / new_time, 3) if new_time > 0 else None},
    }
    save_dataset(out_dir, splits, meta)
    return {**meta, "sizes": {s: opts["sizes"][s] for s in SPLITS}}


def collect_main(argv=None) -> int:
    """``mqvae collect highway --preset quick|paper --out DIR --seed 0``."""
    argv = list(argv or [])
    if argv and argv[0] == "highway":
        argv = argv[1:]
    p = argparse.ArgumentParser(prog="mqvae collect highway", description="Collect the highway-env expert dataset.")
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (chunks/ inside it make it resumable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-std", type=float, default=None, help=f"action noise std (default {DEFAULT_OPTIONS['noise_std']})")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    overrides = {} if a.noise_std is None else {"noise_std": a.noise_std}
    meta = collect(a.out, preset=a.preset, seed=a.seed, progress=not a.no_progress, **overrides)
    print(json.dumps({"out": str(a.out), "sizes": meta["sizes"], "stats": meta["stats"],
                      "collection": meta["collection"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(collect_main())
