"""mqvae_jax.experiment.parallel: jobs in spawned worker processes return what they return in
this process, in job order, and a failing job's error reaches the caller naming it."""

import os

import pytest

from mqvae_jax.experiment import parallel as PL
from mqvae_jax.experiment.config import ConfigError


def _square_and_pid(x):  # module level: a spawned worker imports this module to run it
    return x * x, os.getpid()


def _fail(kind):
    if kind == "value":
        raise ValueError("bad value 7")
    if kind == "config":  # its __init__ takes two arguments: it does not survive pickling as itself
        raise ConfigError("train.workers", "must be >= 0")
    return kind


def test_jobs_in_two_workers_return_in_job_order_from_other_processes():
    out = PL.run_jobs(_square_and_pid, [(i,) for i in range(5)], 2)
    assert [r for r, _ in out] == [0, 1, 4, 9, 16]
    pids = {p for _, p in out}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_one_worker_runs_the_jobs_here_and_reports_each_as_done():
    done = []
    out = PL.run_jobs(_square_and_pid, [(2,), (3,)], 1, on_done=lambda i, r: done.append(i))
    assert out == [(4, os.getpid()), (9, os.getpid())] and done == [0, 1]


def test_a_failing_job_raises_its_own_error_or_one_naming_it():
    with pytest.raises(ValueError, match="bad value 7"):
        PL.run_jobs(_fail, [("ok",), ("value",)], 2)
    with pytest.raises(PL.JobError, match=r"ConfigError: train.workers: must be >= 0"):
        PL.run_jobs(_fail, [("config",), ("ok",)], 2)


def test_job_workers_follows_the_request_and_the_job_count():
    assert PL.job_workers(0, 1) == 1 and PL.job_workers(5, 1) == 1
    assert PL.job_workers(3, 2) == 2 and PL.job_workers(1, 4) == 1
    import jax

    if jax.default_backend() == "cpu":  # 0: one per job up to the cores on a CPU backend
        assert PL.job_workers(0, 4) == min(4, PL.cores())


def test_job_workers_keep_an_accelerators_jobs_in_one_process_and_say_so(monkeypatch):
    # workers run on the CPU: more than one on a GPU host would move the jobs off the GPU
    import jax

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    said = []
    assert PL.job_workers(0, 4, log=said.append) == 1 and said == []
    assert PL.job_workers(3, 4, log=said.append) == 1
    assert len(said) == 1 and "3 worker processes requested, 1 used" in said[0] and "gpu" in said[0]


def _sleep_and_report(path):
    from pathlib import Path
    import time

    Path(path).write_text(str(os.getpid()))
    time.sleep(120)


def _running(pid: int) -> bool:
    """Alive and not a zombie (an exited process nobody has reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")
def test_workers_end_when_the_parent_is_killed(tmp_path):
    """A killed parent (SIGKILL: no cleanup runs) leaves no worker writing on."""
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "worker.pid"
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import test_parallel as T; "
            "from mqvae_jax.experiment import parallel as PL; "
            "PL.run_jobs(T._sleep_and_report, [(sys.argv[2],), (sys.argv[2] + '.2',)], 2)")
    parent = subprocess.Popen([sys.executable, "-c", code, os.path.dirname(__file__), str(pid_file)])
    try:
        deadline = time.time() + 60
        while not pid_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(0.3)  # the pid written in full
        worker = int(pid_file.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 10
        while time.time() < deadline and _running(worker):
            time.sleep(0.2)
        if _running(worker):
            os.kill(worker, signal.SIGKILL)
            raise AssertionError("the worker outlived its parent by 10 s")
    finally:
        if parent.poll() is None:
            parent.kill()
