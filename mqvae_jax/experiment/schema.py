"""The typed schema of a run: one dataclass per stage's section and :class:`RunConfig`.

Every field's type drives the one override parser (:func:`mqvae_jax.experiment.config.apply_overrides`)
and its rule lives in :func:`mqvae_jax.experiment.config.validate`; the presets are in
:mod:`mqvae_jax.experiment.presets`.
"""

from __future__ import annotations

import dataclasses
import json


@dataclasses.dataclass
class CollectConfig:
    """Dataset collection (stage ``collect``).

    ``preset``: the environment's own collection preset (``envs.<task>.collect(preset=...)``:
    ``quick`` or ``paper``); ``sizes``: ``(train, val, test)`` tuple counts replacing the
    preset's, or empty to keep them; ``seed``: an offset of the dataset's seed only (the dataset is
    collected with ``run_seed(cfg, "collect")`` = the run's ``seed`` + this; so ``--set seed=3``
    changes every random stream of the run, dataset included, and ``--set collect.seed=1``
    changes the dataset alone). ``explore_prob``
    (stretch-reach only): per-step probability of a uniform random action instead of the
    feedback controller's (our addition to the paper's collector, see
    ``envs.stretch_reach.collect``; 0 reproduces the paper's; highway's expert has its own
    N(0, I) action noise, so it must be 0 there). ``random_goal_prob`` (stretch-reach only):
    per-episode probability that the controller steers toward a random workspace point instead
    of the target (ours; 0 is the paper's collector). ``workers`` (highway only): worker processes
    collecting in parallel, 0 for the machine's core count, 1 for the serial collector; it does
    not change the data, so it is left out of the stage's hash (a collection killed by a
    timeout resumes with any value). ``camera_*`` (stretch-reach only): a real camera's
    exposure gain, per-episode lighting jitter and per-pixel sensor noise on the rendered image
    (docs/stretch_reach.md, "Minimal realization: measurements"); the defaults are the clean
    render.
    """

    preset: str = "quick"
    sizes: tuple[int, ...] = ()
    seed: int = 0
    explore_prob: float = 0.0
    random_goal_prob: float = 0.0
    workers: int = 0
    camera_exposure: float = 1.0
    camera_light_jitter: float = 0.0
    camera_sensor_noise: float = 0.0

    def env_options(self) -> dict:
        """The stretch-reach camera options (:data:`envs.stretch_reach.env.DEFAULT_OPTIONS`:
        ``exposure``, ``light_jitter``, ``sensor_noise``) that differ from the clean render; the
        same options render the evaluation's observations."""
        opts = {"exposure": self.camera_exposure, "light_jitter": self.camera_light_jitter,
                "sensor_noise": self.camera_sensor_noise}
        return {k: float(v) for k, v in opts.items() if v != {"exposure": 1.0}.get(k, 0.0)}


@dataclasses.dataclass
class MethodConfig:
    """q-VAE hyperparameters of one method (eq. ``mqvae``); see :class:`mqvae_jax.core.losses.QVAEConfig`."""

    q: float = 1.0
    q_c: tuple[float, ...] = (1.0, 1.0)
    zeta: tuple[float, ...] = (50.0, 1.0)
    beta: float = 1.0
    gamma: float = 1.0

    def to_qvae(self):
        from mqvae_jax.core.losses import QVAEConfig

        return QVAEConfig(q=self.q, q_c=tuple(self.q_c), zeta=tuple(self.zeta), beta=self.beta, gamma=self.gamma)


@dataclasses.dataclass
class MethodsConfig:
    """The three methods' hyperparameters (``methods.vae``, ``methods.beta_vae``, ``methods.qvae``)."""

    vae: MethodConfig = dataclasses.field(default_factory=MethodConfig)
    beta_vae: MethodConfig = dataclasses.field(default_factory=MethodConfig)
    qvae: MethodConfig = dataclasses.field(default_factory=MethodConfig)


@dataclasses.dataclass
class TrainStageConfig:
    """VAE training (stage ``train-vae``, Table learn): ``num_seeds`` models per method, the
    median one kept. ``max_train`` > 0 subsamples the training split (CPU presets).
    ``compute_dtype``: ``"float32"`` (the paper) or ``"bfloat16"`` activations during
    training (mixed precision, faster on a GPU; see :class:`mqvae_jax.vae.train.TrainConfig`).
    ``vec_standardize``: standardise the vector observation with the training split's statistics
    (:class:`mqvae_jax.vae.config.TrainConfig`).
    ``workers``: processes training the methods side by side (0: one per method up to the core
    count on a CPU backend; always 1 on an accelerator; :mod:`mqvae_jax.experiment.parallel`); the
    numbers do not depend on it."""

    methods: tuple[str, ...] = ("beta_vae", "qvae")
    num_seeds: int = 25
    epochs: int = 100
    batch_size: int = 256
    learning_rate: float = 1e-4
    latent_dim: int = 30
    k_dof: float = 1.0
    checkpoint_every: int = 10
    keep_checkpoints: int = 2
    max_train: int = 0
    compute_dtype: str = "float32"
    vec_standardize: bool = False
    workers: int = 0


@dataclasses.dataclass
class AnalyzeConfig:
    """Latent analysis (stage ``analyze``): Hoyer sparsity, per-dimension std of encoder means,
    the mask ``std > threshold`` and ``num_recon`` reconstruction samples (Fig. sim_recon).
    ``split``: which dataset split the statistics are computed on (the paper: the training data).

    When the dataset holds the true state (``state`` arrays), ``probe`` says what the latent dims
    hold: for every VAE seed of every method, the linear and MLP probe R^2 of each true factor
    from the active dims and from all dims (:mod:`mqvae_jax.core.latent`; fitted on the first 80 %
    of the training rows, scored on the last 20 %, whole episodes), ``probe_mlp_steps`` Adam
    steps per MLP probe, ``probe_seeds`` seeds per method (0: all); and the simulator's own
    minimal realization (:func:`mqvae_jax.core.latent.minimal_factors`, R^2 loss at most
    ``minimal_max_loss`` per target, ``minimal_steps`` steps per fit; 0 skips it)."""

    threshold: float = 0.15
    num_recon: int = 5
    split: str = "train"
    batch_size: int = 512
    probe: bool = True
    probe_mlp_steps: int = 1500
    probe_seeds: int = 0
    minimal_max_loss: float = 0.005
    minimal_steps: int = 3000


@dataclasses.dataclass
class WorldStageConfig:
    """World models (stage ``train-world``, Tables net_world / learn) on masked and unmasked
    latents; ``horizon`` is the open-loop prediction length of Fig. exp_pred. ``num_seeds``
    world models (own initialisation and batch order) per method and masking: closed-loop
    success varies a lot between world-model seeds, so ``evaluate`` runs every one of them
    and reports the spread (the paper reports one model per combination).

    ``ensemble_size``: each world-model seed is an ensemble of this many models (PETS), each on
    its own bootstrap resample of the training split from its own initialisation, all trained as
    one vmapped program and saved as one file (:mod:`mqvae_jax.world.ensemble`); 1 (the default,
    the paper) is one model on the whole split. How the planner uses the members is
    ``evaluate.propagation`` / ``evaluate.disagreement_penalty``.

    ``standardize_input`` (ours; the paper is silent): fit on latents standardised per dim with
    the training split's mean / std, as model-based RL libraries (mbrl-lib) normalise the
    model's inputs; the saved model takes raw latents (the map is folded into its first layers).

    ``nll_beta`` (ours; default 0, the paper's NLL): train with beta-NLL (Seitzer et al. 2022),
    each dimension's NLL weighted by ``stop_gradient(sigma^(2 beta))``, so that a large predicted
    variance no longer discounts the mean's error in rarely visited states.

    ``workers``: processes training the method x masking combinations side by side (0: one per
    combination up to the core count on a CPU backend; always 1 on an accelerator); the numbers do not
    depend on it."""

    maskings: tuple[str, ...] = ("masked", "unmasked")
    dyn_hidden: tuple[int, ...] = (10, 10)
    rew_hidden: tuple[int, ...] = (10, 10)
    dyn_lr: float = 1e-3
    rew_lr: float = 3e-4
    batch_size: int = 512
    epochs: int = 300
    predict_delta: bool = False
    horizon: int = 5
    num_pred: int = 4
    num_seeds: int = 1
    ensemble_size: int = 1
    standardize_input: bool = False
    nll_beta: float = 0.0
    workers: int = 0


@dataclasses.dataclass
class EvalConfig:
    """Closed-loop control with the real-time CEM (stage ``evaluate``, Tables param_highway /
    param_stretch).

    ``combos``: ``method:masking`` pairs to evaluate. ``budget_s``: the real-time budget per
    control step (0.56 s stretch-reach, 0.1 s highway). ``budget_scale``: the planner gets
    ``budget_s * budget_scale`` of wall time per step, so ``budget_scale = 1 / n`` emulates a
    controller ``n`` times slower than this machine (on a CPU where ``budget_s`` fits every
    iteration for every model, a scale below 1 makes the evaluation budget-bound, so the
    iterations per step can separate the methods). ``cpu_constrained``: plan on the CPU
    even when an accelerator is present (the paper's situation). stretch-reach runs
    ``trials`` episodes at each of ``target_heights``; highway runs ``episodes`` episodes of
    at most ``max_steps`` steps.

    ``iterations_mode``: how many CEM iterations a control step runs. ``"budget"`` (default,
    the paper's): as many as fit ``budget_s``, at most ``max_iterations``; the count depends
    on the machine and its load. ``"fixed"``: exactly ``fixed_iterations`` every step.
    ``"replay"``: at each step the count that run ``replay_from`` (a run folder) recorded at
    the same step of the same episode, so a budgeted run's episodes are reproduced bit for
    bit without its clock. The last two ignore ``budget_s``. ``"calibrate"`` (highway, ours): the
    first ``calibration_episodes`` episodes of each policy and world-model seed run one at a time
    under the budget (the paper's protocol; they alone measure the iterations per step), and
    the median of their per-step counts is the fixed count of the remaining episodes (which
    ``parallel_episodes`` can then run together).

    With ensemble world models (``world.ensemble_size > 1``): ``propagation`` is how a candidate
    travels through the members, ``"expectation"`` (the members' mean state each step) or
    ``"ts_inf"`` (each candidate follows one member for the whole horizon), and
    ``disagreement_penalty`` ``kappa`` scores a candidate ``return - kappa * std`` of the members'
    returns along its trajectory (definitions: :mod:`mqvae_jax.world.ensemble`). With one model
    they must keep their defaults.

    ``parallel_episodes`` (highway, ours; default 1, the paper's one episode at a time): that many
    episodes in flight, every step of all of them planned by one batched CEM call
    (:mod:`mqvae_jax.plan.batched`); each episode's plan is the serial one's for the same
    iteration counts, so it needs ``iterations_mode`` fixed, replay or calibrate (a batch has no
    per-episode clock). What makes the paper's 300 episodes per policy affordable.
    ``env_workers``: simulator processes for those episodes (0: they step in this process);
    it does not change the results.

    ``plan_devices`` (ours; default 1): split each CEM iteration's ``K`` candidates over that many
    devices of the planning backend (:func:`mqvae_jax.plan.policy.plan_devices_of`). XLA:CPU runs
    one plan on one core, so on a CPU this is how the controller's plan uses its other cores: run
    the stage with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (docs/performance.md).
    The split plan equals the one-device plan to float rounding (tests/test_planning.py), so a
    budgeted run gets more iterations, not other plans. One episode at a time only.
    """

    combos: tuple[str, ...] = ("beta_vae:unmasked", "qvae:masked")
    budget_s: float = 0.56
    budget_scale: float = 1.0
    cpu_constrained: bool = False
    num_candidates: int = 10000
    horizon: int = 5
    max_iterations: int = 20
    elite_ratio: float = 0.01
    smoothing: float = 0.4
    init_std: float = 0.5  # a quarter of the [-1, 1] action range
    target_heights: tuple[float, ...] = (0.2, 0.3, 0.4)
    trials: int = 5
    episodes: int = 300
    max_steps: int = 20
    iterations_mode: str = "budget"
    fixed_iterations: int = 0
    replay_from: str = ""
    propagation: str = "expectation"
    disagreement_penalty: float = 0.0
    parallel_episodes: int = 1
    env_workers: int = 0
    calibration_episodes: int = 0
    plan_devices: int = 1


#: ``evaluate.iterations_mode`` values (EvalConfig).
ITERATIONS_MODES = ("budget", "fixed", "replay", "calibrate")


@dataclasses.dataclass
class ReportConfig:
    """Report (stage ``report``): figure resolution."""

    dpi: int = 110


@dataclasses.dataclass
class RunConfig:
    """One pipeline run. ``label`` is printed at the top of the report (honest preset naming)."""

    task: str = "stretch-reach"
    preset: str = "quick"
    seed: int = 0
    label: str = ""
    collect: CollectConfig = dataclasses.field(default_factory=CollectConfig)
    methods: MethodsConfig = dataclasses.field(default_factory=MethodsConfig)
    train: TrainStageConfig = dataclasses.field(default_factory=TrainStageConfig)
    analyze: AnalyzeConfig = dataclasses.field(default_factory=AnalyzeConfig)
    world: WorldStageConfig = dataclasses.field(default_factory=WorldStageConfig)
    evaluate: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    report: ReportConfig = dataclasses.field(default_factory=ReportConfig)

    # ---- helpers
    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def qvae_config(self, method: str):
        """Validated :class:`mqvae_jax.core.losses.QVAEConfig` of ``method``."""
        return getattr(self.methods, method).to_qvae().validate()

    def combos(self) -> list[tuple[str, str]]:
        """``[(method, masking)]`` of ``evaluate.combos``."""
        return [tuple(c.split(":", 1)) for c in self.evaluate.combos]


