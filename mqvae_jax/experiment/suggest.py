"""Suggestions for a mistyped name (a command, a preset, a task): standard library only, so that
``mqvae`` can suggest a command before it imports JAX."""

from __future__ import annotations

import difflib
from typing import Iterable


def did_you_mean(word: str, choices: Iterable) -> str:
    """`` (did you mean 'run'?)`` for the closest of ``choices`` to a mistyped ``word``, else ``""``."""
    close = difflib.get_close_matches(word, [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""
