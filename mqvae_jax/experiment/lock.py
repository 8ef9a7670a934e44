"""One writer per run folder: an exclusive lock file ``DIR/.mqvae.lock``.

``mqvae run``, the stage commands and ``mqvae train`` hold it while they work in ``DIR``; a
second command on the same folder is refused at once with one line naming the holder (pid,
host, start time, command) instead of "resuming" the first one's half-written files.

The lock is a file created with ``O_CREAT | O_EXCL`` (atomic on local file systems) holding
JSON ``{pid, host, started, command, pid_start}``. A lock whose holder is gone is *stale*
and is taken over: on this host when its pid no longer runs, or runs but started at another
time (``pid_start``, the process start time from ``/proc``, guards against a reused pid). A
lock from another host cannot be checked from here; the error says so and names the file to
delete once that process is known to be gone. The lock is re-entrant within a process
(``mqvae run`` holds it while each stage takes it again).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from pathlib import Path

LOCK_NAME = ".mqvae.lock"
_HELD: dict[str, int] = {}  # resolved folder -> nesting depth, in this process


class LockError(RuntimeError):
    """The run folder is locked by another live process."""


def _pid_start(pid: int) -> str | None:
    """Start time of ``pid`` (clock ticks since boot, field 22 of /proc/PID/stat), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # fields after "(comm)": state is field 3


def _alive(pid: int, pid_start: str | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists (another user's)
    now = _pid_start(pid)
    return pid_start is None or now is None or now == pid_start


def holder(folder) -> dict | None:
    """The lock record of ``folder``, or None when it is not locked (or the file is unreadable)."""
    try:
        return json.loads((Path(folder) / LOCK_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def describe(rec: dict) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(rec.get("started", 0)))
    return f"pid {rec.get('pid')} on {rec.get('host')} since {started} ({rec.get('command', '?')})"


def _is_stale(rec: dict | None) -> bool:
    if rec is None:
        return False  # being written this instant by its creator: not stale
    if rec.get("host") != socket.gethostname():
        return False
    try:
        return not _alive(int(rec["pid"]), rec.get("pid_start"))
    except (KeyError, TypeError, ValueError):
        return True  # a record without a pid protects nothing


def acquire(folder, command: str | None = None) -> Path:
    """Take the lock of ``folder`` (created if needed) or raise :class:`LockError`."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LockError(f"{folder}: is a file, not a run folder")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    rec = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
           "pid_start": _pid_start(os.getpid()), "command": command or " ".join(sys.argv)}
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            other = holder(folder)
            if other is None:  # created but not yet written: give its writer a moment
                time.sleep(0.05)
                other = holder(folder)
            if _is_stale(other):
                print(f"[lock] {path}: taking over a stale lock of {describe(other)} (no longer running)",
                      file=sys.stderr)
                # Rename before deleting so that two processes taking over the same stale lock
                # cannot both delete and re-create it: only one rename succeeds.
                aside = path.with_name(f"{LOCK_NAME}.stale.{os.getpid()}")
                try:
                    os.replace(path, aside)
                    if holder_at(aside) == other:
                        aside.unlink()
                    else:  # a new lock slipped in between: put it back and retry
                        os.replace(aside, path)
                except FileNotFoundError:
                    pass
                continue
            if other is None:
                raise LockError(f"{folder}: locked ({path} exists but is unreadable); delete it if no mqvae "
                                f"command is running on this folder")
            where = "" if other.get("host") == socket.gethostname() else \
                f"; it is on another host, delete {path} once that process has ended"
            raise LockError(f"{folder}: in use by {describe(other)}{where}")
        with os.fdopen(fd, "w") as f:
            json.dump(rec, f)
        return path
    raise LockError(f"{folder}: could not take the lock {path} (contended)")


def holder_at(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def release(folder) -> None:
    """Remove the lock of ``folder`` if this process holds it."""
    path = Path(folder) / LOCK_NAME
    rec = holder(folder)
    if rec is not None and rec.get("pid") == os.getpid() and rec.get("host") == socket.gethostname():
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def run_folder_lock(folder, command: str | None = None):
    """Hold the lock of ``folder`` for the ``with`` block (re-entrant within a process)."""
    key = str(Path(folder).absolute())
    if _HELD.get(key):
        _HELD[key] += 1
        try:
            yield Path(folder) / LOCK_NAME
        finally:
            _HELD[key] -= 1
        return
    path = acquire(folder, command)
    _HELD[key] = 1
    try:
        yield path
    finally:
        _HELD.pop(key, None)
        release(folder)
