"""The run config: one section per stage, each the owning layer's own config plus the few fields
that only the stage has.

* ``collect``: the task's :class:`envs.task.CollectConfig` (its own fields: camera options,
  exploration, worker processes);
* ``methods.<method>``: :class:`mqvae_jax.core.losses.QVAEConfig` (Eq. (23)'s hyperparameters,
  the likelihoods, the temperature rule);
* ``train``: :class:`mqvae_jax.vae.config.TrainConfig` + which methods, a training subsample,
  worker processes;
* ``analyze``: the latent analysis (the mask threshold's owner);
* ``world``: :class:`mqvae_jax.world.model.WorldModelConfig` + maskings, world-model seeds,
  ensembles, the open-loop figure;
* ``evaluate``: :class:`mqvae_jax.plan.cem.CEMConfig` + the task's
  :class:`envs.task.EpisodesConfig` + the closed loop's own fields (policies, budget,
  iteration counts, VAE seeds);
* ``report``: figure resolution and the interval procedure.

Every section is a frozen dataclass that validates itself (``ValueError("field: rule")``);
:func:`mqvae_jax.experiment.config.validate` turns that into ``section.field: rule`` and checks
the few rules that span sections (:mod:`mqvae_jax.experiment.validation`). A field's type drives
the ``--set`` parser. Each layer's seed field is an offset added to the run's seed for its
purpose (:func:`mqvae_jax.experiment.config.run_seed`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from typing import Any, ClassVar

from envs.registry import UnknownTaskError, get_task
from envs.task import EpisodesConfig, require
from mqvae_jax.core.latent import ACTIVE_THRESHOLD
from mqvae_jax.core.losses import QVAEConfig
from mqvae_jax.experiment.errors import ConfigError
from mqvae_jax.experiment.stats import INTERVALS
from mqvae_jax.plan.cem import CEMConfig
from mqvae_jax.vae.config import TrainConfig
from mqvae_jax.world.ensemble import PROPAGATIONS
from mqvae_jax.world.model import WorldModelConfig

PRESET_NAMES = ("tiny", "quick", "paper", "paper-exact")
#: The methods of the paper and the labels they carry in every table and figure.
METHOD_LABEL = {"vae": "VAE", "beta_vae": "β-VAE", "qvae": "q-VAE"}
METHODS = tuple(METHOD_LABEL)
MASKINGS = ("masked", "unmasked")
STAGES = ("collect", "train-vae", "analyze", "train-world", "evaluate", "report")
#: ``evaluate.iterations_mode`` values (:class:`EvalConfig`).
ITERATIONS_MODES = ("budget", "fixed", "replay", "calibrate")


def _workers(v: int, field: str = "workers") -> None:
    require(0 <= v <= 1024, field, f"must be in [0, 1024] (0: one process per job up to the core count), got {v}")


@dataclasses.dataclass(frozen=True)
class MethodsConfig:
    """The three methods' hyperparameters (``methods.vae``, ``methods.beta_vae``, ``methods.qvae``)."""

    vae: QVAEConfig = QVAEConfig()
    beta_vae: QVAEConfig = QVAEConfig()
    qvae: QVAEConfig = QVAEConfig()


@dataclasses.dataclass(frozen=True)
class TrainStageConfig(TrainConfig):
    """VAE training (stage ``train-vae``, Table A3): :class:`TrainConfig` for every method in
    ``methods``, ``num_seeds`` models each, the median one kept. ``max_train`` > 0 subsamples the
    training split (CPU presets). ``workers``: processes training the methods side by side (0: one
    per method up to the core count on a CPU backend; always 1 on an accelerator); the numbers do
    not depend on it. ``seed`` is added to the run's VAE seed of each method."""

    methods: tuple[str, ...] = ("beta_vae", "qvae")
    max_train: int = 0
    workers: int = 0

    def validate(self):
        super().validate()
        require(len(self.methods) > 0, "methods", "needs at least one method")
        for m in self.methods:
            require(m in METHODS, "methods", f"unknown method {m!r}; expected some of {list(METHODS)}")
        require(len(set(self.methods)) == len(self.methods), "methods", f"duplicate methods in {list(self.methods)}")
        require(self.max_train >= 0, "max_train", f"must be >= 0 (0 = whole split), got {self.max_train}")
        _workers(self.workers)
        return self

    def layer(self, seed: int, active_threshold: float) -> TrainConfig:
        """The :class:`TrainConfig` the engine runs for one method (its base seed, the run's mask threshold)."""
        names = {f.name for f in dataclasses.fields(TrainConfig)}
        return TrainConfig(**{**{n: getattr(self, n) for n in names}, "seed": seed,
                              "active_threshold": active_threshold})


@dataclasses.dataclass(frozen=True)
class AnalyzeConfig:
    """Latent analysis (stage ``analyze``): Hoyer sparsity, per-dimension std of encoder means,
    the mask ``std > threshold`` and ``num_recon`` reconstruction samples (Fig. 7).
    ``split``: which dataset split the statistics are computed on (the paper: the training data).

    When the dataset holds the true state (``state`` arrays), ``probe`` says what the latent dims
    hold: for every VAE seed of every method, the linear and MLP probe R^2 of each true factor
    from the active dims and from all dims (:mod:`mqvae_jax.core.latent`; fitted on the first 80 %
    of the training rows, scored on the last 20 %, whole episodes), ``probe_mlp_steps`` Adam
    steps per MLP probe, ``probe_seeds`` seeds per method (0: all); and the simulator's own
    minimal realization (:func:`mqvae_jax.core.latent.minimal_factors`, R^2 loss at most
    ``minimal_max_loss`` per target, ``minimal_steps`` steps per fit; 0 skips it)."""

    threshold: float = ACTIVE_THRESHOLD
    num_recon: int = 5
    split: str = "train"
    batch_size: int = 512
    probe: bool = True
    probe_mlp_steps: int = 1500
    probe_seeds: int = 0
    minimal_max_loss: float = 0.005
    minimal_steps: int = 3000

    def validate(self):
        require(math.isfinite(self.threshold) and self.threshold > 0, "threshold",
                f"must be finite and > 0, got {self.threshold}")
        require(1 <= self.num_recon <= 1000, "num_recon", f"must be in [1, 1000], got {self.num_recon}")
        require(self.split in ("train", "val", "test"), "split", f"must be train, val or test, got {self.split!r}")
        require(self.batch_size >= 1, "batch_size", f"must be >= 1, got {self.batch_size}")
        require(1 <= self.probe_mlp_steps <= 10_000_000, "probe_mlp_steps", f"must be in [1, 1e7], got {self.probe_mlp_steps}")
        require(self.probe_seeds >= 0, "probe_seeds", f"must be >= 0 (0: every seed), got {self.probe_seeds}")
        require(0.0 <= self.minimal_max_loss < 1.0, "minimal_max_loss", f"must be in [0, 1), got {self.minimal_max_loss}")
        require(0 <= self.minimal_steps <= 10_000_000, "minimal_steps", f"must be in [0, 1e7] (0: skip), got {self.minimal_steps}")
        return self


@dataclasses.dataclass(frozen=True)
class WorldStageConfig(WorldModelConfig):
    """World models (stage ``train-world``, Tables A2, A3): :class:`WorldModelConfig` on
    masked and unmasked latents (``maskings``). ``horizon`` is the open-loop prediction length of
    Fig. 14, ``num_pred`` how many windows it shows. ``num_seeds`` world models (own
    initialisation and batch order) per method, masking and VAE seed: closed-loop success varies a
    lot between world-model seeds, so ``evaluate`` runs every one of them (the paper reports one).

    ``ensemble_size``: each world-model seed is an ensemble of this many models (PETS), each on its
    own bootstrap resample of the training split, all trained as one vmapped program and saved as
    one file (:mod:`mqvae_jax.world.ensemble`); 1 (the paper) is one model on the whole split.
    ``workers``: processes training the combinations side by side (0: one per combination up to
    the core count on a CPU backend; always 1 on an accelerator); the numbers do not depend on it.
    ``seed`` is added to the run's world-model seeds."""

    maskings: tuple[str, ...] = MASKINGS
    horizon: int = 5
    num_pred: int = 4
    num_seeds: int = 1
    ensemble_size: int = 1
    workers: int = 0

    def __post_init__(self):  # the rules wait for RunConfig validation (see EvalConfig.__post_init__)
        object.__setattr__(self, "dyn_hidden", tuple(int(u) for u in self.dyn_hidden))
        object.__setattr__(self, "rew_hidden", tuple(int(u) for u in self.rew_hidden))

    def validate(self):
        super().validate()
        require(len(self.maskings) > 0, "maskings", "needs at least one of masked / unmasked")
        for k in self.maskings:
            require(k in MASKINGS, "maskings", f"unknown masking {k!r}; expected some of {list(MASKINGS)}")
        require(len(set(self.maskings)) == len(self.maskings), "maskings", "duplicates")
        for name, most in (("horizon", 10_000), ("num_pred", 10_000), ("num_seeds", 1_000), ("ensemble_size", 1_000)):
            v = getattr(self, name)
            require(1 <= v <= most, name, f"must be in [1, {most:,}], got {v}")
        require(self.epochs <= 10_000_000, "epochs", f"must be in [1, 1e7], got {self.epochs}")
        _workers(self.workers)
        return self

    def layer(self, seed: int) -> WorldModelConfig:
        """The :class:`WorldModelConfig` of one world model (its seed)."""
        names = {f.name for f in dataclasses.fields(WorldModelConfig)}
        return WorldModelConfig(**{**{n: getattr(self, n) for n in names}, "seed": seed})


@dataclasses.dataclass(frozen=True)
class EvalConfig(CEMConfig):
    """Closed-loop control with the real-time CEM (stage ``evaluate``, Tables A4,
    A5): :class:`CEMConfig` (the action box is the task's), the task's episodes, and:

    ``combos``: ``method:masking`` pairs to evaluate. ``budget_s``: the real-time budget per
    control step (0.56 s stretch-reach, 0.1 s highway). ``budget_scale``: the planner gets
    ``budget_s * budget_scale`` of wall time per step, so ``1 / n`` emulates a controller ``n``
    times slower than this machine. ``cpu_constrained``: plan on the CPU even when an accelerator
    is present (the paper's situation).

    ``iterations_mode``: how many CEM iterations a control step runs. ``"budget"`` (default, the
    paper's): as many as fit ``budget_s``, at most ``max_iterations``; the count depends on the
    machine and its load. ``"fixed"``: exactly ``fixed_iterations``. ``"replay"``: at each step the
    count run ``replay_from`` (a run folder) recorded at the same step of the same episode.
    ``"calibrate"`` (ours): the first ``calibration_episodes`` episodes of each policy, VAE seed
    and world model run one at a time under the budget (only they measure the iterations per
    step), and the median of their per-step counts is the fixed count of the others.

    With ensemble world models (``world.ensemble_size > 1``): ``propagation`` (``"expectation"`` or
    ``"ts_inf"``) and ``disagreement_penalty`` (:mod:`mqvae_jax.world.ensemble`).

    ``parallel_episodes`` (ours; default 1, one at a time): that many episodes in flight, every
    step of all of them planned by one batched CEM call (:mod:`mqvae_jax.plan.batched`); each
    episode's plan is the serial one's for the same counts, so it needs ``iterations_mode`` fixed,
    replay or calibrate. ``env_workers``: simulator processes for those episodes (0: in this
    process; tasks that vmap their simulator take 0).

    ``plan_devices`` (ours; default 1): split each CEM iteration's ``K`` candidates over that many
    devices (:func:`mqvae_jax.plan.policy.plan_devices_of`; on a CPU, with
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``). One episode at a time only.

    ``vae_seeds`` (default 1, the paper's protocol: the median model only): the closed loop runs on
    this many VAE seeds of each method, the median first, then the other seeds in training order
    (:func:`mqvae_jax.experiment.layout.closed_loop_seeds`); ``analyze`` gives each its own mask,
    ``train-world`` trains ``world.num_seeds`` world models on each. The VAE seed is the unit of
    replication of every control claim (:mod:`mqvae_jax.experiment.claims`)."""

    horizon: int = 5
    max_iterations: int = 20
    init_std: float | tuple[float, ...] | None = 0.5  # a quarter of the [-1, 1] action range
    combos: tuple[str, ...] = ("beta_vae:unmasked", "qvae:masked")
    budget_s: float = 0.56
    budget_scale: float = 1.0
    cpu_constrained: bool = False
    iterations_mode: str = "budget"
    fixed_iterations: int = 0
    replay_from: str = ""
    propagation: str = "expectation"
    disagreement_penalty: float = 0.0
    parallel_episodes: int = 1
    env_workers: int = 0
    calibration_episodes: int = 0
    plan_devices: int = 1
    vae_seeds: int = 1

    EPISODES: ClassVar[type] = EpisodesConfig

    def __post_init__(self):
        # the action bounds as tuples; the rules wait for RunConfig validation, so that overrides
        # applied one after another may pass through an invalid state (mode first, then its count;
        # the action size first, then its bounds)
        try:
            self._broadcast()
        except ValueError:
            pass

    def validate(self):
        self._broadcast()
        CEMConfig.validate(self)
        if isinstance(self, EpisodesConfig):  # the task's episode fields (eval_config_class)
            self.EPISODES.validate(self)
        require(len(self.combos) > 0, "combos", "needs at least one method:masking pair")
        for c in self.combos:
            require(c.count(":") == 1 and c.split(":")[0] in METHODS and c.split(":")[1] in MASKINGS, "combos",
                    f"entries look like method:masking with a method of {list(METHODS)} and a masking of "
                    f"{list(MASKINGS)}, got {c!r}")
        require(len(set(self.combos)) == len(self.combos), "combos", "duplicates")
        for name in ("budget_s", "budget_scale"):
            v = getattr(self, name)
            require(math.isfinite(v) and v > 0, name, f"must be finite and > 0, got {v}")
        require(self.max_iterations <= 10_000, "max_iterations", f"must be in [1, 10000], got {self.max_iterations}")
        require(self.iterations_mode in ITERATIONS_MODES, "iterations_mode",
                f"must be one of {list(ITERATIONS_MODES)}, got {self.iterations_mode!r}")
        if self.iterations_mode == "fixed":
            require(1 <= self.fixed_iterations <= self.max_iterations, "fixed_iterations",
                    f"must be in [1, evaluate.max_iterations = {self.max_iterations}] with iterations_mode=fixed, "
                    f"got {self.fixed_iterations}")
        else:
            require(self.fixed_iterations == 0, "fixed_iterations",
                    f"applies to iterations_mode=fixed only; must be 0 with {self.iterations_mode!r}, "
                    f"got {self.fixed_iterations}")
        if self.iterations_mode != "replay":
            require(self.replay_from == "", "replay_from",
                    f"applies to iterations_mode=replay only; must be empty with {self.iterations_mode!r}")
        if self.iterations_mode != "calibrate":
            require(self.calibration_episodes == 0, "calibration_episodes",
                    f"applies to iterations_mode=calibrate only; must be 0 with {self.iterations_mode!r}, "
                    f"got {self.calibration_episodes}")
        require(self.propagation in PROPAGATIONS, "propagation",
                f"must be one of {list(PROPAGATIONS)}, got {self.propagation!r}")
        require(math.isfinite(self.disagreement_penalty) and self.disagreement_penalty >= 0, "disagreement_penalty",
                f"must be finite and >= 0, got {self.disagreement_penalty}")
        require(1 <= self.parallel_episodes <= 100_000, "parallel_episodes",
                f"must be in [1, 100000], got {self.parallel_episodes}")
        if self.parallel_episodes > 1:
            require(self.iterations_mode in ("fixed", "replay", "calibrate"), "parallel_episodes",
                    f"> 1 needs iterations_mode fixed, replay or calibrate (a batch of episodes has no per-episode "
                    f"real-time clock), got iterations_mode={self.iterations_mode!r}")
        require(self.env_workers >= 0, "env_workers", f"must be >= 0 (0: in this process), got {self.env_workers}")
        require(self.env_workers == 0 or self.parallel_episodes > 1, "env_workers",
                f"applies to evaluate.parallel_episodes > 1 only; must be 0 with one episode at a time, "
                f"got {self.env_workers}")
        require(self.plan_devices >= 1, "plan_devices", f"must be >= 1, got {self.plan_devices}")
        require(self.num_candidates % self.plan_devices == 0, "plan_devices",
                f"must divide evaluate.num_candidates = {self.num_candidates}, got {self.plan_devices}")
        require(self.plan_devices == 1 or self.parallel_episodes == 1 or self.iterations_mode == "calibrate",
                "plan_devices",
                f"applies to episodes planned one at a time; with parallel_episodes > 1 only iterations_mode=calibrate "
                f"has them (its budgeted episodes), got plan_devices={self.plan_devices} with "
                f"iterations_mode={self.iterations_mode!r}")
        require(1 <= self.vae_seeds <= 10_000, "vae_seeds", f"must be >= 1 (1: the median model only), got {self.vae_seeds}")
        return self

    def cem(self) -> CEMConfig:
        """The planner's own :class:`CEMConfig`."""
        return CEMConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(CEMConfig)})

    def episodes_config(self):
        """The task's :class:`envs.task.EpisodesConfig` of these settings (a method, not ``episodes``:
        highway's episode count is a field of that name)."""
        cls = self.EPISODES
        return cls(**{f.name: getattr(self, f.name) for f in dataclasses.fields(cls)})


@functools.lru_cache(maxsize=None)
def eval_config_class(episodes_cls: type) -> type:
    """:class:`EvalConfig` with the task's episode fields (``evaluate.trials``, ``evaluate.episodes``)."""
    cls = type(f"EvalConfig_{episodes_cls.__name__}", (EvalConfig, episodes_cls),
               {"EPISODES": episodes_cls, "__annotations__": {}, "__module__": __name__,
                "__qualname__": f"EvalConfig_{episodes_cls.__name__}", "__reduce__": _reduce_eval_config})
    return dataclasses.dataclass(frozen=True)(cls)


def _reduce_eval_config(self):
    # the class is made at run time, so pickle (worker processes) cannot look it up by name: it is
    # rebuilt from the task's episodes class, which can
    return _rebuild_eval_config, (self.EPISODES, {f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


def _rebuild_eval_config(episodes_cls: type, values: dict):
    return eval_config_class(episodes_cls)(**values)


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """Report (stage ``report``): figure resolution and how the intervals are computed
    (``interval``: ``cluster_t``, the t interval over VAE seeds' means, or
    ``hierarchical_bootstrap``; :mod:`mqvae_jax.experiment.stats`)."""

    dpi: int = 110
    interval: str = "cluster_t"

    def validate(self):
        require(20 <= self.dpi <= 2000, "dpi", f"must be in [20, 2000], got {self.dpi}")
        require(self.interval in INTERVALS, "interval", f"must be one of {list(INTERVALS)}, got {self.interval!r}")
        return self


#: The sections of a :class:`RunConfig`, in pipeline order.
SECTIONS = ("collect", "methods", "train", "analyze", "world", "evaluate", "report")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One pipeline run of ``task``. ``label`` is printed at the top of the report (honest preset
    naming); ``seed`` moves every random stream of the run (:func:`~mqvae_jax.experiment.config.run_seed`).
    Build one with :func:`run_config` (the task's section classes) or a preset."""

    task: str = ""
    preset: str = "quick"
    seed: int = 0
    label: str = ""
    collect: Any = None
    methods: MethodsConfig = MethodsConfig()
    train: TrainStageConfig = TrainStageConfig()
    analyze: AnalyzeConfig = AnalyzeConfig()
    world: WorldStageConfig = WorldStageConfig()
    evaluate: Any = None
    report: ReportConfig = ReportConfig()

    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def qvae_config(self, method: str) -> QVAEConfig:
        """Validated :class:`QVAEConfig` of ``method``."""
        return getattr(self.methods, method).validate()

    def combos(self) -> list[tuple[str, str]]:
        """``[(method, masking)]`` of ``evaluate.combos``."""
        return [tuple(c.split(":", 1)) for c in self.evaluate.combos]

    def replace(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, **changes)


def task_of(name: str):
    """The task ``name`` (:mod:`envs.registry`); an unknown name is a :class:`ConfigError` on ``task``."""
    try:
        return get_task(name)
    except UnknownTaskError as e:
        raise ConfigError("task", str(e)) from None


def task_stages(cfg: "RunConfig") -> tuple[str, ...]:
    """The stages a run of ``cfg``'s task has: all six, or without train-world and evaluate for a
    task without control (:attr:`envs.task.Task.control`)."""
    if task_of(cfg.task).control:
        return STAGES
    return tuple(s for s in STAGES if s not in ("train-world", "evaluate"))


def section_classes(task) -> dict[str, type]:
    """The class of every section of a run of ``task`` (an :class:`envs.task.Task`)."""
    return {"collect": task.collect_config, "methods": MethodsConfig, "train": TrainStageConfig,
            "analyze": AnalyzeConfig, "world": WorldStageConfig, "evaluate": eval_config_class(task.episodes_config),
            "report": ReportConfig}


def run_config(task) -> RunConfig:
    """The default :class:`RunConfig` of ``task`` (its section classes' defaults; the action box
    is the task's)."""
    cls = section_classes(task)
    a = task.action
    ev = cls["evaluate"](action_dim=a.dim, action_low=a.low, action_high=a.high)
    return RunConfig(task=task.name, collect=cls["collect"](), evaluate=ev)
