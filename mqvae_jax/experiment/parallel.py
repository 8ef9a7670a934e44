"""A stage's independent jobs (one VAE method, one world-model combination) in worker processes.

On a CPU-only host one XLA program leaves cores idle: a VAE epoch on the 2-core development
machine keeps about 1.4 cores busy. Two programs in one
process do not help (measured: two methods on two threads took as long as one after the other),
two processes do: on the 2-core machine the quick preset's two VAE methods trained side by side
in 19 % less wall time than one after the other, its four world-model combinations in 31 % less
(docs/pipeline.md, 2026-12-18). So ``train-vae`` (``train.workers``) and ``train-world``
(``world.workers``) can run their jobs in ``spawn``-ed processes; 0, the default, means one
process per job up to the core count on a CPU backend. On an accelerator a stage always uses one
process: one program takes its memory, and workers would run on the CPU.

A job's numbers do not depend on where it runs: each worker compiles the same program and
feeds it the same inputs (the tests compare the files a stage writes both ways), so these
settings stay out of the stages' config hashes. A worker writes only its job's folder; what a
job raises is raised again in the parent (its traceback chained under ``--debug``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import threading
import time
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from typing import Callable, Sequence

import jax

from mqvae_jax.core.processes import compile_cache_env, cores, environ


def job_workers(requested: int, n_jobs: int, log: Callable[[str], None] | None = None) -> int:
    """How many processes run ``n_jobs`` jobs when JAX runs on the CPU: ``requested`` (at most
    one per job), or with ``requested == 0`` one per job up to :func:`cores`.

    On an accelerator it is always 1: workers run on the CPU (:func:`_worker_env`), so more of
    them would move the jobs off the accelerator, and one program there takes its memory;
    ``log`` is told when a request for more is overridden."""
    if n_jobs <= 1:
        return 1
    if jax.default_backend() != "cpu":
        if requested > 1 and log is not None:
            log(f"{requested} worker processes requested, 1 used: workers run on the CPU, the jobs stay on "
                f"the {jax.default_backend()} backend")
        return 1
    return min(requested, n_jobs) if requested > 0 else min(n_jobs, cores())


def _worker_env() -> dict:
    """Workers run on the CPU (this module is only used there by default) and share the
    parent's persistent compilation cache, so a rerun compiles nothing."""
    return {"JAX_PLATFORMS": "cpu", **compile_cache_env()}


def _exit_with_parent(parent_pid: int) -> None:
    """Worker initializer: end this process when the parent is gone (killed, not only
    interrupted), so no orphan goes on writing a run folder whose lock has been released."""
    def watch():
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


class JobError(RuntimeError):
    """A worker's exception that cannot cross the process boundary as itself."""


def _call(fn: Callable, args: tuple):
    try:
        return fn(*args)
    except Exception as e:
        try:  # the parent re-raises the job's own exception when it survives pickling
            pickle.loads(pickle.dumps(e))
        except Exception:
            raise JobError(f"{type(e).__name__}: {e}") from None
        raise


def run_jobs(fn: Callable, jobs: Sequence[tuple], workers: int, *, poll: Callable[[], None] | None = None,
             poll_s: float = 1.0, on_done: Callable[[int, object], None] | None = None) -> list:
    """``[fn(*job) for job in jobs]``, in ``workers`` spawned processes when ``workers > 1``.

    ``fn`` must be importable (a module-level function) and its arguments and result
    picklable. ``poll()`` is called about every ``poll_s`` seconds while jobs run (progress);
    ``on_done(i, result)`` as job ``i`` finishes. The first job that fails cancels those not
    started and its exception is raised once the running ones have stopped.
    """
    if workers <= 1 or len(jobs) <= 1:
        out = []
        for i, job in enumerate(jobs):
            out.append(fn(*job))
            if on_done is not None:
                on_done(i, out[-1])
        return out
    results: dict = {}
    with environ(_worker_env()):
        # the pool starts its processes at the first submit, inside the worker environment
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(_call, fn, tuple(job)): i for i, job in enumerate(jobs)}
            pending = set(futures)
            try:
                while pending:
                    done, pending = wait(pending, timeout=poll_s, return_when=FIRST_EXCEPTION)
                    for f in done:
                        results[futures[f]] = f.result()  # raises the job's exception
                        if on_done is not None:
                            on_done(futures[f], results[futures[f]])
                    if poll is not None:
                        poll()
            except BaseException:
                for f in pending:
                    f.cancel()
                raise
    return [results[i] for i in range(len(jobs))]
