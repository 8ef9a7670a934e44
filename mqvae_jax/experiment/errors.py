"""How the command-line tools report the project's errors: one line naming the field or file and
the rule, and an exit code per kind of error (docs/pipeline.md lists them). ``--debug`` shows
the traceback instead."""

from __future__ import annotations

import contextlib
import sys

#: Exit codes by kind; the first matching class wins (subclasses before their bases).
EXIT_CODES = {
    "ok": 0,
    "config": 2,      # ConfigError, SparsityConditionError, a config ValueError; argparse's usage errors
    "dataset": 3,     # DatasetError: a dataset file missing, malformed or holding invalid values
    "checkpoint": 4,  # CheckpointError, WorldModelError: a saved model / checkpoint missing, corrupt or foreign
    "training": 5,    # TrainingError: training cannot start or produced no model (every seed diverged)
    "stage": 6,       # StageError: an upstream stage is missing, or a stage's outputs are invalid
    "locked": 7,      # LockError: another command is working in the run folder
}


def _kinds():
    from mqvae_jax.core.data import DatasetError
    from mqvae_jax.experiment.lock import LockError
    from mqvae_jax.experiment.stages import StageError
    from mqvae_jax.vae.config import CheckpointError, TrainingError
    from mqvae_jax.world.model import WorldModelError

    return ((LockError, "locked"), (DatasetError, "dataset"), (CheckpointError, "checkpoint"),
            (WorldModelError, "checkpoint"), (TrainingError, "training"), (StageError, "stage"),
            (ValueError, "config"))  # ConfigError and SparsityConditionError are ValueErrors


def error_kind(e: BaseException) -> str | None:
    """The :data:`EXIT_CODES` kind of a project error, or None for anything else (a bug)."""
    for cls, kind in _kinds():
        if isinstance(e, cls):
            return kind
    return None


def one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


class CLIExit(Exception):
    """Raised inside :func:`cli_errors` to leave with a code; ``code`` is the exit status."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


@contextlib.contextmanager
def cli_errors(prog: str, debug: bool = False):
    """Turn the project's errors raised in the block into ``prog: error: <one line>`` on stderr
    and :class:`CLIExit` with the kind's exit code; other exceptions (bugs) and ``--debug`` keep
    the traceback."""
    try:
        yield
    except Exception as e:  # noqa: BLE001 -- classified below, re-raised when not ours
        kind = error_kind(e)
        if kind is None or debug:
            raise
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        raise CLIExit(EXIT_CODES[kind]) from None
