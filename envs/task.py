"""The task interface: everything the experiment layer asks of a task, as one object.

A task is one package under ``envs/`` with a :class:`Task` subclass and one line in
:mod:`envs.registry`. The experiment layer (``mqvae_jax.experiment``) never names a task: it reads
the task's observation and action specs, its collection settings (:class:`CollectConfig`) and
collector, its evaluation episodes (:class:`EpisodesConfig`, :class:`Evaluation`), the paper's
settings for it (:meth:`Task.paper_settings`, the presets) and what its report adds
(:class:`ReportSpec`, including the paper's control claims as :class:`ControlClaim` rows).

Configs here are frozen dataclasses that validate themselves: a rule broken raises
``ValueError("field: rule")``, which the run config turns into ``section.field: rule``.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any, ClassVar, Mapping, Sequence

#: The evaluation record's vocabulary, whatever the task: every record holds these.
RECORD_KEYS = ("steps", "success", "total_reward", "mean_reward", "iterations", "mean_iterations")


@dataclasses.dataclass(frozen=True)
class ObservationSpec:
    """A task's observation: a uint8 image ``image_shape`` (H, W, C) and a float vector whose
    components ``vector`` are named with their units (``"y [m]"``: figure axes, docs)."""

    image_shape: tuple[int, int, int]
    vector: tuple[str, ...]

    @property
    def vector_dim(self) -> int:
        return len(self.vector)


@dataclasses.dataclass(frozen=True)
class ActionSpec:
    """A task's action: ``dim`` components in ``[low, high]`` each (the planner's box)."""

    dim: int
    low: float = -1.0
    high: float = 1.0
    names: tuple[str, ...] = ()


def require(cond: bool, field: str, rule: str) -> None:
    """Raise ``ValueError("field: rule")`` unless ``cond`` (every config's validation)."""
    if not cond:
        raise ValueError(f"{field}: {rule}")


def finite_nonnegative(v: float, field: str) -> None:
    require(math.isfinite(v) and v >= 0, field, f"must be finite and >= 0, got {v}")


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What every task's collection config has (stage ``collect``): ``preset`` (the task's own
    dataset sizes, :attr:`Task.dataset_presets`), ``sizes`` (``(train, val, test)`` tuple counts
    replacing the preset's, or empty), ``seed`` (an offset of the dataset's seed only: the
    dataset is collected with the run's seed plus this, so ``--set seed=3`` moves every random
    stream of a run and ``--set collect.seed=1`` the dataset alone). A task adds its own fields
    in a subclass."""

    preset: str = "quick"
    sizes: tuple[int, ...] = ()
    seed: int = 0

    #: Fields that do not change the data (how many processes collect, ...): left out of the stage's hash.
    NOT_HASHED: ClassVar[tuple[str, ...]] = ()
    #: The dataset presets this config may name (a task's subclass sets its own).
    PRESETS: ClassVar[tuple[str, ...]] = ("quick", "paper")

    def __post_init__(self):
        self.validate()

    def validate(self):
        require(self.preset in self.PRESETS, "preset",
                f"must be one of {list(self.PRESETS)} (the task's collection presets), got {self.preset!r}")
        require(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        if self.sizes:
            require(len(self.sizes) == 3 and all(n >= 1 for n in self.sizes), "sizes",
                    f"needs three positive counts (train, val, test) or [] for the preset's, got {list(self.sizes)}")
            require(self.sizes[1] >= 2, "sizes", "the validation split needs >= 2 tuples")
        return self

    def split_sizes(self) -> dict | None:
        """``{"train", "val", "test"}`` counts replacing the preset's, or None."""
        return dict(zip(("train", "val", "test"), (int(n) for n in self.sizes))) if self.sizes else None


@dataclasses.dataclass(frozen=True)
class EpisodesConfig:
    """What every task's evaluation episodes have: at most ``max_steps`` control steps each. A task
    adds how many episodes and which (targets, scenes) in a subclass; these fields sit in the run
    config's ``evaluate`` section."""

    max_steps: int = 20

    def __post_init__(self):
        self.validate()

    def validate(self):
        require(1 <= self.max_steps <= 100_000, "max_steps", f"must be in [1, 100000], got {self.max_steps}")
        return self


@dataclasses.dataclass(frozen=True)
class ControlClaim:
    """One of the paper's control claims, as the report computes it from the episode records.

    ``kind``: ``"rate_above"`` (``combos[0]``'s success rate above ``bound``), ``"rate_difference"``
    (``combos[0]`` succeeds more often than ``combos[1]``), ``"mean_above"`` (``combos[0]``'s mean
    ``value`` above ``bound``; a bound of None is half of ``max_steps``), ``"difference_below"``
    (mean ``value`` of ``combos[0]`` minus ``combos[1]`` below 0), ``"ratio_below"`` (mean ``value``
    of ``combos[0]`` over ``combos[1]`` below ``bound``). ``value``: ``"success"``, ``"steps"`` or
    ``"success_steps"`` (steps of the successful episodes). ``top_group``: only the episodes of
    the largest value of :attr:`Evaluation.group_key` (e.g. the highest target). ``name`` is the
    claim as the report writes it; ``{a}`` / ``{b}`` / ``{top}`` / ``{max_steps}`` are filled in."""

    kind: str
    combos: tuple[str, ...]
    name: str
    paper: str
    value: str = "success"
    bound: float | None = None
    top_group: bool = False
    what: str = ""

    KINDS: ClassVar[tuple[str, ...]] = ("rate_above", "rate_difference", "mean_above", "difference_below",
                                        "ratio_below")


@dataclasses.dataclass(frozen=True)
class ReportSpec:
    """What a task's report adds: the paper's figure number of the latent spectrum (``"9"``
    / ``"13"``; empty for a task the paper does not have), the control figure (``"per_target"``: success, distance, steps and
    iterations per target; ``"survival"``: steps survived and iterations), the iteration claim
    (``iterations = (masked combo, unmasked combo, bound)``), the control claims, and the paper's
    reported numbers (``paper``: ``active_dims``, ``latent_dim``, ``iterations``, ``success``,
    ``iterations`` None and no ``claims`` for a task without control;
    ``minimal_realization``, ``budget_s``, and for highway the world-model ``size``); what a
    success is called (``success_label``) and, for reaching, the distance a success needs at rest."""

    latent_figure: str
    control_figure: str
    iterations: tuple[str, str, float] | None
    claims: tuple[ControlClaim, ...]
    paper: Mapping[str, Any]
    success_label: str = "success rate"
    success_distance_m: float | None = None


class Evaluation(abc.ABC):
    """A task's evaluation episodes, built once per evaluate stage (the simulator compiles once).

    Episodes are numbered ``0 .. count - 1`` in a fixed order; episode ``i`` is the same scene /
    target for every policy, VAE seed and world model (``seed`` fixes them). Records hold
    :data:`RECORD_KEYS` plus the task's own (which episode, final distance, ...)."""

    @property
    @abc.abstractmethod
    def count(self) -> int:
        """Episodes per policy, VAE seed and world model."""

    def groups(self) -> tuple:
        """The values of the task's :attr:`Task.group_key`, in order (empty without grouping)."""
        return ()

    @abc.abstractmethod
    def run(self, policy, seed: int, first: int = 0, count: int | None = None, progress: bool = True) -> list[dict]:
        """Episodes ``first .. first + count - 1`` one at a time. ``policy``: ``reset()`` and
        ``__call__(img uint8 [H, W, C], vec float32 [D]) -> (action, info)``; ``info`` may hold
        ``"iterations"``."""

    @abc.abstractmethod
    def run_parallel(self, policy, counts, seed: int, first: int = 0, count: int | None = None,
                     progress: bool = True, workers: int = 0) -> list[dict]:
        """The same episodes with ``policy.batch`` in flight and one batched plan per step; ``policy``:
        ``batch``, ``reset(slot)``, ``act(imgs [B], vecs [B], counts [B]) -> (actions, info)``;
        ``counts(episode, step)`` is that step's CEM iteration count."""

    @abc.abstractmethod
    def episode_key(self, record: Mapping) -> tuple:
        """What identifies one episode across runs (target and trial, or scene seed)."""


class Task(abc.ABC):
    """One task of the pipeline (see the module docstring). Subclasses set the class attributes and
    implement the methods; :mod:`envs.registry` names them."""

    name: ClassVar[str]
    observation: ClassVar[ObservationSpec]
    action: ClassVar[ActionSpec]
    #: The true-state factors the collector records beside each tuple (the dataset's ``state``).
    factors: ClassVar[tuple[str, ...]]
    #: The task's collection and evaluation-episode configs.
    collect_config: ClassVar[type[CollectConfig]]
    episodes_config: ClassVar[type[EpisodesConfig]]
    report: ClassVar[ReportSpec]
    #: The task's minimal realization when it is known by construction (a benchmark of independent
    #: factors: all of them); None measures it from the data (:func:`mqvae_jax.core.latent.minimal_factors`).
    minimal_factors: ClassVar[tuple[str, ...] | None] = None
    #: Whether the task has a closed loop (world models, evaluation); a representation benchmark
    #: without control runs collect, train-vae, analyze and report only.
    control: ClassVar[bool] = True
    #: The record key that groups the evaluation's episodes (the report's per-target table), or None.
    group_key: ClassVar[str | None] = None
    #: Whether :meth:`Evaluation.run_parallel` can step its simulators in worker processes
    #: (``evaluate.env_workers``); a task whose simulator is vmapped takes none.
    env_workers: ClassVar[bool] = False

    @abc.abstractmethod
    def episode_count(self, episodes: EpisodesConfig) -> int:
        """Evaluation episodes per policy, VAE seed and world model under ``episodes``."""

    @abc.abstractmethod
    def collect(self, out_dir, config: CollectConfig, seed: int, progress: bool = True) -> dict:
        """Collect the dataset (:mod:`mqvae_jax.core.data` format, with the true state) into
        ``out_dir``, resumably where the collector allows; returns its meta."""

    @abc.abstractmethod
    def evaluation(self, episodes: EpisodesConfig, collect: CollectConfig) -> Evaluation:
        """The evaluation episodes (rendered as the dataset was: the same camera / options)."""

    @abc.abstractmethod
    def paper_settings(self) -> dict:
        """The paper's settings for this task as a nested mapping of run-config sections
        (``collect``, ``methods``, ``train``, ``analyze``, ``world``, ``evaluate``) and the top-level
        ``label``; where the paper is silent the task's choices, said so in their comments."""

    def paper_deviations(self) -> dict:
        """The paper preset's changes to settings the paper specifies: ``{"section.key": the paper's
        value}`` (``--preset paper-exact`` sets them back)."""
        return {}

    def preset_settings(self, preset: str) -> dict:
        """This task's changes for a smaller preset (``quick``, ``tiny``) on top of the generic ones,
        in the :meth:`paper_settings` form."""
        return {}

    def describe_collection(self, config: CollectConfig) -> str:
        """One paragraph on how the dataset was collected (the report's Dataset section)."""
        return ""

    def dataset_presets(self) -> Sequence[str]:
        return self.collect_config.PRESETS
