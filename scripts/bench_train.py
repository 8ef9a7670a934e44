#!/usr/bin/env python
"""Training throughput of the VAE engine (mqvae_jax.vae.train): vmapped seeds vs sequential seeds.

Highway configuration: 64x64x3 image + 2-D velocity, |Z| = 50, q-VAE preset, t-Adam,
batch 256. Measures training images/s (compile excluded; one warm-up epoch first) for

* 1 seed,
* S seeds vmapped in one program (sharded over all local devices),
* the same S seeds trained one after another in the same process (the 1-seed program,
  compiled once, called per seed),

prints the ratios, checks that sequential and vmapped seeds compute the same numbers,
times one validation pass, and extrapolates the paper-scale sweep
(25 seeds x 52,365 samples x 100 epochs + per-epoch validation on 971 tuples).

Utilisation: the FLOPs of one training step (XLA's cost analysis of the compiled 1-seed
``train_step`` at the benchmark's batch size, divided by the batch) turn images/s into
TFLOP/s and its bytes accessed into GB/s, printed against a float32 matmul roofline (TF32 on
recent NVIDIA GPUs, XLA's default precision) and a streaming-bandwidth roofline measured in
the same run. How far one seed already is from those rooflines is what many vmapped seeds
can at best gain over sequential seeds.
``--end-to-end`` additionally runs :func:`mqvae_jax.vae.train.train_vae` itself (eval,
JSONL, checkpoints, median model) on a synthetic dataset of ``--samples`` tuples.

    python scripts/bench_train.py --out results.json                     # defaults: GPU scale
    python scripts/bench_train.py --out r.json --samples 512 --seeds 4   # small CPU run
    python scripts/bench_train.py --out x.json --conv-impl xla           # nn.Conv convolutions
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from _bench import best_time_s  # scripts/ is on sys.path when this runs as a script
from bench_cem import roofline
from mqvae_jax import vae as train
from mqvae_jax.experiment.presets import qvae_preset as preset
from mqvae_jax.core.networks import COMPUTE_DTYPES, CONV_IMPLS

PAPER = {"seeds": 25, "samples": 52365, "val": 971, "epochs": 100, "batch": 256}


def _data(n, rng):
    img = rng.integers(0, 256, size=(n, 64, 64, 3), dtype=np.uint8)
    vec = rng.normal(0, 1, size=(n, 2)).astype(np.float32)
    return img, vec


def _time_epochs(progs, state, seed_idx, img, vec, epochs, start=0):
    t0 = time.perf_counter()
    for e in range(epochs):
        state, m = progs.epoch(state, seed_idx, jnp.asarray(start + e, jnp.int32), img, vec)
    jax.block_until_ready(state.alive)
    return state, m, time.perf_counter() - t0


def step_cost_per_image(qc, a) -> tuple[float, float]:
    """(FLOPs, bytes accessed) per training image of one guarded t-Adam step, from XLA's
    cost analysis of the compiled 1-seed step (bytes: every fusion's operands and results,
    i.e. the device-memory traffic if nothing stays in cache)."""
    tc = train.TrainConfig(batch_size=a.batch_size, latent_dim=a.latent_dim, conv_impl=a.conv_impl,
                           compute_dtype=a.compute_dtype)
    model = train.make_model(a.latent_dim, 2, (64, 64, 3), a.conv_impl, a.compute_dtype)
    tx = train.make_optimizer(tc)
    state = jax.eval_shape(lambda: train.init_state(model, tx, 0, (64, 64, 3), 2))
    batch = {"img": jax.ShapeDtypeStruct((a.batch_size, 64, 64, 3), jnp.uint8),
             "vec": jax.ShapeDtypeStruct((a.batch_size, 2), jnp.float32)}
    step = jax.jit(functools.partial(train.train_step, model=model, qvae_config=qc, tx=tx))
    cost = step.lower(state, batch, jax.random.key(0)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"]) / a.batch_size, float(cost["bytes accessed"]) / a.batch_size


def bandwidth_roofline_gbs(n_bytes: int) -> float:
    """GB/s of a streaming elementwise op (read + write ``n_bytes`` each) on the default device."""
    x = jnp.ones((n_bytes // 4,), jnp.float32)
    return 2 * n_bytes / best_time_s(jax.jit(lambda v: v * 1.5 + 1.0), x) / 1e9


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="results JSON")
    p.add_argument("--samples", type=int, default=8192, help="training tuples on device (paper: 52365)")
    p.add_argument("--val-samples", type=int, default=PAPER["val"])
    p.add_argument("--seeds", type=int, default=25)
    p.add_argument("--epochs", type=int, default=2, help="timed epochs per measurement (after 1 warm-up)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--latent-dim", type=int, default=50)
    p.add_argument("--method", default="qvae", choices=["vae", "beta_vae", "qvae"])
    p.add_argument("--conv-impl", default=train.TrainConfig.conv_impl, choices=list(CONV_IMPLS),
                   help="VAE convolutions: nn.Conv (xla) or window slicing + matmul (matmul); "
                        "default: TrainConfig's")
    p.add_argument("--compute-dtype", default="float32", choices=list(COMPUTE_DTYPES),
                   help="VAE activations in training: float32 (paper) or bfloat16 (mixed precision)")
    p.add_argument("--skip-sequential", action="store_true", help="skip the S-seeds-one-after-another run")
    p.add_argument("--end-to-end", action="store_true", help="also time train_vae on a synthetic dataset")
    p.add_argument("--e2e-epochs", type=int, default=3)
    p.add_argument("--roofline-n", type=int, default=None,
                   help="size of the roofline matmul (default 8192 on GPU, 2048 on CPU)")
    return p


class _Bench:
    """The synthetic data and the program layouts every measurement of one run shares."""

    def __init__(self, a, qc):
        self.a, self.qc = a, qc
        rng = np.random.default_rng(0)
        self.img_np, self.vec_np = _data(a.samples, rng)
        self.val_img_np, self.val_vec_np = _data(a.val_samples, rng)
        self.steps = a.samples // a.batch_size

    def layout(self, num_seeds, devices=None):
        """``(TrainConfig, Programs)`` for ``num_seeds`` seeds at the benchmark's sizes."""
        a = self.a
        tc = train.TrainConfig(batch_size=a.batch_size, num_seeds=num_seeds, latent_dim=a.latent_dim,
                               eval_batch_size=512, conv_impl=a.conv_impl,
                               compute_dtype=a.compute_dtype)
        progs = train.build_programs(self.qc, tc, vec_dim=2, n_train=a.samples, n_val=a.val_samples, devices=devices)
        return tc, progs

    def on_device(self, progs):
        """The training and (padded to whole eval batches) validation arrays, replicated."""
        a = self.a
        put = lambda x: jax.device_put(x, progs.replicated)  # noqa: E731
        eb = min(512, a.val_samples)
        pad = -(-a.val_samples // eb) * eb - a.val_samples
        vi = np.concatenate([self.val_img_np, np.zeros((pad, 64, 64, 3), np.uint8)])
        vv = np.concatenate([self.val_vec_np, np.zeros((pad, 2), np.float32)])
        return put(self.img_np), put(self.vec_np), put(vi), put(vv)


def bench_one_seed(b: _Bench, out: dict):
    """Images/s of one seed; returns its programs and seed inputs for the sequential run."""
    a = b.a
    tc1, p1 = b.layout(1, devices=jax.devices()[:1])  # one seed never pads to several devices
    img, vec, vimg, vvec = b.on_device(p1)
    si1, act1 = train.seed_inputs(p1, 1)
    t0 = time.perf_counter()
    st = p1.init(si1, act1)
    st, _, _ = _time_epochs(p1, st, si1, img, vec, 1)
    out["compile_plus_first_epoch_s_1seed"] = time.perf_counter() - t0
    st, m1, dt = _time_epochs(p1, st, si1, img, vec, a.epochs, start=1)
    ips1 = b.steps * a.batch_size * a.epochs / dt
    out["images_per_s_1seed"] = ips1
    print(f"1 seed:            {ips1:10.0f} images/s", flush=True)
    return p1, act1


def bench_vmapped(b: _Bench, out: dict):
    """Images/s of the S seeds vmapped in one program, one validation pass, where the seeds stand
    after training; returns the seeds' last training metrics and the training arrays on device."""
    a = b.a
    tcs, ps = b.layout(a.seeds)
    img, vec, vimg, vvec = b.on_device(ps)
    sis, acts = train.seed_inputs(ps, a.seeds)
    t0 = time.perf_counter()
    sts = ps.init(sis, acts)
    sts, _, _ = _time_epochs(ps, sts, sis, img, vec, 1)
    out["compile_plus_first_epoch_s_vmapped"] = time.perf_counter() - t0
    sts, ms, dt = _time_epochs(ps, sts, sis, img, vec, a.epochs, start=1)
    ipsS = a.seeds * b.steps * a.batch_size * a.epochs / dt
    out["images_per_s_vmapped"] = ipsS
    out["epoch_s_vmapped"] = dt / a.epochs
    print(f"{a.seeds} seeds vmapped: {ipsS:10.0f} images/s  ({dt / a.epochs:.3f} s/epoch)", flush=True)
    vm = ps.evaluate(sts.params, sis, vimg, vvec)
    jax.block_until_ready(vm)
    t0 = time.perf_counter()
    for _ in range(3):
        vm = ps.evaluate(sts.params, sis, vimg, vvec)
    jax.block_until_ready(vm)
    out["val_pass_s_vmapped"] = (time.perf_counter() - t0) / 3
    # where the seeds stand after the warm-up + timed epochs (float32 validation): compares
    # compute dtypes on the same data, seeds and steps
    vmh = jax.device_get(vm)
    out["val_after_training_mean_over_seeds"] = {
        k: float(np.mean(np.asarray(vmh[k])[: a.seeds])) for k in ("loss", "img_mse", "vec_mse", "kl") if k in vmh}
    out["train_loss_mean_over_seeds"] = float(np.mean(np.asarray(ms["train_loss"])[: a.seeds]))
    return ms, img, vec


def bench_sequential(b: _Bench, out: dict, one_seed, vmapped) -> None:
    """The same S seeds one after another with the 1-seed program (on the vmapped run's arrays),
    and their agreement with the vmapped seeds' losses."""
    a = b.a
    p1, act1 = one_seed
    ms, img, vec = vmapped
    total, losses = 0.0, []
    for i in range(a.seeds):
        si = jax.device_put(np.array([i], np.int32), p1.seed_sharding)
        st = p1.init(si, act1)
        st, _, _ = _time_epochs(p1, st, si, img, vec, 1)  # same epochs as the vmapped seeds saw
        st, m, dt = _time_epochs(p1, st, si, img, vec, a.epochs, start=1)
        total += dt
        losses.append(float(np.asarray(m["train_loss"])[0]))
    ipsq = a.seeds * b.steps * a.batch_size * a.epochs / total
    ipsS = out["images_per_s_vmapped"]
    out["images_per_s_sequential"] = ipsq
    out["speedup_vmapped_vs_sequential"] = ipsS / ipsq
    vl = np.asarray(ms["train_loss"])[: a.seeds]
    out["max_rel_diff_train_loss_sequential_vs_vmapped"] = float(
        np.max(np.abs(vl - np.array(losses)) / np.maximum(np.abs(vl), 1e-6)))
    print(f"{a.seeds} seeds sequential: {ipsq:8.0f} images/s", flush=True)
    print(f"speedup vmapped / sequential: {ipsS / ipsq:.2f}x  (max rel. diff of the seeds' losses: "
          f"{out['max_rel_diff_train_loss_sequential_vs_vmapped']:.2e})", flush=True)


def utilisation(qc, a, ips1: float, ipsS: float) -> dict:
    """How much of the device one seed and the vmapped seeds use: TFLOP/s and GB/s against the
    matmul and streaming rooflines."""
    n = a.roofline_n or (2048 if jax.default_backend() == "cpu" else 8192)
    fpi, bpi = step_cost_per_image(qc, a)
    roof = roofline(jax, jnp, n)["float32"] / 1e3  # bench_cem's matmul roofline, GFLOP/s -> TFLOP/s
    bw = bandwidth_roofline_gbs(256 << 20 if jax.default_backend() == "cpu" else 2 << 30)
    util = {"flops_per_image": fpi, "bytes_per_image": bpi, "roofline_tflops_f32_matmul": roof, "roofline_n": n,
            "roofline_gbs_stream": bw,
            "tflops_1seed": ips1 * fpi / 1e12, "tflops_vmapped": ipsS * fpi / 1e12,
            "gbs_1seed": ips1 * bpi / 1e9, "gbs_vmapped": ipsS * bpi / 1e9}
    for k in ("1seed", "vmapped"):
        util[f"fraction_of_flop_roofline_{k}"] = util[f"tflops_{k}"] / roof
        util[f"fraction_of_bandwidth_roofline_{k}"] = util[f"gbs_{k}"] / bw
    # images/s at the tighter roofline if every fusion's operands and results went through
    # device memory: an estimate, not a bound (caches serve part of the traffic; on a CPU
    # with its large caches more than all of it)
    util["roofline_images_per_s"] = min(roof * 1e12 / fpi, bw * 1e9 / bpi)
    util["roofline_over_1seed"] = util["roofline_images_per_s"] / ips1
    print(f"per image: {fpi / 1e6:.1f} MFLOP, {bpi / 1e6:.1f} MB accessed (XLA cost analysis of one step)\n"
          f"rooflines: f32 matmul {roof:.1f} TFLOP/s (n={n}), stream {bw:.0f} GB/s\n"
          f"1 seed:  {util['tflops_1seed']:.2f} TFLOP/s ({100 * util['fraction_of_flop_roofline_1seed']:.1f} %), "
          f"{util['gbs_1seed']:.0f} GB/s ({100 * util['fraction_of_bandwidth_roofline_1seed']:.0f} %)\n"
          f"vmapped: {util['tflops_vmapped']:.2f} TFLOP/s ({100 * util['fraction_of_flop_roofline_vmapped']:.1f} %), "
          f"{util['gbs_vmapped']:.0f} GB/s ({100 * util['fraction_of_bandwidth_roofline_vmapped']:.0f} %)\n"
          f"roofline estimate (all traffic through device memory): {util['roofline_images_per_s']:.0f} "
          f"images/s = {util['roofline_over_1seed']:.1f}x the 1-seed throughput", flush=True)
    return util


def paper_extrapolation(a, out: dict) -> None:
    """The paper-scale sweep's time at the measured vmapped throughput (steps scale linearly)."""
    paper_imgs = PAPER["seeds"] * (PAPER["samples"] // PAPER["batch"]) * PAPER["batch"] * PAPER["epochs"]
    val_per_epoch = out["val_pass_s_vmapped"] * (PAPER["seeds"] / a.seeds) * (PAPER["val"] / a.val_samples)
    sweep = paper_imgs / out["images_per_s_vmapped"] + PAPER["epochs"] * val_per_epoch
    out["paper_sweep_extrapolated_s"] = sweep
    out["paper_sweep_note"] = ("25 x 52,365 x 100 at the measured vmapped images/s plus 100 validation passes; "
                               "valid when --seeds is 25 (throughput at other seed counts differs)")
    print(f"paper-scale sweep (25 seeds x 52,365 x 100 epochs), extrapolated: {sweep / 60:.1f} min", flush=True)


def end_to_end(qc, a) -> dict:
    """``train_vae`` itself (eval, JSONL, checkpoints, median model) on a synthetic dataset."""
    from mqvae_jax.core import data

    with tempfile.TemporaryDirectory() as tmp:
        def split(n, seed):
            r = np.random.default_rng(seed)
            im, v = _data(n, r)
            return {"img": im, "vec": v, "action": np.zeros((n, 2), np.float32), "next_img": im,
                    "next_vec": v, "reward": np.zeros(n, np.float32), "done": np.zeros(n, bool),
                    "episode": np.zeros(n, np.int32), "step": np.arange(n, dtype=np.int32)}

        data.save_dataset(Path(tmp) / "ds", {"train": split(a.samples, 1), "val": split(a.val_samples, 2),
                                             "test": split(8, 3)}, {"task": "bench"})
        tc = train.TrainConfig(epochs=a.e2e_epochs, batch_size=a.batch_size, num_seeds=a.seeds,
                               latent_dim=a.latent_dim, checkpoint_every=1, conv_impl=a.conv_impl,
                               compute_dtype=a.compute_dtype)
        t0 = time.perf_counter()
        summ = train.train_vae(Path(tmp) / "ds", Path(tmp) / "run", qc, tc, progress=True)
        wall = time.perf_counter() - t0
    print(f"end to end: {wall:.1f} s for {a.e2e_epochs} epochs (incl. compile, eval, checkpoints)", flush=True)
    return {"epochs": a.e2e_epochs, "wall_s": wall, "train_images_per_s": summ["images_per_s"],
            "wall_per_epoch_s": wall / a.e2e_epochs}


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    qc = preset("highway", a.method)
    b = _Bench(a, qc)
    dev = jax.devices()
    res = {
        "device": f"{len(dev)} x {dev[0].device_kind}", "platform": dev[0].platform, "jax": jax.__version__,
        "host": platform.node(), "python": sys.version.split()[0],
        "config": {**vars(a), "qvae": qc.to_dict()},
        "command": "python scripts/bench_train.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    print(f"device: {res['device']}; {a.samples} samples, {b.steps} steps/epoch, batch {a.batch_size}, "
          f"|Z|={a.latent_dim}, {a.seeds} seeds, conv_impl {a.conv_impl}, compute_dtype {a.compute_dtype}", flush=True)
    out = {}
    one_seed = bench_one_seed(b, out)  # also the program of the sequential run
    vmapped = bench_vmapped(b, out)
    if not a.skip_sequential:
        bench_sequential(b, out, one_seed, vmapped)
    out["speedup_vmapped_vs_1seed_throughput"] = out["images_per_s_vmapped"] / out["images_per_s_1seed"]
    out["utilisation"] = utilisation(qc, a, out["images_per_s_1seed"], out["images_per_s_vmapped"])
    paper_extrapolation(a, out)
    if a.end_to_end:
        out["end_to_end"] = end_to_end(qc, a)
    res["results"] = out
    Path(a.out).write_text(json.dumps(res, indent=2))
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
