"""A toy task written only against :mod:`envs.task`: a dot pushed toward a goal dot on a 64x64
image (numpy, no simulator). tests/test_task_interface.py registers it and runs the tiny pipeline
on it, which shows that a new task needs its own folder and one registry line, nothing in the
experiment layer."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from envs.task import (
    ActionSpec, CollectConfig, ControlClaim, EpisodesConfig, Evaluation, ObservationSpec, ReportSpec, Task, require,
)
from mqvae_jax.core.data import save_dataset

SIZE, STEP, REACH = 64, 0.25, 0.3  # image side; distance an action of 1 moves the dot; success radius
SIZES = {"quick": (96, 24, 24), "paper": (480, 48, 48)}


def render(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """uint8 [64, 64, 3]: the dot red, the goal green, both Gaussian blobs on black."""
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / (SIZE - 1) * 2.0 - 1.0
    img = np.zeros((SIZE, SIZE, 3), np.float32)
    for c, p in ((0, pos), (1, goal)):
        img[..., c] = np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 0.08 ** 2))
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def step(pos, goal, action):
    nxt = np.clip(pos + STEP * np.clip(action, -1, 1), -1, 1).astype(np.float32)
    dist = float(np.linalg.norm(nxt - goal))
    return nxt, -dist, dist < REACH


@dataclasses.dataclass(frozen=True)
class DotCollect(CollectConfig):
    episode_length: int = 8

    def validate(self):
        super().validate()
        require(self.episode_length >= 1, "episode_length", f"must be >= 1, got {self.episode_length}")
        return self


@dataclasses.dataclass(frozen=True)
class DotEpisodes(EpisodesConfig):
    episodes: int = 4
    max_steps: int = 8


class DotEvaluation(Evaluation):
    def __init__(self, cfg: DotEpisodes):
        self.cfg = cfg

    @property
    def count(self) -> int:
        return self.cfg.episodes

    def _start(self, seed, i):
        rng = np.random.default_rng([seed, i])
        return rng.uniform(-0.8, 0.8, 2).astype(np.float32), rng.uniform(-0.8, 0.8, 2).astype(np.float32)

    def _record(self, i, steps, success, rewards, iters):
        return {"episode": i, "steps": steps, "success": success, "total_reward": float(sum(rewards)),
                "mean_reward": float(np.mean(rewards)), "iterations": iters,
                "mean_iterations": float(np.mean(iters)) if iters else None}

    def run(self, policy, seed, first=0, count=None, progress=True):
        out = []
        for i in range(first, first + (self.count - first if count is None else count)):
            pos, goal = self._start(seed, i)
            policy.reset()
            rewards, iters, ok = [], [], False
            while len(rewards) < self.cfg.max_steps and not ok:
                action, info = policy(render(pos, goal), pos)
                iters += [int(info["iterations"])] if info and "iterations" in info else []
                pos, r, ok = step(pos, goal, np.asarray(action))
                rewards.append(r)
            out.append(self._record(i, len(rewards), ok, rewards, iters))
        return out

    def run_parallel(self, policy, counts, seed, first=0, count=None, progress=True, workers=0):
        n = self.count - first if count is None else count
        out = []
        for start in range(first, first + n, policy.batch):  # a batch of episodes, all started together
            eps = list(range(start, min(start + policy.batch, first + n)))
            state = {i: (*self._start(seed, i), [], [], False) for i in eps}
            for b in range(policy.batch):
                policy.reset(b)
            while any(not s[4] and len(s[2]) < self.cfg.max_steps for s in state.values()):
                live = [i for i in eps if not state[i][4] and len(state[i][2]) < self.cfg.max_steps]
                c = np.zeros(policy.batch, np.int32)
                imgs = np.zeros((policy.batch, SIZE, SIZE, 3), np.uint8)
                vecs = np.zeros((policy.batch, 2), np.float32)
                for b, i in enumerate(eps):
                    imgs[b], vecs[b] = render(state[i][0], state[i][1]), state[i][0]
                    c[b] = counts(i, len(state[i][2])) if i in live else 0
                actions, _ = policy.act(imgs, vecs, c)
                for b, i in enumerate(eps):
                    if i in live:
                        pos, goal, rewards, iters, _ = state[i]
                        pos, r, ok = step(pos, goal, np.asarray(actions[b]))
                        state[i] = (pos, goal, rewards + [r], iters + [int(c[b])], ok)
            out += [self._record(i, len(s[2]), s[4], s[2], s[3]) for i, s in state.items()]
        return out

    def episode_key(self, record):
        return (int(record["episode"]),)


class DotTask(Task):
    name = "dot"
    observation = ObservationSpec((SIZE, SIZE, 3), ("x [1]", "y [1]"))
    action = ActionSpec(2, -1.0, 1.0, ("dx", "dy"))
    factors = ("x", "y", "goal_x", "goal_y")
    collect_config = DotCollect
    episodes_config = DotEpisodes
    report = ReportSpec(
        latent_figure="9", control_figure="survival", iterations=("qvae:masked", "beta_vae:unmasked", 1.0),
        paper={"latent_dim": 8, "active_dims": {"qvae": 4, "beta_vae": 8}, "iterations": "no paper claim",
               "success": "no paper claim", "minimal_realization": None, "budget_s": 1.0},
        claims=(ControlClaim("rate_difference", ("qvae:masked", "beta_vae:unmasked"),
                             "control: {a} reaches the goal more often than {b}", "no paper claim"),))

    def episode_count(self, episodes):
        return episodes.episodes

    def collect(self, out_dir, config, seed, progress=True):
        rng = np.random.default_rng(seed)
        sizes = config.split_sizes() or dict(zip(("train", "val", "test"), SIZES[config.preset]))
        splits = {s: self._split(rng, n, config.episode_length) for s, n in sizes.items()}
        meta = {"task": self.name, "preset": config.preset, "seed": seed, "env_version": "toy-1",
                "state_names": list(self.factors), "sizes": sizes}
        save_dataset(Path(out_dir), splits, meta)
        return meta

    def _split(self, rng, n, length):
        rows = {k: [] for k in ("img", "vec", "action", "next_img", "next_vec", "reward", "done", "episode", "step",
                                "state", "next_state")}
        ep = 0
        while len(rows["img"]) < n:
            pos, goal = rng.uniform(-0.8, 0.8, 2).astype(np.float32), rng.uniform(-0.8, 0.8, 2).astype(np.float32)
            for t in range(length):
                a = rng.uniform(-1, 1, 2).astype(np.float32)
                nxt, r, ok = step(pos, goal, a)
                for k, v in (("img", render(pos, goal)), ("vec", pos), ("action", a), ("next_img", render(nxt, goal)),
                             ("next_vec", nxt), ("reward", np.float32(r)), ("done", ok or t == length - 1),
                             ("episode", ep), ("step", t), ("state", np.r_[pos, goal]), ("next_state", np.r_[nxt, goal])):
                    rows[k].append(v)
                pos = nxt
                if ok or len(rows["img"]) >= n:
                    break
            ep += 1
        dtypes = {"img": np.uint8, "next_img": np.uint8, "done": bool, "episode": np.int32, "step": np.int32}
        return {k: np.asarray(v, dtypes.get(k, np.float32)) for k, v in rows.items()}

    def evaluation(self, episodes, collect):
        return DotEvaluation(episodes)

    def paper_settings(self):
        return {"label": "toy task: no paper settings",
                "collect": {"preset": "quick"},
                "methods": {"beta_vae": {"beta": 0.3, "gamma": 0.3, "zeta": (50.0, 1.0)},
                            "qvae": {"q": 0.99, "q_c": (0.99, 0.999), "zeta": (10.0, 1.0), "beta": 10.0, "gamma": 3.0}},
                "train": {"methods": ("beta_vae", "qvae"), "num_seeds": 2, "epochs": 2, "latent_dim": 8},
                "world": {"dyn_hidden": (8, 8), "rew_hidden": (8, 8), "epochs": 5, "horizon": 3},
                "evaluate": {"combos": ("beta_vae:unmasked", "qvae:masked"), "horizon": 3, "max_iterations": 2,
                             "num_candidates": 64, "budget_s": 1.0, "episodes": 4, "max_steps": 8}}
