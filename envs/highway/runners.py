"""How the highway collector runs its episodes: one episode's tuples, and the runners.

:class:`EpisodeRows` gathers one episode's tuples in order and gives them the dataset's dtypes
with the ego features as ``state`` / ``next_state`` (one place for the serial and the parallel
paths); :func:`collect_episode` is one expert episode on one env (the serial path, and what a
worker process runs for planner ``"workers"``). A runner runs episodes ``(split, index, seed)``
and hands back finished ones, in any order: ``free()`` slots, ``submit(job)``,
``wait() -> [(job, arrays)]``, ``drop()`` (abandon the running episodes), ``close()``.
:class:`SerialRunner` is the serial path, :class:`EpisodeRunner` the worker processes each
planning their own episode, :class:`BatchedRunner` the workers stepping simulators while this
process plans them all in one jitted call. :mod:`envs.highway.collect` schedules the chunks.
"""

from __future__ import annotations

import numpy as np

from envs.highway.truestate import ego_features, state_vector_from_env

LANE_WIDTH = 4.0  # highway-env's StraightLane.DEFAULT_WIDTH, the road of highway-v0


class EpisodeRows:
    """Tuples of one episode, in order; :meth:`arrays` gives the dataset's dtypes (one place
    for the serial and the parallel collectors)."""

    def __init__(self, episode_id: int, lanes_count: int):
        self.episode_id, self.lanes_count = int(episode_id), int(lanes_count)
        self.rows = {k: [] for k in ("img", "vec", "action", "next_img", "next_vec", "reward", "done", "s", "next_s")}

    def add(self, obs, s, action, nxt, next_s, reward, done) -> None:
        for k, v in (("img", obs["img"]), ("vec", obs["vec"]), ("action", action), ("next_img", nxt["img"]),
                     ("next_vec", nxt["vec"]), ("reward", reward), ("done", done), ("s", s), ("next_s", next_s)):
            self.rows[k].append(v)

    def __len__(self) -> int:
        return len(self.rows["reward"])

    def arrays(self) -> dict:
        r, n = self.rows, len(self)
        feats = ego_features(np.stack(r["s"] + r["next_s"][-1:]), self.lanes_count, LANE_WIDTH)
        return {
            "img": np.stack(r["img"]).astype(np.uint8), "vec": np.stack(r["vec"]).astype(np.float32),
            "action": np.stack(r["action"]).astype(np.float32), "next_img": np.stack(r["next_img"]).astype(np.uint8),
            "next_vec": np.stack(r["next_vec"]).astype(np.float32), "reward": np.asarray(r["reward"], np.float32),
            "done": np.asarray(r["done"], bool), "episode": np.full(n, self.episode_id, np.int32),
            "step": np.arange(n, dtype=np.int32),
            # consecutive states: next_state of step t is state of step t + 1
            "state": feats[:-1], "next_state": feats[1:],
        }


def collect_episode(env, expert, episode_seed: int, episode_id: int, num_vehicles: int | None = None) -> dict:
    """One expert episode on ``env`` (a HighwayAdapter) as a dict of tuple arrays (the serial path)."""
    obs = env.reset(episode_seed)
    expert.reset(episode_seed)
    s = state_vector_from_env(env.env, num_vehicles)
    rows = EpisodeRows(episode_id, env.config["lanes_count"])
    while True:
        action, _ = expert(obs["img"], obs["vec"])
        nxt, reward, terminated, truncated, _ = env.step(action)
        s2 = state_vector_from_env(env.env, num_vehicles)
        done = terminated or truncated
        rows.add(obs, s, action, nxt, s2, reward, done)
        obs, s = nxt, s2
        if done:
            return rows.arrays()


# --------------------------------------------------------------------------- runners


class SerialRunner:
    """The serial path: one env and expert in this process, one episode at a time."""

    def __init__(self, env, expert, num_vehicles):
        self.env, self.expert, self.nv = env, expert, num_vehicles
        self.job = None

    def free(self) -> int:
        return 0 if self.job else 1

    def submit(self, job) -> None:
        self.job = job

    def wait(self) -> list:
        job, self.job = self.job, None
        return [(job, collect_episode(self.env, self.expert, job[2], job[1], self.nv))]

    def drop(self) -> None:
        self.job = None

    def close(self) -> None:
        self.env.close()


class EpisodeRunner:
    """Each worker process runs whole episodes with its own expert (planner ``"workers"``)."""

    def __init__(self, workers):
        self.w = workers
        self.jobs = [None] * len(workers)      # job running on worker i
        self.discard = [False] * len(workers)  # its result is to be thrown away (dropped)

    def free(self) -> int:
        return sum(j is None for j in self.jobs)

    def submit(self, job) -> None:
        i = self.jobs.index(None)
        self.jobs[i], self.discard[i] = job, False
        self.w.send(i, "episode", (job[2], job[1]))

    def wait(self) -> list:
        """Finished episodes; empty when only dropped ones finished (their workers are free again)."""
        busy = [i for i, j in enumerate(self.jobs) if j is not None]
        out = []
        for i in self.w.ready(busy):
            arrays = self.w.recv(i)
            if not self.discard[i]:
                out.append((self.jobs[i], arrays))
            self.jobs[i] = None
        return out

    def drop(self) -> None:
        # a worker cannot be interrupted mid-episode: its result is received and thrown away
        for i, j in enumerate(self.jobs):
            if j is not None:
                self.discard[i] = True

    def close(self) -> None:
        self.w.close()


class BatchedRunner:
    """Workers step the simulators in lockstep; this process plans all of them in one jitted
    call per control step (planner ``"batched"``)."""

    def __init__(self, workers, expert, lanes_count: int, state_size: int):
        self.w, self.expert, self.lanes = workers, expert, lanes_count
        n = len(workers)
        self.jobs = [None] * n
        self.rows = [None] * n
        self.obs = [None] * n
        self.s0 = np.zeros((n, state_size), np.float32)
        self.to_reset: list[int] = []

    def free(self) -> int:
        return sum(j is None for j in self.jobs)

    def submit(self, job) -> None:
        i = self.jobs.index(None)
        self.jobs[i] = job
        self.rows[i] = EpisodeRows(job[1], self.lanes)
        self.expert.reset(i, job[2])
        self.w.send(i, "reset", job[2])
        self.to_reset.append(i)

    def wait(self) -> list:
        for i in self.to_reset:
            self.obs[i], self.s0[i] = self.w.recv(i)
        self.to_reset = []
        out = []
        while not out:
            active = np.array([j is not None for j in self.jobs])
            actions = self.expert.act(self.s0, active)
            idx = np.flatnonzero(active)
            for i in idx:
                self.w.send(i, "step", actions[i])
            for i in idx:
                nxt, reward, terminated, truncated, s2 = self.w.recv(i)
                done = terminated or truncated
                self.rows[i].add(self.obs[i], self.s0[i].copy(), actions[i], nxt, s2, reward, done)
                self.obs[i], self.s0[i] = nxt, s2
                if done:
                    out.append((self.jobs[i], self.rows[i].arrays()))
                    self.jobs[i] = self.rows[i] = None
        return out

    def drop(self) -> None:
        for i in self.to_reset:
            self.w.recv(i)
        self.to_reset = []
        self.jobs = [None] * len(self.jobs)
        self.rows = [None] * len(self.rows)

    def close(self) -> None:
        self.w.close()
