"""mqvae-jax: modified q-VAE, minimal-realization world models and real-time CEM in JAX."""

__version__ = "0.1.0"
