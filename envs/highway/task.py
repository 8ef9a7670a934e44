"""highway as a pipeline task (:class:`envs.task.Task`): its collection and evaluation settings,
the paper's settings for it (Tables 1, A1, A2, A3, A4) and
what its report adds."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from envs.task import (
    ActionSpec, CollectConfig, ControlClaim, EpisodesConfig, Evaluation, ObservationSpec, ReportSpec, Task, require,
)
from envs.highway.adapter import ACTION_DIM, IMG_SHAPE, MAX_STEPS
from envs.highway.collect import collect as collect_dataset
from envs.highway.evaluate import evaluate, evaluate_parallel
from envs.highway.truestate import STATE_NAMES

#: The numbers the paper reports for highway (set beside this run's in the report).
PAPER = {
    "latent_dim": 50,
    "active_dims": {"qvae": 8, "beta_vae": "~25 (about half of 50 'important')"},
    "size": {"dynamics": (5810, 1526), "reward": (3752, 1232), "total": (9562, 2758)},
    "io": {"dynamics": (302, 92), "reward": (155, 71), "total": (457, 163)},
    "iterations": "≈4 CEM iterations per step, stable, with masking (10 Hz, 0.1 s)",
    # the paper gives no theoretical minimal realization for highway (only the 8 dims kept)
    "minimal_realization": None,
    "success": "masked q-VAE: most steps survived (of 200); masked β-VAE: worse than unmasked",
    "episodes": 300,
    "budget_s": 0.1,
}
#: Tables A4: CEM and the 0.1 s budget of the 10 Hz step.
CEM_TABLE = {"num_candidates": 10_000, "horizon": 10, "max_iterations": 10, "elite_ratio": 0.01, "smoothing": 0.4,
             "budget_s": 0.1}
#: Table 1 (class order vector, image; gamma = beta in the q = 1 rows, as for stretch-reach).
QVAE_TABLE = {
    "vae": {"q": 1.0, "q_c": (1.0, 1.0), "zeta": (50.0, 1.0), "beta": 1.0, "gamma": 1.0},
    "beta_vae": {"q": 1.0, "q_c": (1.0, 1.0), "zeta": (50.0, 1.0), "beta": 0.3, "gamma": 0.3},
    "qvae": {"q": 0.99, "q_c": (0.99, 0.999), "zeta": (10.0, 1.0), "beta": 10.0, "gamma": 3.0},
}


@dataclasses.dataclass(frozen=True)
class HighwayCollectConfig(CollectConfig):
    """highway's expert dataset (:func:`envs.highway.collect.collect`). ``workers``: processes
    collecting in parallel, 0 for the machine's core count, 1 for the serial collector; it does not
    change the data, so it is left out of the stage's hash (a collection killed by a timeout
    resumes with any value)."""

    workers: int = 0
    NOT_HASHED: ClassVar[tuple[str, ...]] = ("workers",)

    def validate(self):
        super().validate()
        require(self.workers >= 0, "workers", f"must be >= 0 (0: the core count), got {self.workers}")
        return self


@dataclasses.dataclass(frozen=True)
class HighwayEpisodes(EpisodesConfig):
    """``episodes`` closed-loop episodes of at most ``max_steps`` 0.1 s steps (a crash or leaving
    the road ends one early); episode ``i`` is the same scene for every policy."""

    episodes: int = 300
    max_steps: int = MAX_STEPS

    def validate(self):
        super().validate()
        require(1 <= self.episodes <= 100_000, "episodes", f"must be in [1, 100000], got {self.episodes}")
        require(self.max_steps <= MAX_STEPS, "max_steps", f"the highway env runs at most {MAX_STEPS} steps, "
                f"got {self.max_steps}")
        return self


def normalize(record: dict) -> dict:
    """A highway episode record in the pipeline's vocabulary (:data:`envs.task.RECORD_KEYS`):
    success is surviving every step, the total reward the episode's sum."""
    steps = int(record["steps"])
    its = record.get("iterations") or []
    return {**record, "success": bool(record["survived"]), "total_reward": float(record["reward"]),
            "mean_reward": float(record["reward"]) / max(steps, 1),
            "mean_iterations": float(sum(its) / len(its)) if its else None}


class HighwayEvaluation(Evaluation):
    """``episodes`` scenes (:func:`envs.highway.evaluate.evaluate`), one at a time or in flight together."""

    def __init__(self, episodes: HighwayEpisodes):
        self.cfg = episodes

    @property
    def count(self) -> int:
        return self.cfg.episodes

    def run(self, policy, seed: int, first: int = 0, count: int | None = None, progress: bool = True) -> list[dict]:
        n = self.count - first if count is None else count
        recs = evaluate(policy, episodes=n, seed=seed, max_steps=self.cfg.max_steps, progress=progress, first=first)
        return [normalize(r) for r in recs]

    def run_parallel(self, policy, counts, seed: int, first: int = 0, count: int | None = None,
                     progress: bool = True, workers: int = 0) -> list[dict]:
        n = self.count - first if count is None else count
        recs = evaluate_parallel(policy, n, counts, seed=seed, max_steps=self.cfg.max_steps, workers=workers,
                                 progress=progress, first=first)
        return [normalize(r) for r in recs]

    def episode_key(self, record) -> tuple:
        return (int(record["seed"]),)


class HighwayTask(Task):
    """highway-env's ``highway-v0`` from a 64x64 image and the ego velocity (10 Hz, 0.1 s budget)."""

    name = "highway"
    observation = ObservationSpec(IMG_SHAPE, ("v_x [m/s]", "v_y [m/s]"))
    action = ActionSpec(ACTION_DIM, -1.0, 1.0, ("acceleration", "steering"))
    factors = tuple(STATE_NAMES)
    collect_config = HighwayCollectConfig
    episodes_config = HighwayEpisodes
    report = ReportSpec(
        latent_figure="9", control_figure="survival", iterations=("qvae:masked", "qvae:unmasked", 1.0),
        paper=PAPER, success_label="survived all steps (rate)",
        claims=(
            ControlClaim("mean_above", ("qvae:masked",), "control: {a} survives most of the {max_steps} steps",
                         PAPER["success"], value="steps", what="mean steps"),
            ControlClaim("difference_below", ("beta_vae:masked", "beta_vae:unmasked"),
                         "control: the mask makes the β-VAE policy worse (fewer steps survived)", PAPER["success"],
                         value="steps", what="steps w/ − w/o mask"),
        ))

    env_workers = True

    def episode_count(self, episodes: HighwayEpisodes) -> int:
        return episodes.episodes

    def collect(self, out_dir, config: HighwayCollectConfig, seed: int, progress: bool = True) -> dict:
        kw = {"sizes": config.split_sizes()} if config.sizes else {}
        return collect_dataset(out_dir, preset=config.preset, seed=seed, progress=progress, workers=config.workers, **kw)

    def evaluation(self, episodes: HighwayEpisodes, collect: HighwayCollectConfig) -> HighwayEvaluation:
        return HighwayEvaluation(episodes)

    def paper_settings(self) -> dict:
        return {
            "label": "paper settings (Tables 1, A1, A2, A3, A4)",
            "collect": {"preset": "paper", "seed": 0},
            "methods": QVAE_TABLE,
            "train": {"methods": ("vae", "beta_vae", "qvae"), "num_seeds": 25, "epochs": 50, "latent_dim": 50},
            "world": {"dyn_hidden": (50, 50), "rew_hidden": (20, 10), "epochs": 100, "horizon": CEM_TABLE["horizon"]},
            "evaluate": {**CEM_TABLE, "combos": tuple(f"{m}:{k}" for m in ("vae", "beta_vae", "qvae")
                                                      for k in ("masked", "unmasked")),
                         "episodes": 300, "max_steps": 200},
        }

    def preset_settings(self, preset: str) -> dict:
        if preset == "quick":
            # 1,000 tuples are one batch of 512 per epoch: 5k Adam steps
            return {"collect": {"preset": "quick"}, "world": {"epochs": 5000}, "train": {"methods": ("beta_vae", "qvae")},
                    "evaluate": {"combos": ("beta_vae:masked", "beta_vae:unmasked", "qvae:masked", "qvae:unmasked"),
                                 "episodes": 3, "max_steps": 50}}
        if preset == "tiny":
            return {"evaluate": {"episodes": 1, "max_steps": 3}}
        return {}
