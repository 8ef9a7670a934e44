"""The command-line arguments of the scripts that study one policy of a pipeline run
(``scripts/reward_landscape.py``, ``scripts/planning_gap.py``): the run folder, the VAE method,
the masking and the world-model seed, named as the pipeline names them."""

from __future__ import annotations

import argparse
from pathlib import Path


def policy_parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("run", type=Path, help="pipeline run folder (after train-world)")
    p.add_argument("--method", default="beta_vae")
    p.add_argument("--masking", default="unmasked", choices=("masked", "unmasked"))
    p.add_argument("--world-seed", type=int, default=0)
    return p
