#!/usr/bin/env python
"""What a CPU's cores can give one CEM plan: the plan split over host devices against the
floor a perfect split could reach.

A plan split over ``N`` host devices (``evaluate.plan_devices``, ``bench_cem.py --devices``)
rolls out ``K / N`` candidates per core. No split can be faster than one core planning ``K / N``
candidates alone, so that time is the split's floor (the reference of this benchmark). Each
measurement runs in its own process, pinned with ``sched_setaffinity`` before JAX starts, so
XLA:CPU sizes its threads to the cores it is given:

1. ``one core``: the full plan of ``K`` candidates pinned to core 0;
2. ``side by side``: ``N`` such processes at once, one per core, started together: whether the
   cores scale (memory bandwidth, a shared physical core) when each runs a full plan;
3. ``K / N on one core``: the split's floor;
4. ``unpinned, one device``: what a plan gets by default (XLA may spread big matmuls);
5. ``split over N devices``: the plan as ``evaluate.plan_devices=N`` runs it, unpinned.

For each it prints the median full-plan time, the time per CEM iteration and how many
iterations fit the paper's budget of the setting (``bench_cem.SETTINGS``: 0.1 s for the highway
networks, 0.56 s for the stretch-reach ones), and the ratios split / floor and one core / side
by side::

    python scripts/bench_cem_cores.py --settings sim8,sim50 --out cores.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's command line (``--worker`` is the per-measurement process)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", default="sim8,sim50", help="comma list of bench_cem.SETTINGS names")
    p.add_argument("--K", type=int, default=10_000, help="candidates per CEM iteration")
    p.add_argument("--cores", type=int, default=0, help="cores to split over (0: every core this process may use)")
    p.add_argument("--seconds", type=float, default=10.0, help="timed seconds per measurement")
    p.add_argument("--out", default=None, help="JSON of every measurement")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--pin", default="", help=argparse.SUPPRESS)  # comma list of cores (worker)
    p.add_argument("--devices", type=int, default=1, help=argparse.SUPPRESS)  # host devices (worker)
    p.add_argument("--rollout-split", type=int, default=1, help=argparse.SUPPRESS)  # model_fn(split=) (worker)
    return p


def worker(args) -> None:
    """One measurement: pin, start JAX, compile, say so, wait for the parent's go (a line on
    stdin, so that side-by-side workers time together), time full plans."""
    if args.pin:
        os.sched_setaffinity(0, {int(c) for c in args.pin.split(",")})
    if args.devices > 1:
        from _bench import host_devices

        host_devices(args.devices)
    import jax
    from types import SimpleNamespace

    import bench_cem as B
    from mqvae_jax import world as W
    from mqvae_jax.plan import cem as P

    (name,) = args.settings.split(",")
    st = B.prepare_setting(name, SimpleNamespace(K=args.K, seed=0, selection="top_k", devices=args.devices))
    devs = st.devs
    model = W.model_fn(st.wm, split=args.rollout_split)
    state = P.init_state(st.cfg, 0)

    def call():
        jax.block_until_ready(P.plan_and_act(st.cfg, model, st.s0, state, st.iters, devices=devs))

    call()
    call()
    print("ready", flush=True)
    sys.stdin.readline()
    ts, end = [], time.time() + args.seconds
    while time.time() < end or len(ts) < 3:
        t = time.perf_counter()
        call()
        ts.append(time.perf_counter() - t)
    print(json.dumps({"plan_s": ts, "iterations": st.iters}), flush=True)


def measure(setting: str, K: int, pin: str, devices: int, seconds: float, split: int, copies: int = 1) -> list[dict]:
    """Run ``copies`` workers at once (worker ``i`` pinned to the ``i``-th core of ``pin``, or
    all to ``pin`` when ``copies`` is 1), each with the default rollout for a plan split over
    ``split`` devices; their results."""
    pins = pin.split(",") if copies > 1 else [pin]
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", "--settings", setting, "--K", str(K),
                               "--pin", p, "--devices", str(devices), "--rollout-split", str(split),
                               "--seconds", str(seconds)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for p in pins]
    for pr in procs:  # every worker compiled before any is timed
        if pr.stdout.readline().strip() != "ready":
            raise SystemExit(f"bench_cem_cores: a worker failed before timing (setting {setting})")
    for pr in procs:
        pr.stdin.write("go\n")
        pr.stdin.flush()
    out = []
    for pr in procs:
        stdout, _ = pr.communicate()
        if pr.returncode:
            raise SystemExit(f"bench_cem_cores: a worker failed (exit {pr.returncode}, setting {setting})")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def summarise(label: str, results: list[dict], budget: float) -> dict:
    """Median plan time (over every worker's plans), per iteration, iterations in ``budget``."""
    plans = [t for r in results for t in r["plan_s"]]
    med = statistics.median(plans)
    per_it = med / results[0]["iterations"]
    row = {"label": label, "median_plan_s": med, "per_iteration_s": per_it,
           "iterations_in_budget": int(budget // per_it), "workers": len(results), "plans": len(plans)}
    print(f"  {label:28s} plan {med * 1e3:7.1f} ms   per iteration {per_it * 1e3:6.2f} ms   "
          f"{row['iterations_in_budget']:3d} iterations in {budget} s", flush=True)
    return row


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    if args.worker:
        worker(args)
        return 0
    import bench_cem as B

    cores = sorted(os.sched_getaffinity(0))
    n = args.cores or len(cores)
    if n < 2 or n > len(cores):
        raise SystemExit(f"--cores: must be between 2 and the {len(cores)} cores this process may use, got {n}")
    if args.K % n:
        raise SystemExit(f"--K: {args.K} is not a multiple of the {n} cores the plan is split over")
    unknown = [s for s in args.settings.split(",") if s not in B.SETTINGS]
    if unknown:
        raise SystemExit(f"--settings: unknown {unknown}; expected names of {sorted(B.SETTINGS)}")
    every = ",".join(str(c) for c in cores[:n])
    res = {"cores": cores[:n], "K": args.K, "cpu": _cpu_name(), "settings": {}}
    for s in args.settings.split(","):
        budget = B.SETTINGS[s]["budget"]
        print(f"{s}: K {args.K}, {n} cores ({every}), budget {budget} s", flush=True)
        # Every pinned row runs the rollout the split plan runs (world.model_fn(split=n)), so the
        # floor differs from the split only in the split; the unpinned one-device row runs the
        # one-device default, what a plan gets without the split.
        rows = {
            "one_core": summarise("one core", measure(s, args.K, str(cores[0]), 1, args.seconds, n), budget),
            "side_by_side": summarise(f"{n} side by side, one per core",
                                      measure(s, args.K, every, 1, args.seconds, n, copies=n), budget),
            "floor": summarise(f"K/{n} on one core (floor)",
                               measure(s, args.K // n, str(cores[0]), 1, args.seconds, n), budget),
            "unpinned": summarise("unpinned, one device (default)", measure(s, args.K, every, 1, args.seconds, 1),
                                  budget),
            "split": summarise(f"split over {n} devices", measure(s, args.K, every, n, args.seconds, n), budget),
        }
        rows["core_scaling"] = rows["one_core"]["median_plan_s"] / rows["side_by_side"]["median_plan_s"]
        rows["split_over_floor"] = rows["split"]["median_plan_s"] / rows["floor"]["median_plan_s"]
        rows["split_speedup"] = rows["unpinned"]["median_plan_s"] / rows["split"]["median_plan_s"]
        print(f"  cores scale: one core / side by side {rows['core_scaling']:.2f}; split / floor "
              f"{rows['split_over_floor']:.2f} (1.00 = a perfect split); split vs unpinned one device "
              f"{rows['split_speedup']:.2f}x", flush=True)
        res["settings"][s] = rows
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.out}")
    return 0


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    raise SystemExit(main())
