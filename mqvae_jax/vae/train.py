"""Training engine for the (modified q-)VAE: many seeds in one compiled program.

The paper trains 25 seeds per method with t-Adam (lr 1e-4, batch 256, Table A3)
and keeps the median model (appendix). Here one call of :func:`train_vae` trains all
seeds of one :class:`~mqvae_jax.core.losses.QVAEConfig` at once:

* The whole epoch is one ``jax.jit`` program: a ``lax.scan`` over optimisation steps,
  ``jax.vmap``-ed over seeds. Every seed has its own initialisation and its own data
  order; both come from keys derived from ``(seed, epoch)`` only, so a resumed run
  reproduces an uninterrupted one bit for bit (on the same device/platform).
* The training split lives on device once (uint8 images, converted per batch); batches
  are gathered inside the compiled scan, so the host never feeds data.
* With several devices the seed axis is sharded over a 1-D mesh ``("seed",)`` with
  :mod:`jax.sharding`; the dataset is replicated. The seed count is padded up to a
  multiple of the device count with inert seeds (never updated, never reported).
* **Divergence guard**, inside the program: each seed carries an ``alive`` flag. A step
  whose encoder output, loss term, gradient or updated parameters is non-finite is not
  applied; the seed is frozen at its last finite parameters and the epoch, step and
  first broken term (in the order of :data:`GUARD_TERMS`) are recorded. The other seeds
  go on. Diverged seeds are listed in ``summary.json`` and left out of the median.
* Checkpoints: :mod:`orbax.checkpoint` ``CheckpointManager`` (last N kept, atomic
  writes). A checkpoint holds the host copy of the per-seed state (params, t-Adam state,
  guard flags) and the run fingerprint; resuming checks the fingerprint, truncates
  ``metrics.jsonl`` back to the checkpointed epoch and continues.

Outputs in ``out_dir``: ``config.json`` (resolved config), ``metrics.jsonl`` (one line
per epoch per live seed), ``tensorboard/seed_<s>/`` (the same rows as TensorBoard event files,
tags ``val/<metric>`` and ``train/<metric>``), ``checkpoints/``, ``summary.json`` and ``median/`` (the median
model's params + ``model.json``, reloadable alone with :func:`load_vae`); the metrics rows,
the summary and the median model are written by :mod:`mqvae_jax.vae.records`.

Validation metrics (per epoch, per seed, over the whole validation split). The loss
terms use a reparameterised ``z`` drawn with a per-seed key that is fixed across epochs
(so curves are not jittered by fresh noise); the reconstruction errors use the
deterministic reconstruction at ``z = E[z|x]`` with the mean of the model's likelihood (the
continuous-Bernoulli mean by default), as :func:`reconstruct` does:

``loss`` (per-sample modified q-VAE loss, the selection criterion), ``recon``,
``prior_factor``, ``reg`` (``ln_q p(z)``), ``entropy`` (``-ln_q p(z|x)``), ``log_pz``,
``log_pz_x``, ``kl`` (analytic ``KL(p(z|x) || N(0, I))``), ``img_mse`` (per pixel),
``img_nll`` (the image likelihood's NLL per image), ``vec_mse`` (per component),
``vec_nll`` (Gaussian NLL per vector), ``hoyer`` (Hoyer sparsity of the encoder means),
``active_dims`` (dimensions whose encoder-mean std exceeds 0.15), ``S`` (the exponent of
Eq. (23)'s product, ``(1-q) ln p(z) + sum_c (1-q_c) ln p(x_c|z)``: 0 for a beta-VAE;
:mod:`mqvae_jax.core.temperature`), ``log_px_vec`` / ``log_px_img`` (``ln p(x_c|z)`` at the
sampled ``z``, the inputs of ``S`` and of the loss).

Multi-host: call ``jax.distributed.initialize()`` in every process before
:func:`train_vae` (same arguments everywhere, the dataset readable by every process).
``jax.devices()`` then lists the devices of all hosts and the seed mesh spans them;
per-seed results are gathered with ``multihost_utils.process_allgather`` and only
process 0 writes files. This path is written for, but has only been tested with a single
process (including 4 forced CPU devices).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.core.losses import QVAEConfig
from mqvae_jax.vae.checkpoints import (
    checkpoint_manager, dataset_fingerprint, diff_configs, dumps, restore_checkpoint, run_fingerprint, save_checkpoint,
)
from mqvae_jax.vae.config import (
    FORMAT_VERSION, RESUMABLE_FIELDS, CheckpointError, CorruptCheckpointError, TrainConfig, TrainingError,  # noqa: F401
    default_label,
)
from mqvae_jax.vae.io import model_from_entry, model_vec_norm
from mqvae_jax.vae.engine import (
    build_programs, make_optimizer, put_global, seed_inputs, select_devices, to_host,
)
from mqvae_jax.vae.records import (  # noqa: F401 - median_index, read_metrics(_file): importable from here as before
    append_rows, epoch_rows, median_index, read_metrics, read_metrics_file, summarise, tensorboard_logs,
    tensorboard_tags,
)
from mqvae_jax.vae.run_context import TrainRun
from mqvae_jax.vae.splits import RunData as _Data, device_data as _device_data, load_run_data as _load_data
from mqvae_jax.vae.splits import vec_norm_entry as _vec_norm_entry
from mqvae_jax.vae.temperature import resolve_with_data

def train_vae(dataset_dir, out_dir, qvae_config: QVAEConfig, train_config: TrainConfig, *, resume: bool = True,
              progress: bool = True, label: str | None = None,
              on_event: Callable[[str, int], None] | None = None) -> dict:
    """Train ``train_config.num_seeds`` seeds of one config at once; keep the median model.

    Args:
      dataset_dir: dataset folder (:mod:`mqvae_jax.core.data`); its train and val splits are used.
      out_dir: run folder (created). An existing run there is resumed when ``resume`` and
        its config matches (only ``epochs``, ``checkpoint_every``, ``keep_checkpoints``,
        ``eval_batch_size`` and ``max_devices`` may change); with ``resume=False`` its
        outputs are replaced.
      qvae_config: the objective (VAE, beta-VAE and q-VAE are configs) and the likelihoods of the
        model. With ``temperature="auto"`` its ``q``, ``q_c`` are set first by the temperature
        rule (:func:`mqvae_jax.vae.temperature.resolve_temperature`: a short ``q = 1`` warm-up);
        the record goes to ``config.json`` and ``summary.json`` under ``temperature``, and a
        resumed run reuses its measurement.
      train_config: :class:`TrainConfig`.
      progress: show a tqdm bar (epoch, loss, sparsity, images/s).
      label: legend name of the run (default from the config, see :func:`default_label`).
      on_event: called as ``on_event(name, epoch)`` with name ``"metrics_written"`` and
        ``"checkpoint_saved"`` (1-based epoch); for monitoring and interruption tests.
    Returns:
      the summary dict also written to ``summary.json``.
    Raises:
      DatasetError (bad dataset file), ValueError / QVAEConfigError (bad config; its subclass
      SparsityConditionError for the indices' order and Eq. (27)), TemperatureRuleError (the
      measured nats admit no temperature), CheckpointError (corrupt or mismatched checkpoint),
      TrainingError.
    """
    qc = qvae_config.validate()
    tc = train_config.validate()
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    data = _load_data(dataset_dir, tc)
    qc, temperature = resolve_with_data(data, qc, tc, previous=_recorded_temperature(out_dir) if resume else None)
    devices = select_devices(tc.max_devices)
    resolved = _resolve(qc, tc, label, dataset_dir, data, devices)
    if temperature is not None:
        resolved["temperature"] = temperature
    is_main = jax.process_index() == 0
    _prepare_out_dir(out_dir, resolved, resume, is_main)
    progs = build_programs(qc, tc, vec_dim=data.vec_dim, img_shape=data.img_shape, n_train=data.n_train,
                           n_val=data.n_val, devices=devices, vec_norm=model_vec_norm(resolved["model"]))
    run = TrainRun(tc=tc, progs=progs, out_dir=out_dir, fingerprint=resolved["fingerprint"], is_main=is_main,
                   seeds=[tc.seed + i for i in range(tc.num_seeds)], label=resolved["label"])
    mngr = checkpoint_manager(out_dir / "checkpoints", tc.keep_checkpoints)
    state, start_epoch = _init_or_restore(run, mngr, data, resume, resolved["model"])
    dev = _device_data(data, progs, tc)
    del data
    loop = _epochs(run, mngr, state, start_epoch, dev, progress, on_event)
    summary = summarise(run, resolved, loop, dev, devices, start_epoch)
    mngr.close()
    return summary


def _resolve(qc: QVAEConfig, tc: TrainConfig, label, dataset_dir: Path, data: _Data, devices) -> dict:
    """The run's resolved config (``config.json``), with the fingerprint a resume must match."""
    resolved = {
        "format_version": FORMAT_VERSION,
        "label": label or default_label(qc),
        "qvae": qc.to_dict(),
        "train": tc.to_dict(),
        "model": {"latent_dim": tc.latent_dim, "vec_dim": data.vec_dim, "img_shape": list(data.img_shape),
                  **_vec_norm_entry(tc, data), **qc.model_likelihoods()},
        "dataset": {
            "dir": str(dataset_dir.absolute()), "meta": data.meta, "n_train": data.n_train, "n_val": data.n_val,
            "train_fingerprint": dataset_fingerprint(data.train), "val_fingerprint": dataset_fingerprint(data.val),
        },
        "runtime": {"platform": devices[0].platform, "devices": len(devices), "processes": jax.process_count(),
                    "jax": jax.__version__},
    }
    resolved["fingerprint"] = run_fingerprint(resolved)
    return resolved


def _recorded_temperature(out_dir: Path) -> dict | None:
    """The temperature record of the run already in ``out_dir`` (``config.json``), if any."""
    try:
        rec = json.loads((out_dir / "config.json").read_text()).get("temperature")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return rec if isinstance(rec, dict) else None


def _comparable(cfg: Mapping) -> dict:
    """The parts of a resolved config that a resume must match (the resumable fields removed)."""
    cmp = {k: json.loads(json.dumps(cfg.get(k))) for k in ("qvae", "train", "model")}
    if isinstance(cmp["train"], dict):
        for f in RESUMABLE_FIELDS:
            cmp["train"].pop(f, None)
    ds = cfg.get("dataset") or {}
    cmp["dataset"] = {k: ds.get(k) for k in ("n_train", "n_val", "train_fingerprint", "val_fingerprint")}
    return cmp


def _prepare_out_dir(out_dir: Path, resolved: dict, resume: bool, is_main: bool) -> None:
    """Refuse to resume a different run; with ``resume=False`` clear the old outputs; write config.json."""
    config_path = out_dir / "config.json"
    if config_path.exists() and resume:
        try:
            old = json.loads(config_path.read_text())
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{config_path}: not valid JSON ({e}); start over (resume=False, "
                                  f"`mqvae train --no-resume`, `mqvae run --force train-vae`)")
        if old.get("fingerprint") != resolved["fingerprint"]:
            diffs = diff_configs(_comparable(old), _comparable(resolved)) or ["fingerprint differs"]
            raise CheckpointError(
                f"{out_dir}: holds a run with a different configuration, cannot resume: " + "; ".join(diffs)
                + ". Use another folder, or start over (resume=False / `mqvae train --no-resume`)."
            )
    elif not resume and is_main:
        for p in (out_dir / "metrics.jsonl", out_dir / "summary.json", config_path):
            if p.exists():
                p.unlink()
        for d in (out_dir / "checkpoints", out_dir / "median", out_dir / "tensorboard"):
            if d.exists():
                shutil.rmtree(d)
    if is_main:
        atomic_write_text(config_path, dumps(resolved))


def _init_or_restore(run: TrainRun, mngr, data: _Data, resume: bool, model_entry: Mapping):
    """``(state, start_epoch)``: the latest checkpoint (``metrics.jsonl`` cut back to it) or a fresh init."""
    tc, progs = run.tc, run.progs
    S, S_pad = tc.num_seeds, progs.num_seeds_padded
    latest = mngr.latest_step() if resume else None
    if latest is None:
        if run.is_main and run.metrics_path.exists():
            run.metrics_path.unlink()
        if run.is_main and (run.out_dir / "tensorboard").exists():  # the event files restart with the metrics
            shutil.rmtree(run.out_dir / "tensorboard")
        return progs.init(*seed_inputs(progs, S)), 0
    model = model_from_entry(model_entry, tc.conv_impl)
    host_state, latest = _restore_newest_intact(run, mngr, model, make_optimizer(tc), data)
    state = jax.tree.map(
        lambda x: put_global(np.concatenate([x, np.zeros((S_pad - S,) + x.shape[1:], x.dtype)]) if S_pad > S else x,
                             progs.seed_sharding),
        host_state,
    )
    if S_pad > S:  # padded seeds stay inert
        state = state.replace(alive=put_global(np.arange(S_pad) < S, progs.seed_sharding) & state.alive)
    rows = [r for r in read_metrics_file(run.metrics_path) if r.get("epoch", 0) <= int(latest)]
    if run.is_main:
        atomic_write_text(run.metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
    return state, int(latest)


def _restore_newest_intact(run: TrainRun, mngr, model, tx, data: _Data):
    """``(host_state, step)`` of the newest checkpoint that restores and matches its checksums.

    A corrupt newer checkpoint is reported, deleted (so training can write that step again) and
    the next older one tried; with none intact, one :class:`CheckpointError` line lists them."""
    tc = run.tc
    corrupt = []
    for step in sorted(mngr.all_steps(), reverse=True):
        try:
            state = restore_checkpoint(mngr, step, tc.num_seeds, model, tx, data.img_shape, data.vec_dim, tc,
                                       run.fingerprint)
        except CorruptCheckpointError as e:
            corrupt.append((step, str(e)))
            continue
        for bad, why in corrupt:
            print(f"[train-vae] warning: {why}; deleted it and resumed from the intact checkpoint of epoch {step}",
                  file=sys.stderr, flush=True)
            if run.is_main:
                mngr.delete(bad)
        return state, int(step)
    raise CheckpointError(
        f"{run.out_dir / 'checkpoints'}: no intact checkpoint to resume from ("
        + "; ".join(why for _, why in corrupt)
        + "); start over: `mqvae train ... --no-resume`, or `mqvae run ... --force train-vae`"
    )


def _epochs(run: TrainRun, mngr, state, start_epoch: int, dev: dict, progress: bool, on_event) -> dict:
    """The epoch loop: train, validate, write metrics, checkpoint; returns the final state and timings."""
    if progress:  # tqdm.auto (and its notebook check) loads only when a bar is shown
        from tqdm.auto import tqdm
    else:  # tqdm.auto warns (TqdmWarning) in a notebook without ipywidgets even for a disabled bar
        from tqdm import tqdm

    tc, progs = run.tc, run.progs
    seed_idx, _ = seed_inputs(progs, tc.num_seeds)
    reported_dead = set()
    if start_epoch:
        h = to_host({"alive": state.alive})
        reported_dead = {i for i in range(tc.num_seeds) if not h["alive"][i]}
    images_per_epoch = tc.num_seeds * progs.steps * tc.batch_size
    out = {"train_time": 0.0, "epochs_run": 0, "first_epoch_s": 0.0, "last_val": None,
           "images_per_epoch": images_per_epoch, "seed_idx": seed_idx}
    bar = tqdm(total=tc.epochs, initial=start_epoch, disable=not (progress and run.is_main),
               desc=f"train {run.label}" if run.label else "train-vae", unit="epoch", dynamic_ncols=True)
    write = (lambda m: bar.write(m, file=sys.stderr)) if progress else (lambda m: print(m, file=sys.stderr))
    logs = tensorboard_logs(run, start_epoch) if run.is_main else {}
    try:
        for epoch0 in range(start_epoch, tc.epochs):
            epoch = epoch0 + 1
            t0 = time.perf_counter()
            state, tm = progs.epoch(state, seed_idx, jnp.asarray(epoch0, jnp.int32), dev["train_img"], dev["train_vec"])
            jax.block_until_ready(state.alive)
            dt = time.perf_counter() - t0
            if out["epochs_run"] == 0:
                out["first_epoch_s"] = dt  # includes compilation; left out of images/s when possible
            out["train_time"] += dt
            out["epochs_run"] += 1
            vm = progs.evaluate(state.params, seed_idx, dev["val_img"], dev["val_vec"])
            host = to_host({"train": tm, "val": vm, "alive": state.alive, "div_epoch": state.div_epoch,
                            "div_step": state.div_step, "div_term": state.div_term})
            out["last_val"] = host["val"]
            rows = epoch_rows(run, host, epoch, reported_dead, write)
            if run.is_main:
                append_rows(run.metrics_path, rows)
                for r in rows:
                    logs[r["seed"]].add(epoch, tensorboard_tags(r))
            if on_event:
                on_event("metrics_written", epoch)
            if epoch % tc.checkpoint_every == 0 or epoch == tc.epochs:
                save_checkpoint(mngr, epoch, state, tc.num_seeds, run.fingerprint)
                if on_event:
                    on_event("checkpoint_saved", epoch)
            bar.set_postfix(
                loss=f"{np.median([r['train_loss'] for r in rows]):.4g}" if rows else "nan",
                sparsity=f"{np.median([r['hoyer'] for r in rows]):.3f}" if rows else "nan",
                img_s=f"{images_per_epoch / dt:.0f}", alive=f"{len(rows)}/{tc.num_seeds}",
            )
            bar.update(1)
    finally:
        bar.close()
        for log in logs.values():
            log.close()
    out["state"] = state
    return out
