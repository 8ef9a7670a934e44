"""``python -m mqvae_jax ...`` is the ``mqvae`` command."""

import sys

from mqvae_jax.experiment.cli import main

sys.exit(main())
