"""Known, harmless messages of third-party packages, silenced where they start.

A new user reads each of these as an error; none of them is one for this project:

* MJX prints ``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...`` on import
  when NVIDIA Warp is absent. The project uses MJX's JAX backend only, never the Warp one.
* brax imports jaxopt, which warns ``JAXopt is no longer maintained`` (a DeprecationWarning);
  brax's generalized pipeline uses it, the stretch-reach env does not.
* SDL (through pygame, which highway-env renders with) prints ``error: XDG_RUNTIME_DIR is
  invalid or not set in the environment`` when that variable is missing; rendering into an
  off-screen surface does not need it.

Only these exact messages are dropped; anything else the imports print passes through.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import warnings

#: Lines printed on import that are dropped (prefixes).
KNOWN_IMPORT_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


@contextlib.contextmanager
def quiet_imports():
    """Import inside this block: the known lines above are dropped from stdout, the jaxopt
    deprecation warning is ignored; every other line is printed as it would have been."""
    buf = io.StringIO()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="JAXopt is no longer maintained", category=DeprecationWarning)
        try:
            with contextlib.redirect_stdout(buf):
                yield
        finally:
            kept = [ln for ln in buf.getvalue().splitlines(keepends=True) if not ln.startswith(KNOWN_IMPORT_LINES)]
            if kept:
                sys.stdout.write("".join(kept))


def ensure_sdl_runtime_dir() -> None:
    """Give SDL a private, valid ``XDG_RUNTIME_DIR`` (mode 0700) when the environment has none,
    so pygame does not print its error line; a valid one already set is left alone."""
    cur = os.environ.get("XDG_RUNTIME_DIR")
    if cur and os.path.isdir(cur) and os.access(cur, os.W_OK):
        return
    path = os.path.join(tempfile.gettempdir(), f"mqvae-xdg-runtime-{os.getuid()}")
    os.makedirs(path, mode=0o700, exist_ok=True)
    os.chmod(path, 0o700)  # SDL wants it private
    os.environ["XDG_RUNTIME_DIR"] = path
