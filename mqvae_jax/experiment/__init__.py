"""Experiments: the run configuration, the pipeline's stages and run folder, the report, the CLI."""
