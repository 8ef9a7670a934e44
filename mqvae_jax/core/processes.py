"""What worker processes of this project share: the cores to spread over, the environment a
``spawn``-ed worker starts with, and the parent's persistent XLA compilation cache handed to it.

Used by the highway collector's simulator workers (``envs.highway.vector``) and by the stages'
job workers (``mqvae_jax.experiment.parallel``).
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def compile_cache_env() -> dict:
    """The variables that point a worker's JAX at the parent's persistent compilation cache,
    if the parent uses one (then only the first process compiles a program)."""
    jax = sys.modules.get("jax")
    if jax is None or not jax.config.jax_compilation_cache_dir:
        return {}
    return {"JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(jax.config.jax_persistent_cache_min_compile_time_secs)}


@contextmanager
def environ(values: dict):
    """``os.environ`` updated with ``values`` inside the block (a ``spawn``-ed process started
    there copies it), restored after."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
