"""Dataset collection for stretch-reach (paper appendix "Configurations for experiment").

A feedback controller toward the explicit target point, plus N(0, 0.025^2) action noise (the
paper's collector), drives many episodes at once (``vmap`` over episodes, ``lax.scan`` over the 20 steps, all in one ``jit``).
Tuples ``(x_img, x_arm, a, x'_img, x'_arm, r, done)`` are kept up to each episode's end and written
with :func:`mqvae_jax.core.data.save_dataset`. Splits use disjoint episodes (different key streams);
a split's last episode is cut where the split's tuple count is reached.

Exploration (our addition, ``explore_prob``): at each step, with this probability, the action is
instead drawn uniformly from [-1, 1]^2. The paper's controller alone saturates toward the target
almost everywhere (the action is nearly a function of the state), so a world model learnt from it
cannot tell what other actions do and the CEM exploits its extrapolation: with the true state as
the latent, a world model on ``explore_prob=0`` data reached no target in 6 trials, on 0.3 all 6
(docs/stretch_reach.md). ``explore_prob=0`` reproduces the paper's collector.

Random goals (our addition, ``random_goal_prob``, 0 = the paper's): with this per-episode
probability the controller steers toward a uniform random point of the workspace instead of the
object's target point; the reward and the success test stay the env's. The paper's controller
heads for the target and hovers there, so arm heights and object heights are tied together in
its data (in the quick preset's training split 1,991 of 2,983 tuples end within 5 cm of the
target and 174 above it) and a reward model can fit "raised and at rest = at the target";
episodes aimed elsewhere show raised arms far from the target for every object height.

Every split also stores the true state before and after each transition (``state`` /
``next_state``, columns named by ``meta["state_names"]``: y, z, vy, vz, target_z, object_dx), for
probing what the latent dims hold; the VAE never sees them.

Presets (tuples train / val / test): ``paper`` 2,983 / 63 / 107 as in the paper; ``quick`` 600 / 40 / 60.

CLI: ``mqvae collect stretch-reach --preset quick --out DIR --set collect.seed=0`` (the pipeline's stage), or
``python -m envs.stretch_reach.collect --preset quick --out DIR --seed 0`` (this module alone).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.data import save_dataset

from .env import (
    ENV_VERSION, FEEDBACK_DAMPING, FEEDBACK_GAIN, SUCCESS_REWARD, Y_RANGE, Z_RANGE, StretchReach, feedback_action,
)

PRESETS = {
    "quick": {"train": 600, "val": 40, "test": 60},
    "paper": {"train": 2983, "val": 63, "test": 107},
}
NOISE_STD = 0.025            # paper: epsilon ~ N(0, 0.025^2 I)
EXPLORE_PROB = 0.3           # ours: per-step probability of a uniform random action
COLLECT_ENV_OPTIONS = {"random_init_prob": 0.5}  # half the episodes start at home, half anywhere
SPLIT_INDEX = {"train": 0, "val": 1, "test": 2}


_ROLLOUTS: dict = {}  # (options, noise) -> (env, jitted rollout): one compile per process


def _cached_rollout(options: dict, noise_std: float, explore_prob: float, random_goal_prob: float = 0.0):
    key = (repr(sorted(options.items())), float(noise_std), float(explore_prob), float(random_goal_prob))
    if key not in _ROLLOUTS:
        env = StretchReach(**options)
        _ROLLOUTS[key] = (env, make_rollout(env, noise_std, explore_prob, random_goal_prob))
    return _ROLLOUTS[key]


def make_rollout(env: StretchReach, noise_std: float = NOISE_STD, explore_prob: float = EXPLORE_PROB,
                 random_goal_prob: float = 0.0):
    """``rollout(keys [B, 2]) -> dict of [B, T, ...]`` arrays plus ``valid`` [B, T] (step before episode end).

    Each step's action is ``clip(feedback + N(0, noise_std^2))``, or with probability ``explore_prob``
    a uniform draw from [-1, 1]^2. The feedback aims at the env's target point, or, in an episode
    drawn with probability ``random_goal_prob``, at a uniform random point of the workspace
    (``goal`` [B, 2] and ``random_goal`` [B] in the output)."""
    v_max = env.options["v_max"]
    horizon = env.options["max_steps"]

    def episode(key):
        k_reset, k_noise = jax.random.split(key)
        state = env.reset(k_reset)
        # Folded off the episode key, so random_goal_prob = 0 leaves every other draw as it was.
        k_pick, k_gy, k_gz = jax.random.split(jax.random.fold_in(key, 7), 3)
        random_goal = jax.random.uniform(k_pick) < random_goal_prob
        workspace_point = jnp.stack([jax.random.uniform(k_gy, (), minval=Y_RANGE[0], maxval=Y_RANGE[1]),
                                     jax.random.uniform(k_gz, (), minval=Z_RANGE[0], maxval=Z_RANGE[1])])
        goal = jnp.where(random_goal, workspace_point, state.info["target"])

        def body(carry, k):
            s = carry
            k_noise, k_explore, k_uniform = jax.random.split(k, 3)
            a = feedback_action(s, target=goal, v_max=v_max) + noise_std * jax.random.normal(k_noise, (2,))
            explore = jax.random.uniform(k_explore) < explore_prob
            a = jnp.where(explore, jax.random.uniform(k_uniform, (2,), minval=-1.0, maxval=1.0), a)
            a = jnp.clip(a, -1.0, 1.0)
            s2 = env.step(s, a)
            out = {"img": s.obs["img"], "vec": s.obs["vec"], "action": a, "next_img": s2.obs["img"],
                   "next_vec": s2.obs["vec"], "reward": s2.reward, "done": s2.done > 0,
                   "valid": s.done == 0, "state": true_state(env, s), "next_state": true_state(env, s2)}
            return s2, out

        _, traj = jax.lax.scan(body, state, jax.random.split(k_noise, horizon))
        return traj | {"goal": goal, "random_goal": random_goal}

    return jax.jit(jax.vmap(episode))


def state_names(env: StretchReach) -> list[str]:
    """Names of the columns of :func:`true_state`: the arm (y, z, vy, vz), the object height,
    and the object's x misalignment when it varies per episode (``x_jitter > 0``)."""
    names = ["y", "z", "vy", "vz", "target_z"]
    return names + ["object_dx"] if env.options["x_jitter"] > 0 else names


def true_state(env: StretchReach, s) -> jax.Array:
    """float32 [F] true state of an env state, in the order of :func:`state_names`: what varies
    from tuple to tuple (arm) or episode to episode (object). ``object_dx`` is the object's x
    offset from its nominal position (m)."""
    cols = [s.obs["vec"], s.info["target_z"][None]]
    if env.options["x_jitter"] > 0:
        cols.append((s.info["object_x"] - env._object_x)[None])
    return jnp.concatenate(cols).astype(jnp.float32)


_SPLIT_ARRAYS = ("img", "vec", "action", "next_img", "next_vec", "reward", "done", "state", "next_state")


def collect_split(rollout, key, n_tuples: int, batch: int, pbar=None) -> tuple[dict, int]:
    """Collect exactly ``n_tuples`` tuples from batches of ``batch`` episodes; returns (arrays, episodes)."""
    parts = {k: [] for k in _SPLIT_ARRAYS + ("episode", "step")}
    have, episode, chunk = 0, 0, 0
    while have < n_tuples:
        keys = jax.random.split(jax.random.fold_in(key, chunk), batch)
        traj = jax.device_get(rollout(keys))
        chunk += 1
        for b in range(batch):
            n = int(traj["valid"][b].sum())  # valid steps are a prefix: the episode runs until done
            take = min(n, n_tuples - have)
            if take <= 0:
                break
            for k in _SPLIT_ARRAYS:
                parts[k].append(np.asarray(traj[k][b, :take]))
            parts["episode"].append(np.full(take, episode, np.int32))
            parts["step"].append(np.arange(take, dtype=np.int32))
            have += take
            episode += 1
            if pbar is not None:
                pbar.update(take)
    out = {k: np.concatenate(v, 0) for k, v in parts.items()}
    for k in ("vec", "action", "next_vec", "reward", "state", "next_state"):
        out[k] = out[k].astype(np.float32)
    out["done"] = out["done"].astype(bool)
    return out, episode


def collect(out_dir, preset: str = "quick", seed: int = 0, progress: bool = True, batch: int = 64,
            sizes: dict | None = None, env_options: dict | None = None,
            explore_prob: float = EXPLORE_PROB, random_goal_prob: float = 0.0) -> dict:
    """Collect a stretch-reach dataset into ``out_dir``; returns the metadata written to ``meta.json``.

    Args:
      out_dir: dataset folder (created).
      preset: ``"quick"`` or ``"paper"`` (tuple counts, see :data:`PRESETS`).
      seed: PRNG seed; the same seed gives the same arrays.
      progress: show a tqdm bar over tuples.
      batch: episodes simulated at once.
      sizes: optional override of the split sizes ``{"train": n, "val": n, "test": n}``.
      env_options: extra :class:`StretchReach` options (default: half the episodes start at random).
      explore_prob: per-step probability of a uniform random action (0: the paper's collector).
      random_goal_prob: per-episode probability that the controller aims at a uniform random
        workspace point instead of the target (0: the paper's collector).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: must be one of {sorted(PRESETS)}, got {preset!r}")
    if batch < 1:
        raise ValueError(f"batch: must be >= 1, got {batch}")
    if not 0.0 <= explore_prob <= 1.0:
        raise ValueError(f"explore_prob: must be in [0, 1], got {explore_prob}")
    if not 0.0 <= random_goal_prob <= 1.0:
        raise ValueError(f"random_goal_prob: must be in [0, 1], got {random_goal_prob}")
    sizes = dict(PRESETS[preset] if sizes is None else sizes)
    for s in ("train", "val", "test"):
        if int(sizes.get(s, 0)) < 1:
            raise ValueError(f"sizes[{s!r}]: must be a positive tuple count, got {sizes.get(s)}")
    opts = {**COLLECT_ENV_OPTIONS, **(env_options or {})}
    t0 = time.time()
    env, rollout = _cached_rollout(opts, NOISE_STD, explore_prob, random_goal_prob)
    key = jax.random.PRNGKey(seed)
    pbar = None
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm

        # The sizes, not the preset's name: the quick run preset collects the paper's sizes.
        counts = "/".join(f"{int(sizes[s]):,}" for s in ("train", "val", "test"))
        pbar = tqdm(total=sum(sizes.values()), desc=f"collect stretch-reach, train/val/test {counts}", unit="tuple")
    splits, episodes = {}, {}
    try:
        for s in ("train", "val", "test"):
            splits[s], episodes[s] = collect_split(rollout, jax.random.fold_in(key, SPLIT_INDEX[s]),
                                                   int(sizes[s]), batch, pbar)
    finally:
        if pbar is not None:
            pbar.close()
    meta = {
        "task": "stretch-reach", "preset": preset, "seed": int(seed), "env_version": ENV_VERSION,
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in env.options.items()},
        "collector": {"controller": "feedback_action", "gain": FEEDBACK_GAIN, "damping": FEEDBACK_DAMPING,
                      "noise_std": NOISE_STD, "explore_prob": float(explore_prob), "batch": int(batch),
                      **({"random_goal_prob": float(random_goal_prob)} if random_goal_prob else {})},
        "episodes": episodes, "success_rate": {s: _success_rate(splits[s]) for s in splits},
        "vec_names": ["y", "z", "vy", "vz"], "action_names": ["vy_cmd", "vz_cmd"],
        "state_names": state_names(env),
        "sizes": {s: int(splits[s]["img"].shape[0]) for s in splits},
        "seconds": round(time.time() - t0, 2),
    }
    save_dataset(Path(out_dir), splits, meta)
    return meta


def _success_rate(arrays) -> float:
    """Fraction of complete episodes in a split that ended in success (reward >= -0.02 at done)."""
    ends = arrays["done"]
    if not ends.any():
        return float("nan")
    return float(np.mean(arrays["reward"][ends] >= SUCCESS_REWARD))


def collect_main(argv=None) -> int:
    """``python -m envs.stretch_reach.collect --preset quick|paper --out DIR [--seed 0]``."""
    p = argparse.ArgumentParser(prog="python -m envs.stretch_reach.collect", description=collect.__doc__.splitlines()[0])
    p.add_argument("task", nargs="?", default="stretch-reach", help="task name (stretch-reach)")
    p.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=64, help="episodes simulated at once")
    p.add_argument("--explore-prob", type=float, default=EXPLORE_PROB,
                   help="per-step probability of a uniform random action (0: the paper's collector)")
    p.add_argument("--random-goal-prob", type=float, default=0.0,
                   help="per-episode probability of aiming at a random workspace point (0: the paper's collector)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=NUMBER",
                   help="a StretchReach option, e.g. --option exposure=0.55 --option sensor_noise=0.02")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.task != "stretch-reach":
        p.error(f"task: this collector handles stretch-reach, got {args.task!r}")
    env_options = {}
    for item in args.option:
        key, _, value = item.partition("=")
        try:
            env_options[key.strip()] = float(value)
        except ValueError:
            p.error(f"--option {item!r}: expected KEY=NUMBER")
    meta = collect(args.out, preset=args.preset, seed=args.seed, progress=not args.no_progress, batch=args.batch,
                   explore_prob=args.explore_prob, random_goal_prob=args.random_goal_prob,
                   env_options=env_options)
    print(f"wrote {args.out}: {meta['sizes']} tuples, {meta['episodes']} episodes in {meta['seconds']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(collect_main())
