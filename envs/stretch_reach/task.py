"""stretch-reach as a pipeline task (:class:`envs.task.Task`): its collection and evaluation
settings, the paper's settings for it (Tables 3, A1, A2, A3,
A5) and what its report adds."""

from __future__ import annotations

import dataclasses
import math

from envs.task import (
    ActionSpec, CollectConfig, ControlClaim, EpisodesConfig, Evaluation, ObservationSpec, ReportSpec, Task,
    finite_nonnegative, require,
)
from envs.stretch_reach import paper
from envs.stretch_reach.collect import collect as collect_dataset
from envs.stretch_reach.env import TARGET_Z_RANGE, StretchReach
from envs.stretch_reach.evaluate import evaluate, evaluate_parallel

#: The camera model measured on stretch-reach (``--set collect.camera_*``; the paper's images came
#: from a real camera): exposure gain, per-episode lighting jitter, per-pixel sensor noise. Not in
#: any preset: at the paper's scale it cost the closed loop (docs/findings.md).
CAMERA_MODEL = {"camera_exposure": 0.55, "camera_light_jitter": 0.1, "camera_sensor_noise": 0.02}

#: The numbers the paper reports for stretch-reach (set beside this run's in the report).
PAPER = {
    "latent_dim": 30,
    "active_dims": {"qvae": 6, "beta_vae": "no clear cut"},
    # Sec. exp: "in theory ... five dimensions (the 2D arm position and velocity and the z-axis target position)"
    "minimal_realization": "5 in theory (the arm's y, z, vy, vz and the target's z)",
    "realization_claim": "q-VAE keeps 6 dims: the 5 of the minimal realization and 1 for noise",
    "iterations": "q-VAE (masked) more than double β-VAE's (unmasked) at every height",
    "success": "β-VAE failed all trials at 0.4 m; q-VAE succeeded in most; q-VAE reached ≈20% sooner",
    "trials": 5,
    "budget_s": 0.56,
}


@dataclasses.dataclass(frozen=True)
class StretchCollectConfig(CollectConfig):
    """stretch-reach's dataset (:func:`envs.stretch_reach.collect.collect`). ``explore_prob``: per-step
    probability of a uniform random action instead of the feedback controller's (ours; 0 is the
    paper's collector). ``random_goal_prob``: per-episode probability that the controller steers
    toward a random workspace point instead of the target (ours; 0 is the paper's). ``camera_*``:
    a real camera's exposure gain, per-episode lighting jitter and per-pixel sensor noise on the
    rendered image (the defaults are the clean render); the evaluation renders with the same."""

    explore_prob: float = 0.0
    random_goal_prob: float = 0.0
    camera_exposure: float = 1.0
    camera_light_jitter: float = 0.0
    camera_sensor_noise: float = 0.0

    def validate(self):
        super().validate()
        require(0.0 <= self.explore_prob <= 1.0, "explore_prob", f"must be in [0, 1], got {self.explore_prob}")
        require(0.0 <= self.random_goal_prob <= 1.0, "random_goal_prob",
                f"must be in [0, 1], got {self.random_goal_prob}")
        require(self.camera_exposure > 0 and math.isfinite(self.camera_exposure), "camera_exposure",
                f"must be finite and > 0, got {self.camera_exposure}")
        require(0.0 <= self.camera_light_jitter < 1.0, "camera_light_jitter",
                f"must be in [0, 1), got {self.camera_light_jitter}")
        finite_nonnegative(self.camera_sensor_noise, "camera_sensor_noise")
        return self

    def env_options(self) -> dict:
        """The :class:`~envs.stretch_reach.env.StretchReach` camera options (``exposure``,
        ``light_jitter``, ``sensor_noise``) that differ from the clean render."""
        opts = {"exposure": self.camera_exposure, "light_jitter": self.camera_light_jitter,
                "sensor_noise": self.camera_sensor_noise}
        return {k: float(v) for k, v in opts.items() if v != {"exposure": 1.0}.get(k, 0.0)}


@dataclasses.dataclass(frozen=True)
class StretchEpisodes(EpisodesConfig):
    """The closed-loop trials: ``trials`` episodes at each of ``target_heights`` (m, the object's
    top face, inside the env's range), at most ``max_steps`` 1 s steps each."""

    target_heights: tuple[float, ...] = (0.2, 0.3, 0.4)
    trials: int = 5
    max_steps: int = 20

    def validate(self):
        super().validate()
        require(len(self.target_heights) > 0, "target_heights", "needs at least one height")
        lo, hi = TARGET_Z_RANGE
        for h in self.target_heights:
            require(lo <= h <= hi, "target_heights", f"{h} m is outside the object range [{lo}, {hi}] m")
        require(1 <= self.trials <= 100_000, "trials", f"must be in [1, 100000], got {self.trials}")
        return self


class StretchEvaluation(Evaluation):
    """``trials`` trials per target height, in height order (:func:`envs.stretch_reach.evaluate.evaluate`)."""

    def __init__(self, episodes: StretchEpisodes, collect: StretchCollectConfig):
        self.cfg = episodes
        # the evaluation renders with the collection's camera, so the policy sees the images it was trained on
        self.env = StretchReach(max_steps=episodes.max_steps, **collect.env_options())

    @property
    def count(self) -> int:
        return len(self.cfg.target_heights) * self.cfg.trials

    def groups(self) -> tuple:
        return tuple(self.cfg.target_heights)

    def _args(self, seed, first, count, progress):
        return dict(target_heights=tuple(self.cfg.target_heights), trials=self.cfg.trials, seed=seed,
                    progress=progress, env=self.env, first=first, count=count)

    def run(self, policy, seed: int, first: int = 0, count: int | None = None, progress: bool = True) -> list[dict]:
        return evaluate(policy, **self._args(seed, first, count, progress))

    def run_parallel(self, policy, counts, seed: int, first: int = 0, count: int | None = None,
                     progress: bool = True, workers: int = 0) -> list[dict]:
        if workers:
            raise ValueError("workers: stretch-reach steps its batched trials in one vmapped simulation; must be 0")
        return evaluate_parallel(policy, counts, **self._args(seed, first, count, progress))

    def episode_key(self, record) -> tuple:
        return round(float(record["target_z"]), 6), int(record["trial"])


#: Tables A5: CEM (K, H, iterations, elite ratio, smoothing) and the real-time budget
#: (0.56 s of the 1 Hz step).
CEM_TABLE = {"num_candidates": 10_000, "horizon": 5, "max_iterations": 20, "elite_ratio": 0.01, "smoothing": 0.4,
             "budget_s": 0.56}


class StretchReachTask(Task):
    """The paper's Stretch RE1 reaching task in MJX (1 Hz, 0.56 s planning budget)."""

    name = "stretch-reach"
    observation = ObservationSpec((64, 64, 3), ("y [m]", "z [m]", "v_y [m/s]", "v_z [m/s]"))
    action = ActionSpec(2, -1.0, 1.0, ("vy_cmd", "vz_cmd"))
    factors = ("y", "z", "vy", "vz", "target_z", "object_dx")
    collect_config = StretchCollectConfig
    episodes_config = StretchEpisodes
    group_key = "target_z"
    report = ReportSpec(
        latent_figure="13", control_figure="per_target",
        iterations=("qvae:masked", "beta_vae:unmasked", 2.0), paper=PAPER, success_distance_m=0.02,
        claims=(
            ControlClaim("rate_above", ("qvae:masked",), "control: {a} reaches the target in most trials",
                         PAPER["success"], bound=0.5),
            ControlClaim("rate_difference", ("qvae:masked", "beta_vae:unmasked"),
                         "control: {a} succeeds more often than {b}", PAPER["success"]),
            ControlClaim("rate_difference", ("qvae:masked", "beta_vae:unmasked"),
                         "control at {top} m: {a} succeeds more often than {b}", "at 0.4 m: " + PAPER["success"],
                         top_group=True),
            ControlClaim("ratio_below", ("qvae:masked", "beta_vae:unmasked"),
                         "speed: {a} reaches the target in fewer steps than {b}", "q-VAE ≈20 % sooner",
                         value="success_steps", bound=1.0, what="steps ratio (successful trials)"),
        ))

    def episode_count(self, episodes: StretchEpisodes) -> int:
        return len(episodes.target_heights) * episodes.trials

    def collect(self, out_dir, config: StretchCollectConfig, seed: int, progress: bool = True) -> dict:
        return collect_dataset(out_dir, preset=config.preset, seed=seed, progress=progress, sizes=config.split_sizes(),
                       explore_prob=config.explore_prob, random_goal_prob=config.random_goal_prob,
                       env_options=config.env_options())

    def evaluation(self, episodes: StretchEpisodes, collect: StretchCollectConfig) -> StretchEvaluation:
        return StretchEvaluation(episodes, collect)

    def paper_settings(self) -> dict:
        return paper.paper_settings(CEM_TABLE)

    def paper_deviations(self) -> dict:
        return {
            # the paper's encoder reads the arm state as measured (ours: standardised; without it the
            # q-VAE kept no dim above 0.15 at the paper's schedule, docs/findings.md)
            "train.vec_standardize": False,
            # the paper's collector: feedback controller + N(0, 0.025^2) only (ours: a uniform random
            # action in 30 % of the steps; without it no learned model reached a target)
            "collect.explore_prob": 0.0,
        }

    def preset_settings(self, preset: str) -> dict:
        return paper.preset_settings(preset)

    def describe_collection(self, config: StretchCollectConfig) -> str:
        p, g = config.explore_prob, config.random_goal_prob
        md = ("Collector: the paper's feedback controller + N(0, 0.025²) action noise"
              + (f", and in {p:.0%} of the steps a uniform random action instead (`collect.explore_prob`, ours: "
                 "without it the world model never sees the actions CEM tries; docs/findings.md)."
                 if p > 0 else " (the paper's collector, `collect.explore_prob = 0`)."))
        if g > 0:
            md += (f"\n\nIn {g:.0%} of the episodes the controller steers toward a uniform random point of the "
                   "workspace instead of the target (`collect.random_goal_prob`, ours: so that raised arms away "
                   "from the target appear for every object height).")
        return md
