"""The paper's settings for stretch-reach, as run-config sections (:meth:`envs.task.Task.paper_settings`).

Table 3 (q-VAE hyperparameters; class order vector, image as in the appendix), Table A1
(|Z| = 30), Table A2 ((10, 10) / (10, 10)), Table A3 (t-Adam, lr 1e-4, batch 256, 25 seeds) and
Table A5 (CEM). Where the paper is silent (epochs, world-model epochs and seeds, trials) the
values are ours and the comments say why.
"""

from __future__ import annotations

#: Table 3. The paper ran no plain VAE on stretch-reach ("insufficient"); provided for
#: sweeps. In the q = 1 rows the table leaves gamma blank: the (beta-)VAE regulariser is
#: beta * KL = -beta (ln p(z) - ln p(z|x)), i.e. gamma = beta.
QVAE_TABLE = {
    "vae": {"q": 1.0, "q_c": (1.0, 1.0), "zeta": (50.0, 1.0), "beta": 1.0, "gamma": 1.0},
    "beta_vae": {"q": 1.0, "q_c": (1.0, 1.0), "zeta": (50.0, 1.0), "beta": 0.3, "gamma": 0.3},
    "qvae": {"q": 0.95, "q_c": (0.95, 0.999), "zeta": (50.0, 1.0), "beta": 50.0, "gamma": 3.0},
}
#: The methods the paper compares on stretch-reach.
METHODS = ("beta_vae", "qvae")
LATENT_DIM = 30  # Table A1
WORLD_NETS = {"dyn_hidden": (10, 10), "rew_hidden": (10, 10)}  # Table A2


def paper_settings(cem: dict) -> dict:
    return {
        "label": "paper settings (Tables 3, A1, A2, A3, A5)",
        # The arm state standardised (ours, not in the paper's tables: with the raw arm state the
        # q-VAE kept no dimension above 0.15 at the paper's schedule and its velocities went
        # unencoded; docs/findings.md). The clean render: the camera model balanced the loss terms
        # but cost the closed loop.
        "collect": {"preset": "paper", "seed": 0, "explore_prob": 0.3},
        "methods": QVAE_TABLE,
        "train": {"methods": METHODS, "num_seeds": 25, "epochs": 300, "latent_dim": LATENT_DIM, "vec_standardize": True},
        # ~10k Adam steps (2,983 tuples: 5 batches of 512 per epoch); fewer left the reward model
        # visibly unconverged in closed loop. Three world-model seeds per combination (ours): two
        # world models on the same latents reached 13/30 and 28/30 targets.
        "world": {**WORLD_NETS, "epochs": 2000, "horizon": cem["horizon"], "num_seeds": 3},
        "evaluate": {**cem, "combos": ("beta_vae:unmasked", "qvae:masked", "beta_vae:masked", "qvae:unmasked"),
                     "target_heights": (0.2, 0.3, 0.4), "trials": 10, "max_steps": 20},
    }


def preset_settings(preset: str) -> dict:
    """stretch-reach's changes for the smaller presets, on top of the generic ones."""
    if preset == "quick":
        return {
            # The paper's 2,983 tuples (6 s to collect on the CPU) and world-model training: with 600
            # tuples no quick policy reached a target.
            "collect": {"preset": "paper"},
            # One VAE seed per method for 48 epochs (~4,500 t-Adam steps) instead of two for 12: about
            # the same CPU time, and the object's height enters the q-VAE's latent between 24 and 48
            # epochs. Three world-model seeds make 18 trials per policy.
            "train": {"num_seeds": 1, "epochs": 48},
            "world": {"num_seeds": 3},
            "evaluate": {"combos": ("beta_vae:unmasked", "qvae:masked"), "trials": 2},
        }
    if preset == "tiny":
        return {"evaluate": {"target_heights": (0.2, 0.4), "trials": 1, "max_steps": 3}}
    return {}
