"""The run-folder lock (mqvae_jax/experiment/lock.py): an OS lock through filelock, so a second
command is refused naming the holder, the holding process may take it again, and a killed
holder's lock is free at once with nothing to clean up by hand."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mqvae_jax.experiment import errors as E
from mqvae_jax.experiment import lock as LK

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")


def _python(code: str, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=ENV, capture_output=True, text=True,
                          timeout=timeout)


def _try_acquire(folder: Path) -> subprocess.CompletedProcess:
    """Another process's attempt to take the lock of ``folder`` (released again if it got it)."""
    return _python(f"""
        from mqvae_jax.experiment import lock
        lock.acquire({str(folder)!r}); lock.release({str(folder)!r}); print("acquired")
    """)


def test_a_second_process_is_refused_naming_the_holder_and_the_holder_may_nest(tmp_path):
    with LK.run_folder_lock(tmp_path, command="mqvae run test"):
        rec = LK.holder(tmp_path)
        assert (rec["pid"], rec["host"], rec["command"]) == (os.getpid(), socket.gethostname(), "mqvae run test")
        with LK.run_folder_lock(tmp_path):  # re-entrant in the holding process
            assert LK.holder(tmp_path) == rec
        # leaving the inner block did not release it
        p = _try_acquire(tmp_path)
        assert p.returncode != 0 and "acquired" not in p.stdout
        assert f"in use by pid {os.getpid()} on {socket.gethostname()}" in p.stderr and "(mqvae run test)" in p.stderr
        assert LK.holder(tmp_path) == rec
    assert LK.holder(tmp_path) is None
    assert not (tmp_path / LK.LOCK_NAME).exists() and not (tmp_path / LK.HOLDER_NAME).exists()
    assert _try_acquire(tmp_path).stdout.strip() == "acquired"


def test_acquire_alone_is_not_reentrant_and_a_file_is_not_a_run_folder(tmp_path):
    LK.acquire(tmp_path, command="first")
    try:
        with pytest.raises(LK.LockError, match=rf"in use by pid {os.getpid()} .*\(first\)"):
            LK.acquire(tmp_path)
    finally:
        LK.release(tmp_path)
    (tmp_path / "f").write_text("x")
    with pytest.raises(LK.LockError, match="is a file, not a run folder"):
        LK.acquire(tmp_path / "f")


def test_a_killed_holder_leaves_a_free_lock_whose_old_record_is_ignored(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from mqvae_jax.experiment import lock
        lock.acquire({str(tmp_path)!r}, command="the child")
        print("held", flush=True)
        time.sleep(120)
    """)], env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "held"
        with pytest.raises(LK.LockError, match=rf"in use by pid {child.pid} .*\(the child\)"):
            LK.acquire(tmp_path)
        assert LK.holder(tmp_path)["pid"] == child.pid
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    # SIGKILL: the child could not clean up, its files are still there, but the OS dropped its lock
    assert (tmp_path / LK.LOCK_NAME).exists() and (tmp_path / LK.HOLDER_NAME).exists()
    assert LK.holder(tmp_path) is None
    LK.acquire(tmp_path)  # no stale-lock rule to pass: it is simply free
    try:
        assert LK.holder(tmp_path)["pid"] == os.getpid()
    finally:
        LK.release(tmp_path)


def test_a_forked_child_neither_releases_nor_retakes_its_parents_lock(tmp_path):
    # In a process of its own: forking the pytest process (JAX loaded by other tests) is unsafe.
    p = _python(f"""
        import os, subprocess, sys
        from mqvae_jax.experiment import lock
        folder = {str(tmp_path)!r}
        lock.acquire(folder, command="parent")
        pid = os.fork()
        if pid == 0:
            with lock.run_folder_lock(folder):  # nests: the folder is held for this child's parent
                pass
            lock.release(folder)  # not this child's lock to give up
            os._exit(0)
        os.waitpid(pid, 0)
        code = "from mqvae_jax.experiment import lock; lock.acquire(%r)" % folder
        other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        print(other.returncode != 0 and "in use by pid %d" % os.getpid() in other.stderr)
        print(lock.holder(folder)["command"])
        lock.release(folder)
    """)
    assert p.stdout.split() == ["True", "parent"], p.stderr
    assert not (tmp_path / LK.LOCK_NAME).exists()


def test_the_command_line_refuses_a_busy_folder_with_the_lock_exit_code(tmp_path):
    with LK.run_folder_lock(tmp_path, command="holder"):
        p = subprocess.run([sys.executable, "-m", "mqvae_jax", "run", "stretch-reach", "--preset", "tiny", "--out",
                            str(tmp_path), "--no-progress", "--stages", "collect"],
                           env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == E.EXIT_CODES["locked"] == 7, p.stderr
    assert f"mqvae run: error: {tmp_path}: in use by pid {os.getpid()}" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == []  # the refused run wrote nothing
