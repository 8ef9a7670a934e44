"""Training the VAE family: many seeds in one jitted, vmapped program, checkpoints, loading."""
