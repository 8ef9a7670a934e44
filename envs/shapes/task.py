"""shapes as a pipeline task (:class:`envs.task.Task`): a static known-factor benchmark in the
spirit of dSprites, with colour, rendered by :mod:`envs.shapes.render` (shipped, no download).

The dataset's tuples are single images: the next observation is the same one, the action a zero
of size 1, the reward 0, every tuple its own episode (``done``, ``step`` 0). Its ``state`` is the
six factors (:data:`envs.shapes.render.FACTORS`), so analyze probes every VAE seed's latent dims
against them; the task has no closed loop (``control = False``), so a run is collect, train-vae,
analyze and report.

The vector observation (``collect.vector``): ``"position"`` (default) gives the shape's (x, y),
a second observation class like the paper's arm state or ego velocity, in the paper's class order
(vector, image). ``"none"`` gives a constant 1-D zero: the networks always have a vector branch,
and a constant input adds a constant to the encoder's first layer (a bias), so it tells the
encoder nothing. In the loss it is not neutral: the decoder fits the constant ever more
sharply, so ``ln p(x_vec|z)`` grows without carrying any factor (without bound under the default
``gaussian_predicted`` vector likelihood, whose log-std has no floor), and in Eq. (23) its power
``p(x_vec|z)^(1-q_1)`` multiplies the image term. So with ``"none"`` every method is trained on
the image class alone: :func:`image_only_overrides` gives the ``--set`` overrides
(``class_names=img`` and the image's ``q_c`` and ``zeta``), which keep Eq. (27)'s
equality of the two-class settings.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar

import numpy as np

from envs.shapes import render as R
from envs.task import ActionSpec, CollectConfig, EpisodesConfig, ObservationSpec, ReportSpec, Task, require
from mqvae_jax.core.data import SPLITS, save_dataset

#: Dataset sizes (train, val, test) of the collection presets. quick: a CPU run in minutes, and
#: 600 tuples for each probe's held-out score (the last 20 % of the training split). paper: 50,000
#: training images cover the six independent factors densely (a 20-bin histogram of two factors,
#: the MIG estimate's, holds 125 images per cell; its bias, (bins - 1)^2 / 2N nats, is 0.004 nats
#: against a factor entropy of ln 20 = 3 nats) and give every probe 10,000 held-out images;
#: images and next images together are 1.3 GB in memory.
SIZES = {"quick": (3_000, 300, 300), "paper": (50_000, 2_000, 2_000)}
VECTORS = ("position", "none")
ENV_VERSION = "shapes-1"
LATENT_DIM = 16
#: The highway table (Table 1): the same observation sizes (a 64x64x3 image and a 2-D
#: vector), so its q-VAE, on the equality of Eq. (27) (beta / (1 - q) = zeta_c / (1 - q_c) =
#: 1000), and its (beta-)VAE rows (gamma = beta where the table leaves it blank).
QVAE_TABLE = {
    "vae": {"q": 1.0, "q_c": (1.0, 1.0), "zeta": (50.0, 1.0), "beta": 1.0, "gamma": 1.0},
    "beta_vae": {"q": 1.0, "q_c": (1.0, 1.0), "zeta": (50.0, 1.0), "beta": 0.3, "gamma": 0.3},
    "qvae": {"q": 0.99, "q_c": (0.99, 0.999), "zeta": (10.0, 1.0), "beta": 10.0, "gamma": 3.0},
}
#: What the report sets beside this run's numbers: there is no paper run of this benchmark; the
#: ideal is one active dim per factor, and its minimal realization is its factor count.
PAPER = {
    "latent_dim": LATENT_DIM,
    "active_dims": {m: f"{len(R.FACTORS)} ideally (one per factor; no paper run)" for m in QVAE_TABLE},
    "minimal_realization": f"{len(R.FACTORS)}: the benchmark's factors ({', '.join(R.FACTORS)})",
    "realization_claim": "no paper claim on this benchmark; the ideal: one active dim per factor",
    "iterations": "no control",
    "success": "no control",
}

#: analyze's fit of the simulator's minimal realization (:func:`mqvae_jax.core.latent.minimal_factors`)
#: is skipped: it asks which factors predict the next state and the reward, and with a next
#: state equal to the state and a zero reward every subset predicts itself, so it would report
#: 0 factors. The benchmark's minimum is all of its factors, by construction.
NO_MINIMAL_FIT = {"minimal_steps": 0}


@dataclasses.dataclass(frozen=True)
class ShapesCollectConfig(CollectConfig):
    """The shapes dataset: the preset's sizes (:data:`SIZES`) or ``sizes``, and the vector
    observation ``vector`` (:data:`VECTORS`; see the module docstring)."""

    vector: str = "position"
    PRESETS: ClassVar[tuple[str, ...]] = tuple(SIZES)

    def validate(self):
        super().validate()
        require(self.vector in VECTORS, "vector", f"must be one of {list(VECTORS)}, got {self.vector!r}")
        return self


@dataclasses.dataclass(frozen=True)
class ShapesEpisodes(EpisodesConfig):
    """No episodes: the benchmark has no closed loop. The evaluate section exists (every run
    config has one) with the base fields only."""


def vector_of(factors: np.ndarray, vector: str) -> np.ndarray:
    """``[N, Dv]`` float32 vector observation of factor rows: (x, y) or a constant 1-D zero."""
    if vector == "position":
        return np.asarray(factors[:, [R.FACTORS.index("x"), R.FACTORS.index("y")]], np.float32)
    if vector == "none":
        return np.zeros((factors.shape[0], 1), np.float32)
    raise ValueError(f"vector: must be one of {list(VECTORS)}, got {vector!r}")


def make_split(factors: np.ndarray, vector: str) -> dict:
    """One split of static tuples from factor rows (the :mod:`mqvae_jax.core.data` arrays): next
    observation = observation, zero action and reward, each tuple its own one-step episode."""
    n = factors.shape[0]
    img, vec = R.render(factors), vector_of(factors, vector)
    state = np.asarray(factors, np.float32)
    return {"img": img, "vec": vec, "action": np.zeros((n, ShapesTask.action.dim), np.float32), "next_img": img,
            "next_vec": vec, "reward": np.zeros(n, np.float32), "done": np.ones(n, bool),
            "episode": np.arange(n, dtype=np.int32), "step": np.zeros(n, np.int32), "state": state,
            "next_state": state}


def image_only_overrides(methods=QVAE_TABLE) -> list[str]:
    """``--set`` overrides training every method on the image class alone (for ``collect.vector=none``):
    ``class_names=img`` and the image class's ``q_c`` and ``zeta`` (the last of each), so a
    q-VAE on Eq. (27)'s equality stays on it."""
    out = ["collect.vector=none"]
    for m, s in methods.items():
        out += [f"methods.{m}.class_names=img", f"methods.{m}.q_c={s['q_c'][-1]}", f"methods.{m}.zeta={s['zeta'][-1]}"]
    return out


class ShapesTask(Task):
    """A known-factor representation benchmark: one coloured shape per 64x64 image, six
    independent uniform factors, no dynamics and no control."""

    name = "shapes"
    observation = ObservationSpec((R.SIZE, R.SIZE, 3), ("x [1]", "y [1]"))
    action = ActionSpec(1, -1.0, 1.0, ("none",))
    factors = R.FACTORS
    minimal_factors = R.FACTORS  # independent factors: the minimum is all of them, by construction
    collect_config = ShapesCollectConfig
    episodes_config = ShapesEpisodes
    control = False
    report = ReportSpec(latent_figure="", control_figure="survival", iterations=None, claims=(),
                        paper=PAPER)

    def episode_count(self, episodes: ShapesEpisodes) -> int:
        return 0

    def collect(self, out_dir, config: ShapesCollectConfig, seed: int, progress: bool = True) -> dict:
        """Render every split (a few seconds for the paper's 54,000 images); each split has its
        own random stream of ``seed``, so a split's images do not depend on the others' sizes."""
        sizes = config.split_sizes() or dict(zip(SPLITS, SIZES[config.preset]))
        streams = np.random.SeedSequence(seed).spawn(len(SPLITS))
        splits = {s: make_split(R.sample_factors(np.random.default_rng(ss), sizes[s]), config.vector)
                  for s, ss in zip(SPLITS, streams)}
        meta = {"task": self.name, "preset": config.preset, "seed": int(seed), "env_version": ENV_VERSION,
                "state_names": list(R.FACTORS), "shapes": list(R.SHAPES), "vector": config.vector,
                "factor_ranges": {k: list(v) for k, v in R.RANGES.items()}}
        save_dataset(Path(out_dir), splits, meta)
        return {**meta, "sizes": sizes}

    def evaluation(self, episodes, collect):
        raise NotImplementedError("shapes is a static representation benchmark without a closed loop "
                                  "(Task.control = False): it has no evaluation episodes; its stages are "
                                  "collect, train-vae, analyze and report")

    def paper_settings(self) -> dict:
        return {
            "label": "shapes benchmark settings (no paper run: Table 1's methods, Table A3's training)",
            "collect": {"preset": "paper", "seed": 0, "vector": "position"},
            "methods": QVAE_TABLE,
            # |Z| = 16: room to spare over the 6 factors (the paper's |Z| is about 6x its tasks'
            # minimum: 30 for 5, 50 for 8), so a method that keeps every dim is told from one that prunes, while the
            # plane's many runs stay affordable. 100 epochs of 50,000 images at Table A3's
            # batch 256: 19,500 t-Adam steps (ours, not tuned).
            "train": {"methods": tuple(QVAE_TABLE), "num_seeds": 25, "epochs": 100, "latent_dim": LATENT_DIM},
            "analyze": NO_MINIMAL_FIT,
            # world and evaluate are never run (no closed loop); they are small valid sections
            "world": {"dyn_hidden": (8, 8), "rew_hidden": (8, 8), "epochs": 1, "horizon": 1},
            "evaluate": {"combos": ("beta_vae:unmasked", "qvae:masked"), "horizon": 1, "max_steps": 1},
        }

    def preset_settings(self, preset: str) -> dict:
        if preset == "quick":
            # 3,000 images at the generic batch 32: 24 epochs are 2,250 steps per seed
            return {"collect": {"preset": "quick"}, "train": {"methods": ("beta_vae", "qvae"), "epochs": 24},
                    "analyze": NO_MINIMAL_FIT}
        return {"analyze": NO_MINIMAL_FIT}

    def describe_collection(self, config: ShapesCollectConfig) -> str:
        vec = ("the shape's (x, y) position" if config.vector == "position"
               else "a constant zero (`collect.vector = none`: the image alone carries the factors)")
        ranges = ", ".join(f"{k} in [{lo:.3g}, {hi:.3g})" for k, (lo, hi) in R.RANGES.items())
        return (f"Rendered (`envs/shapes/render.py`): one shape of {', '.join(R.SHAPES)} per 64x64 image, "
                f"independent uniform factors ({ranges}); vector observation: {vec}. Static tuples: the next "
                "observation is the same image, so the simulator's minimal realization is every factor.")
