"""highway-env instances in worker processes, for parallel expert collection.

:class:`EnvWorkers` starts ``n`` processes (``spawn``: no JAX state is forked), each owning one
:class:`~envs.highway.adapter.HighwayAdapter`. Two kinds of job:

* ``reset`` / ``step``: the worker only runs the simulator and returns the observation, the
  reward and flags, and the flat true state (:func:`envs.highway.truestate.state_vector_from_env`,
  numpy). The planning happens in the parent, batched over all workers
  (:class:`envs.highway.expert.BatchedExpert`): one jitted call plans every env's step.
* ``envs_reset`` / ``envs_step``: the same for a worker owning several envs (``envs_per_worker``),
  a list of ``(env index, seed | action)`` jobs in one message, with the step's flags (crash,
  off-road) in the reply: the batched closed-loop evaluation (:func:`envs.highway.evaluate.evaluate_parallel`).
* ``episode``: the worker runs a whole expert episode itself with its own
  :class:`~envs.highway.expert.ExpertPolicy` (the serial collector's code,
  :func:`envs.highway.runners.collect_episode`) on its CPU and returns its tuples. On a CPU-only
  machine this is what uses every core: XLA runs one plan on one core, batched or not.

Workers run JAX on the CPU only (``JAX_PLATFORMS=cpu``, so they never take the accelerator's
memory), and exit when the parent's end of their pipe closes, so a
killed parent leaves no process behind.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from multiprocessing.connection import wait

from envs.highway.adapter import make_env
from envs.highway.runners import collect_episode
from envs.highway.truestate import state_vector_from_env
from mqvae_jax.core.processes import compile_cache_env, cores, environ

#: Environment of the worker processes (set around ``Process.start``; ``spawn`` copies it).
#: XLA's flags are left as the parent's, so a worker compiles the parent's program (and
#: shares its persistent compilation cache).
WORKER_ENV = {"JAX_PLATFORMS": "cpu", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _worker_env() -> dict:
    """:data:`WORKER_ENV` plus the parent's persistent compilation cache, if it uses one
    (workers compile the expert's plan; with the cache only the first process does)."""
    return {**WORKER_ENV, **compile_cache_env()}


def default_workers() -> int:
    """The machine's core count (those this process may run on)."""
    return cores()


def _worker(conn, env_kwargs: dict, expert_kwargs: dict | None, num_vehicles: int, num_envs: int = 1) -> None:
    try:
        envs = [make_env(**env_kwargs) for _ in range(num_envs)]
        env = envs[0]
        expert = None
        if expert_kwargs is not None:
            from envs.highway.expert import ExpertPolicy  # JAX and the planner load only in workers that plan

            expert = ExpertPolicy(env, **expert_kwargs)
            expert.warm_up()  # compile before reporting ready
        conn.send(("ready", None, 0.0))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        conn.send(("error", traceback.format_exc(), 0.0))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, OSError):
            break
        cpu = time.process_time()
        try:
            if cmd == "reset":
                obs = env.reset(arg)
                out = (obs, state_vector_from_env(env.env, num_vehicles))
            elif cmd == "step":
                obs, reward, terminated, truncated, _ = env.step(arg)
                out = (obs, reward, terminated, truncated, state_vector_from_env(env.env, num_vehicles))
            elif cmd == "envs_reset":
                out = [envs[j].reset(seed) for j, seed in arg]
            elif cmd == "envs_step":
                out = [envs[j].step(a) for j, a in arg]
            elif cmd == "episode":
                seed, episode_id = arg
                out = collect_episode(env, expert, seed, episode_id, num_vehicles)
            elif cmd == "close":
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
            reply = ("ok", out)
        except Exception:  # noqa: BLE001 - reported to the parent, which raises
            reply = ("error", traceback.format_exc())
        try:
            conn.send(reply + (time.process_time() - cpu,))
        except (BrokenPipeError, OSError):  # the parent is gone (killed): stop
            break
    for e in envs:
        e.close()
    conn.close()


class WorkerError(RuntimeError):
    """A worker process failed; the message holds its traceback."""


class EnvWorkers:
    """``n`` worker processes with one highway-env each (see the module docstring).

    ``env_kwargs``: :func:`~envs.highway.adapter.make_env` arguments; ``expert_kwargs``:
    :class:`~envs.highway.expert.ExpertPolicy` arguments for ``episode`` jobs (``None``: the
    workers only step). ``send(i, cmd, arg)`` starts a job on worker ``i``;
    ``recv(i)`` returns its result; ``ready(timeout)`` lists workers whose result is waiting;
    ``cpu_s`` sums the CPU time of the jobs received so far. ``envs_per_worker``: envs each
    worker owns (``envs_reset`` / ``envs_step`` address them by index; the other commands use
    the first).
    """

    def __init__(self, n: int, env_kwargs: dict, expert_kwargs: dict | None, num_vehicles: int,
                 envs_per_worker: int = 1):
        if n < 1:
            raise ValueError(f"workers: must be >= 1, got {n}")
        if envs_per_worker < 1:
            raise ValueError(f"envs_per_worker: must be >= 1, got {envs_per_worker}")
        ctx = mp.get_context("spawn")
        self.conns, self.procs = [], []
        self.cpu_s = 0.0  # CPU time the workers spent on jobs (start-up excluded)
        with environ(_worker_env()):
            for _ in range(n):
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(child, env_kwargs, expert_kwargs, num_vehicles, envs_per_worker),
                               daemon=True)
                p.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(p)
        try:
            for i in range(n):
                self.recv(i)
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return len(self.conns)

    def send(self, i: int, cmd: str, arg=None) -> None:
        self.conns[i].send((cmd, arg))

    def recv(self, i: int):
        try:
            status, out, cpu = self.conns[i].recv()
        except EOFError:
            raise WorkerError(f"highway worker {i} died (exit code {self.procs[i].exitcode})") from None
        if status == "error":
            raise WorkerError(f"highway worker {i} failed:\n{out}")
        self.cpu_s += cpu
        return out

    def ready(self, indices, timeout: float | None = None) -> list[int]:
        """The workers among ``indices`` whose result can be received now (blocks up to ``timeout``)."""
        by_conn = {self.conns[i]: i for i in indices}
        return sorted(by_conn[c] for c in wait(list(by_conn), timeout))

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for c in self.conns:
            c.close()
        self.conns, self.procs = [], []
