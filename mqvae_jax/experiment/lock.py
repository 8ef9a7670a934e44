"""One writer per run folder: an OS file lock on ``DIR/.mqvae.lock``.

``mqvae run``, the stage commands and ``mqvae train`` hold it while they work in ``DIR``; a
second command on the same folder is refused at once with one line naming the holder (pid,
host, start time, command) instead of "resuming" the first one's half-written files.

The lock is an ``flock`` taken through :mod:`filelock`. The kernel drops it when its process
ends, however it ends, so a killed command leaves no lock to clear by hand and there is no
stale-lock rule. An flock carries no data: once it holds the lock, the holder writes who it
is (JSON ``{pid, host, started, command}``) into the side file ``DIR/.mqvae.lock.json``, and a
refused command reads it there. Release removes the side file and then the lock file while
the flock is still held (filelock takes a lock again when its file was unlinked under it, so
two commands cannot each lock one of two files of the same name). A killed holder leaves
both files behind; the next command takes the lock and overwrites the record.

The lock is re-entrant within a process (``mqvae run`` holds it while each stage takes it
again): only the outermost :func:`run_folder_lock` takes and releases it.

Before anything is created, :func:`check_out_dir` refuses a folder that cannot be made or
written (under a file, read-only) in one :class:`ConfigError` line; a folder the lock created
is removed again on release when the command left it empty (a refused command leaves nothing).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

from filelock import FileLock, Timeout

from mqvae_jax.experiment.errors import ConfigError, LockError  # noqa: F401  (raised here, re-exported)

LOCK_NAME = ".mqvae.lock"
HOLDER_NAME = ".mqvae.lock.json"
# How long a command waits for a lock before it is refused: long enough to outlast another
# process's holder() probe (which holds the flock for a fraction of a millisecond), short
# enough to read as "at once".
_WAIT_S = 0.2
# How long a refused command keeps trying while the holder has no record yet (it is starting)
# or no longer has one (it is releasing), before it is refused without a name.
_NO_RECORD_S = 1.0
# resolved folder -> (pid, lock, folders the lock created) of the locks this process holds; a forked
# child inherits the entries of its parent, which is still the holder (release() leaves them to it)
_HELD: dict[str, tuple[int, FileLock, list[Path]]] = {}


def check_out_dir(folder) -> None:
    """Refuse (:class:`ConfigError` on ``--out``) a run folder that cannot be created or written:
    one under a file, or whose nearest existing folder refuses a new file (a probe file is created
    and removed there: permission bits alone do not say, e.g. for root or a read-only mount)."""
    folder = Path(folder)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        what = "is a file, not a run folder" if existing == folder else f"is under {existing}, a file"
        raise ConfigError("--out", f"{folder} {what}")
    try:
        fd, probe = tempfile.mkstemp(prefix=".mqvae-write-probe.", dir=existing)
    except OSError as e:
        where = "" if existing == folder else f" (its folder {existing} exists)"
        raise ConfigError("--out", f"{folder}: cannot write there{where}: {e.strerror}; choose another --out "
                                   "or make it writable") from None
    os.close(fd)
    os.unlink(probe)


def _missing_dirs(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, innermost first."""
    out = []
    while not folder.exists() and folder != folder.parent:
        out.append(folder)
        folder = folder.parent
    return out



def _key(folder) -> str:
    return str(Path(folder).resolve())


def _file_lock(folder: Path) -> FileLock:
    # thread_local=False: the hold is the process's, whichever thread releases it.
    # fallback_to_soft=False: on a file system without flock, filelock would otherwise switch to
    # a marker file that a killed holder leaves behind, the stale lock this module avoids; the
    # OSError (ENOSYS) is raised instead.
    return FileLock(folder / LOCK_NAME, thread_local=False, fallback_to_soft=False)


def _read_record(folder: Path) -> dict | None:
    try:
        rec = json.loads((folder / HOLDER_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


def _write_record(folder: Path, rec: dict) -> None:
    # Written aside and renamed, so that a reader never sees half a record.
    tmp = folder / f"{HOLDER_NAME}.{os.getpid()}"
    tmp.write_text(json.dumps(rec))
    os.replace(tmp, folder / HOLDER_NAME)


def holder(folder) -> dict | None:
    """The record of the process that holds the lock of ``folder``, or None when nobody holds it
    (a killed holder's record left in the folder included) or the holder has not written its
    record yet."""
    folder = Path(folder)
    if _key(folder) in _HELD:
        return _read_record(folder)
    if not (folder / LOCK_NAME).exists():
        return None
    probe = _file_lock(folder)
    try:
        probe.acquire(blocking=False)
    except Timeout:
        return _read_record(folder)
    probe.release()
    return None


def describe(rec: dict) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(rec.get("started", 0)))
    return f"pid {rec.get('pid')} on {rec.get('host')} since {started} ({rec.get('command', '?')})"


def _refusal(folder: Path, lock: FileLock) -> LockError | None:
    """The error naming the holder of ``folder``'s lock, or None once ``lock`` got it after all:
    a holder without a record is starting or releasing, so the lock is tried again meanwhile."""
    deadline = time.monotonic() + _NO_RECORD_S
    while True:
        rec = _read_record(folder)
        if rec is not None:
            return LockError(f"{folder}: in use by {describe(rec)}")
        if time.monotonic() > deadline:
            return LockError(f"{folder}: in use by a process that wrote no holder record "
                             f"({folder / HOLDER_NAME})")
        try:
            lock.acquire(timeout=_WAIT_S)
        except Timeout:
            continue
        return None


def acquire(folder, command: str | None = None) -> Path:
    """Take the lock of ``folder`` (created if needed) or raise :class:`LockError`; not
    re-entrant (:func:`run_folder_lock` is)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LockError(f"{folder}: is a file, not a run folder")
    check_out_dir(folder)
    created = _missing_dirs(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = _key(folder)
    if key in _HELD:
        raise LockError(f"{folder}: in use by {describe(_read_record(folder) or {})}")
    lock = _file_lock(folder)
    try:
        lock.acquire(timeout=_WAIT_S)
    except Timeout:
        error = _refusal(folder, lock)
        if error is not None:
            raise error from None
    rec = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
           "command": command or " ".join(sys.argv)}
    try:
        _write_record(folder, rec)
    except BaseException:
        lock.release()
        raise
    _HELD[key] = (os.getpid(), lock, created)
    return folder / LOCK_NAME


def release(folder) -> None:
    """Give up the lock of ``folder`` if this process holds it, removing its record and file, and
    the folders :func:`acquire` created if the command left them empty."""
    key = _key(folder)
    if _HELD.get(key, (None,))[0] != os.getpid():
        return
    _, lock, created = _HELD.pop(key)
    folder = Path(folder)
    try:
        (folder / HOLDER_NAME).unlink(missing_ok=True)
        (folder / LOCK_NAME).unlink(missing_ok=True)
    finally:
        lock.release()
    for d in created:
        try:
            d.rmdir()
        except OSError:
            break  # not empty: the command wrote something there (or another process did)


@contextlib.contextmanager
def run_folder_lock(folder, command: str | None = None):
    """Hold the lock of ``folder`` for the ``with`` block (re-entrant within a process)."""
    if _key(folder) in _HELD:
        yield Path(folder) / LOCK_NAME
        return
    path = acquire(folder, command)
    try:
        yield path
    finally:
        release(folder)
