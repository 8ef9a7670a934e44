"""How the command-line tools report the project's errors: one line naming the field or file and
the rule, and an exit code per kind of error (docs/pipeline.md lists them). ``--debug`` shows
the traceback instead."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import re
import sys

from mqvae_jax.core.data import DatasetError
from mqvae_jax.experiment.suggest import did_you_mean
from mqvae_jax.core.losses import QVAEConfigError
from mqvae_jax.vae.config import CheckpointError, TrainingError
from mqvae_jax.world.model import WorldModelError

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


class ConfigError(ValueError):
    """An invalid run config; ``key`` is the dotted name of the offending field."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}")


def field_error(section: str, e: Exception, cls) -> ConfigError:
    """A config dataclass's own ``ValueError("field: rule")`` as ``section.field: rule`` (``e.field``
    when the error names it, else the message's head when it is a field of ``cls``)."""
    field = getattr(e, "field", None)
    text = str(e)
    head, _, rule = text.partition(": ")
    names = {f.name for f in dataclasses.fields(cls)}
    field = field if field in names else head if head in names else None
    if field is None:
        return ConfigError(section, text)
    return ConfigError(f"{section}.{field}" if section else field, rule if head == field else text)


class StageError(RuntimeError):
    """A stage cannot run (a missing or mismatched upstream stage, a bad artifact)."""


class LockError(RuntimeError):
    """The run folder is locked by another live process."""


def _kinds():
    return ((LockError, "locked"), (DatasetError, "dataset"), (CheckpointError, "checkpoint"),
            (WorldModelError, "checkpoint"), (TrainingError, "training"), (StageError, "stage"),
            (QVAEConfigError, "config"), (ValueError, "config"))  # ConfigError is a ValueError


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


#: Third-party loggers whose warnings repeat what the project reports itself: tensorboardX warns
#: "NaN or Inf found in input tensor" for each non-finite scalar a diverged seed logs (the event
#: files keep such values on purpose; the divergence is named once, by the stage).
QUIET_LOGGERS = ("tensorboardX.x2num",)


@contextlib.contextmanager
def quiet_library_warnings(debug: bool = False):
    """Silence the warnings of :data:`QUIET_LOGGERS` for the block, unless ``debug``."""
    if debug:
        yield
        return
    loggers = [logging.getLogger(name) for name in QUIET_LOGGERS]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


class Parser(argparse.ArgumentParser):
    """The commands' argument parser: argparse's, with a suggestion for a mistyped choice
    (``--preset quik``: "did you mean 'quick'?"). Every flag of a command has a help text
    (tests/test_cli.py checks it)."""

    def error(self, message: str):
        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if m:
            message += did_you_mean(m[1], re.findall(r"'([^']*)'", m[2]))
        super().error(message)
