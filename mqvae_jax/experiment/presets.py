"""Every constant of the paper, in one place, and the run presets built from them.

Tables comp_highway / comp_stretch (q-VAE hyperparameters, :data:`QVAE_TABLES`), net_vae (|Z|,
:data:`TASK_LATENT_DIM`), net_world (:data:`WORLD_NETS`), param_highway / param_stretch (CEM and
the real-time budget, :data:`CEM_TABLES`), the numbers the paper reports (:data:`PAPER`, set
beside ours in the report), and the ``tiny`` / ``quick`` / ``paper`` run presets
(:func:`make_config`). Where the paper is silent (epochs, world-model epochs) the values are
ours and say so.
"""

from __future__ import annotations

from mqvae_jax.core.losses import QVAEConfig
from typing import Sequence

from mqvae_jax.experiment.config import (
    MASKINGS, METHODS, PRESET_NAMES, TASKS, AnalyzeConfig, CollectConfig, ConfigError, EvalConfig, MethodConfig,
    MethodsConfig, RunConfig, TrainStageConfig, WorldStageConfig, apply_overrides, validate,
)

#: Table net_vae: the latent size per task.
TASK_LATENT_DIM = {"highway": 50, "stretch-reach": 30}

#: Table net_world: hidden layers of the dynamics and reward networks.
WORLD_NETS = {
    "highway": {"dyn_hidden": (50, 50), "rew_hidden": (20, 10)},
    "stretch-reach": {"dyn_hidden": (10, 10), "rew_hidden": (10, 10)},
}

#: The camera model measured on stretch-reach (``--set collect.camera_*``; the paper's images came
#: from a real camera): exposure gain, per-episode lighting jitter, per-pixel sensor noise. Not in
#: any preset: at the paper's scale it cost the closed loop (docs/stretch_reach.md).
STRETCH_CAMERA = {"camera_exposure": 0.55, "camera_light_jitter": 0.1, "camera_sensor_noise": 0.02}

#: Tables param_highway / param_stretch: CEM (K, H, iterations, elite ratio nu, smoothing eta)
#: and the control period it must fit (10 Hz highway, 0.56 s of stretch-reach's 1 Hz step).
CEM_TABLES = {
    "highway": {"num_candidates": 10_000, "horizon": 10, "max_iterations": 10, "elite_ratio": 0.01,
                "smoothing": 0.4, "budget_s": 0.1},
    "stretch-reach": {"num_candidates": 10_000, "horizon": 5, "max_iterations": 20, "elite_ratio": 0.01,
                      "smoothing": 0.4, "budget_s": 0.56},
}


# Paper presets. Table comp_highway / comp_stretch; class order (vector, image) as in the
# appendix. In the q = 1 rows the table leaves gamma blank: the (beta-)VAE regulariser is
# beta * KL = -beta (ln p(z) - ln p(z|x)), i.e. gamma = beta.
QVAE_TABLES: dict[str, dict[str, QVAEConfig]] = {
    "highway": {
        "vae": QVAEConfig(q=1.0, q_c=(1.0, 1.0), zeta=(50.0, 1.0), beta=1.0, gamma=1.0),
        "beta_vae": QVAEConfig(q=1.0, q_c=(1.0, 1.0), zeta=(50.0, 1.0), beta=0.3, gamma=0.3),
        "qvae": QVAEConfig(q=0.99, q_c=(0.99, 0.999), zeta=(10.0, 1.0), beta=10.0, gamma=3.0),
    },
    "stretch-reach": {
        # The paper ran no plain VAE on stretch-reach ("insufficient"); provided for sweeps.
        "vae": QVAEConfig(q=1.0, q_c=(1.0, 1.0), zeta=(50.0, 1.0), beta=1.0, gamma=1.0),
        "beta_vae": QVAEConfig(q=1.0, q_c=(1.0, 1.0), zeta=(50.0, 1.0), beta=0.3, gamma=0.3),
        "qvae": QVAEConfig(q=0.95, q_c=(0.95, 0.999), zeta=(50.0, 1.0), beta=50.0, gamma=3.0),
    },
}
# Methods the paper compares per task.
PAPER_METHODS = {"highway": ("vae", "beta_vae", "qvae"), "stretch-reach": ("beta_vae", "qvae")}


def qvae_preset(task: str, method: str) -> QVAEConfig:
    """The paper's config for ``task`` in {highway, stretch-reach}, ``method`` in {vae, beta_vae, qvae}."""
    if task not in QVAE_TABLES:
        raise KeyError(f"task: unknown task {task!r}; expected one of {sorted(QVAE_TABLES)}")
    if method not in QVAE_TABLES[task]:
        raise KeyError(f"method: unknown method {method!r}; expected one of {sorted(QVAE_TABLES[task])}")
    return QVAE_TABLES[task][method].validate()


#: The paper's numbers set beside this run's (quoted from the text / tables; None = not given).
PAPER = {
    "highway": {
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
    },
    "stretch-reach": {
        "latent_dim": 30,
        "active_dims": {"qvae": 6, "beta_vae": "no clear cut"},
        # Sec. exp: "in theory ... five dimensions (the 2D arm position and velocity and the
        # z-axis target position)"
        "minimal_realization": "5 in theory (the arm's y, z, vy, vz and the target's z)",
        "iterations": "q-VAE (masked) more than double β-VAE's (unmasked) at every height",
        "success": "β-VAE failed all trials at 0.4 m; q-VAE succeeded in most; q-VAE reached ≈20% sooner",
        "trials": 5,
        "budget_s": 0.56,
    },
}


def _methods_from_paper(task: str) -> MethodsConfig:
    def conv(c):
        return MethodConfig(q=c.q, q_c=tuple(c.q_c), zeta=tuple(c.zeta), beta=c.beta, gamma=c.gamma)

    return MethodsConfig(**{m: conv(QVAE_TABLES[task][m]) for m in METHODS})


def paper_config(task: str) -> RunConfig:
    """The paper's settings for ``task`` (Tables comp_*, net_*, learn, param_*).

    Where the paper is silent (epochs, world-model epochs) the values are our choice and are
    listed as such in docs/pipeline.md.
    """
    if task not in TASKS:
        raise ConfigError("task", f"unknown task {task!r}; expected one of {list(TASKS)}")
    if task == "stretch-reach":
        return RunConfig(
            task=task, preset="paper", label="paper settings (Tables comp_stretch, net_vae, net_world, learn, param_stretch)",
            # The arm state standardised (ours, not in the paper's tables: with the raw arm state the
            # q-VAE kept no dimension above 0.15 at the paper's schedule and its velocities went
            # unencoded; docs/stretch_reach.md, "Minimal realization"). The clean render: the camera
            # model (STRETCH_CAMERA) balanced the loss terms but cost the closed loop.
            collect=CollectConfig(preset="paper", seed=0, explore_prob=0.3),
            methods=_methods_from_paper(task),
            train=TrainStageConfig(methods=PAPER_METHODS[task], num_seeds=25, epochs=300, latent_dim=TASK_LATENT_DIM[task],
                                   vec_standardize=True),
            analyze=AnalyzeConfig(),
            # ~10k Adam steps (2,983 tuples: 5 batches of 512 per epoch); fewer left the reward
            # model visibly unconverged in closed loop (docs/stretch_reach.md).
            # Three world-model seeds per combination (ours): in the paper-preset run of
            # 2026-12-13 two world models on the same latents reached 13/30 and 28/30 targets.
            world=WorldStageConfig(maskings=("masked", "unmasked"), dyn_hidden=WORLD_NETS[task]["dyn_hidden"],
                                   rew_hidden=WORLD_NETS[task]["rew_hidden"], epochs=2000,
                                   horizon=CEM_TABLES[task]["horizon"], num_seeds=3),
            evaluate=EvalConfig(combos=("beta_vae:unmasked", "qvae:masked", "beta_vae:masked", "qvae:unmasked"),
                                **CEM_TABLES[task], target_heights=(0.2, 0.3, 0.4), trials=10, max_steps=20),
        )
    return RunConfig(
        task=task, preset="paper", label="paper settings (Tables comp_highway, net_vae, net_world, learn, param_highway)",
        collect=CollectConfig(preset="paper", seed=0),
        methods=_methods_from_paper(task),
        train=TrainStageConfig(methods=PAPER_METHODS[task], num_seeds=25, epochs=50, latent_dim=TASK_LATENT_DIM[task]),
        analyze=AnalyzeConfig(),
        world=WorldStageConfig(maskings=("masked", "unmasked"), dyn_hidden=WORLD_NETS[task]["dyn_hidden"],
                               rew_hidden=WORLD_NETS[task]["rew_hidden"], epochs=100,
                               horizon=CEM_TABLES[task]["horizon"]),
        evaluate=EvalConfig(combos=tuple(f"{m}:{k}" for m in PAPER_METHODS[task] for k in MASKINGS),
                            **CEM_TABLES[task], episodes=300, max_steps=200),
    )


#: The paper preset's changes to settings the paper specifies, per task: key -> the paper's value.
#: Where the paper is silent (epochs, world-model seeds, trials) the presets' choices are not
#: deviations and stay (docs/pipeline.md lists them).
PAPER_DEVIATIONS = {
    "stretch-reach": {
        # the paper's encoder reads the arm state as measured (ours: standardised; without it the
        # q-VAE kept no dim above 0.15 at the paper's schedule, docs/stretch_reach.md)
        "train.vec_standardize": False,
        # the paper's collector: feedback controller + N(0, 0.025^2) only (ours: a uniform random
        # action in 30 % of the steps; without it no learned model reached a target)
        "collect.explore_prob": 0.0,
    },
    "highway": {},
}


def paper_exact_config(paper: RunConfig) -> RunConfig:
    """The ``paper-exact`` preset: ``paper`` with every :data:`PAPER_DEVIATIONS` entry set back
    to the paper's value."""
    dev = PAPER_DEVIATIONS[paper.task]
    cfg = apply_overrides(paper, [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in dev.items()])
    cfg.preset = "paper-exact"
    cfg.label = ("paper-exact: the paper's settings without our changes to them ("
                 + (", ".join(f"{k}={v}" for k, v in dev.items()) or "none on this task")
                 + "); where the paper is silent, the paper preset's choices")
    return cfg


def make_config(task: str, preset: str = "quick") -> RunConfig:
    """The ``preset`` config for ``task``.

    * ``paper``: the paper's settings (:func:`paper_config`); on stretch-reach with the arm state
      standardised (ours, measured: docs/stretch_reach.md; ``--set train.vec_standardize=false``
      feeds it raw, as the runs before 2026-12-15 did).
    * ``quick``: the README's main job, end to end on a 2-core CPU in about 10 minutes
      (stretch-reach): few seeds, few epochs, a subsampled training set, one trial per
      target height, the paper's CEM and real-time budget. The report labels every
      deviation from the paper.
    * ``paper-exact``: ``paper`` without the changes of ours that alter what the paper specifies
      (:data:`PAPER_DEVIATIONS`), so that the paper's own settings run under their own name.
    * ``tiny``: seconds-scale settings for tests and the walkthrough notebook.
    """
    if preset not in PRESET_NAMES:
        raise ConfigError("preset", f"unknown preset {preset!r}; expected one of {list(PRESET_NAMES)}")
    cfg = paper_config(task)
    if preset == "paper":
        return cfg
    if preset == "paper-exact":
        return paper_exact_config(cfg)
    cfg.preset = preset
    t, w, e = cfg.train, cfg.world, cfg.evaluate
    if preset == "quick":
        cfg.label = "quick: CPU-sized settings (few seeds, epochs and trials), NOT the paper's scale"
        # Few t-Adam steps per seed: a 10x learning rate makes them count (labelled in the report).
        t.num_seeds, t.epochs, t.batch_size, t.learning_rate, t.checkpoint_every = 2, 12, 32, 1e-3, 4
        e.trials, e.episodes = 2, 3
        w.num_seeds = 1
        cfg.analyze.probe_mlp_steps, cfg.analyze.minimal_steps = 500, 1000  # CPU-sized probe fits
        if task == "stretch-reach":
            # The paper's 2,983 tuples (6 s to collect on the CPU) and world-model training: with
            # 600 tuples no quick policy reached a target, with these they do (docs/pipeline.md).
            cfg.collect.preset = "paper"
            # One VAE seed per method for 48 epochs (~4,500 t-Adam steps) instead of two for 12:
            # about the same CPU time, and the object's height enters the q-VAE's latent between 24 and
            # 48 epochs (scored where arm and object move independently, scripts/latent_grid_probe.py;
            # docs/stretch_reach.md). Three world-model seeds make 18 trials per policy.
            t.num_seeds, t.epochs = 1, 48
            w.num_seeds = 3
            e.combos = ("beta_vae:unmasked", "qvae:masked")
        else:
            cfg.collect.preset = "quick"
            # 1,000 tuples are one batch of 512 per epoch: 5k Adam steps
            w.epochs = 5000
            t.methods = ("beta_vae", "qvae")
            e.combos = tuple(f"{m}:{k}" for m in t.methods for k in MASKINGS)
            e.max_steps = 50
        return cfg
    # tiny
    cfg.label = "tiny: test-sized settings, numbers are meaningless"
    cfg.collect.preset, cfg.collect.sizes = "quick", (64, 16, 24)
    t.num_seeds, t.epochs, t.batch_size, t.max_train, t.checkpoint_every = 2, 1, 32, 0, 1
    # one process, so that the tests' tiny runs are the reference the worker-process test compares with
    t.workers = w.workers = 1
    t.methods = ("beta_vae", "qvae")
    t.latent_dim = 8
    cfg.analyze.num_recon = 3
    cfg.analyze.probe_mlp_steps, cfg.analyze.minimal_steps = 50, 50
    w.epochs, w.batch_size, w.num_pred, w.num_seeds = 3, 32, 2, 2
    e.combos = ("beta_vae:unmasked", "qvae:masked")
    e.num_candidates, e.max_iterations, e.trials, e.episodes = 64, 2, 1, 1
    e.horizon = min(e.horizon, 3)
    e.budget_s = 5.0  # generous: tests must not depend on the machine's speed
    e.target_heights = (0.2, 0.4)
    e.max_steps = 3
    e.elite_ratio = 0.1
    w.horizon = 2
    cfg.report.dpi = 60
    return cfg


def cem_config(task: str, **overrides):
    """:class:`~mqvae_jax.plan.cem.CEMConfig` of Table param_* for ``task`` (``overrides`` replace fields)."""
    from mqvae_jax.plan.cem import CEMConfig

    t = {k: v for k, v in CEM_TABLES[task].items() if k != "budget_s"}
    return CEMConfig(**{**t, **overrides})


def world_config(task: str, **overrides):
    """:class:`~mqvae_jax.world.model.WorldModelConfig` with Table net_world's layers for ``task``."""
    from mqvae_jax.world.model import WorldModelConfig

    return WorldModelConfig(**{**WORLD_NETS[task], **overrides})


def config_from_args(task: str, preset: str, overrides: Sequence[str] = ()) -> RunConfig:
    """Preset + overrides, validated (what the CLI does)."""
    return validate(apply_overrides(make_config(task, preset), overrides))
