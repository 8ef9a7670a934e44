"""The paper's mathematics and network modules, with no training loop or file layout.

``tsallis`` (q-log, q-exp, Tsallis divergence), ``distributions`` (continuous Bernoulli,
Gaussian), ``losses`` (Eq. (23), Eq. (27)), ``optim`` (t-Adam), ``latent`` (Hoyer
sparsity, per-dimension std, the mask), ``networks`` (the VAE and the world-model MLPs) and
``data`` (the dataset format every stage reads and writes). Nothing here imports another layer.
"""
