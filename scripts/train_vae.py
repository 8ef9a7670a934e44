#!/usr/bin/env python
"""Train VAE / beta-VAE / q-VAE over many seeds (same as ``mqvae train-vae``).

    python scripts/train_vae.py --data data/highway --out runs/highway_qvae \
        --task highway --method qvae --seeds 25 --epochs 100 [--set beta=10 ...]
"""

import sys

from mqvae_jax.experiment.train_cli import cli_main

if __name__ == "__main__":
    sys.exit(cli_main())
