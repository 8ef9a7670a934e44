"""What a VAE training run records besides its checkpoints, and reading it back.

``metrics.jsonl`` (one row per epoch per live seed: :func:`read_metrics` reads it, a line cut
by a kill mid-write included), the same rows as TensorBoard event files
(``tensorboard/seed_<s>/``, tags ``val/<metric>`` and ``train/<metric>``), one record per
diverged seed (the divergence guard tripped, or the final validation loss is NaN / inf although
every step stayed finite; each with its ``cause``), the median seed (:func:`median_index`) and
``summary.json`` with the median model (``median/``). :func:`mqvae_jax.vae.train.train_vae`
calls these once per epoch and once at the end.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Mapping

import jax

from mqvae_jax.core.data import atomic_write_text
from mqvae_jax.core.events import ScalarLog
from mqvae_jax.core.likelihoods import MODEL_LIKELIHOOD_DEFAULTS
from mqvae_jax.vae.checkpoints import dumps, save_median
from mqvae_jax.vae.config import FORMAT_VERSION, GUARD_TERMS, VAL_METRICS, TrainingError
from mqvae_jax.vae.engine import to_host
from mqvae_jax.vae.run_context import TrainRun


def read_metrics_file(path: Path) -> list[dict]:
    """The rows of a ``metrics.jsonl`` file; a last line cut by a kill mid-write is dropped."""
    if not path.exists():
        return []
    rows = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # a line cut by a kill mid-write
                break
            raise TrainingError(f"{path}: line {i + 1} is not valid JSON")
    return rows


def read_metrics(run_dir) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` (one per epoch per live seed)."""
    return read_metrics_file(Path(run_dir) / "metrics.jsonl")


def divergence_record(seed_value, epoch, step, term_idx, steps_per_epoch) -> dict:
    """Where and on which term the divergence guard froze a seed, with its one-line message and
    its ``cause`` in a few words."""
    term = GUARD_TERMS[int(term_idx)]
    gstep = (int(epoch) - 1) * steps_per_epoch + int(step)
    return {
        "seed": int(seed_value), "epoch": int(epoch), "step": int(step), "global_step": gstep, "term": term,
        "cause": f"guard tripped on a non-finite {term} at epoch {int(epoch)}, step {int(step)}",
        "message": (f"seed {int(seed_value)} diverged at epoch {int(epoch)}, step {int(step)} (global step {gstep}): "
                    f"non-finite {term}; it keeps its last finite parameters and is left out of the median"),
    }


def nonfinite_loss_record(seed_value, epoch, loss: float) -> dict:
    """A seed the guard let through (every step stayed finite) whose final validation loss is
    not: it diverged all the same (its loss is NaN or inf on data it did not train on)."""
    kind = "NaN" if math.isnan(loss) else "inf"
    return {
        "seed": int(seed_value), "epoch": int(epoch), "term": "val_loss", "cause": f"{kind} validation loss",
        "message": (f"seed {int(seed_value)}: final validation loss is {loss} although every training step stayed "
                    f"finite; it is left out of the median"),
    }


def median_index(values: Mapping[int, float]) -> int | None:
    """Seed whose final validation loss is the median (lower middle for an even count)."""
    finite = sorted((v, s) for s, v in values.items() if math.isfinite(v))
    if not finite:
        return None
    return finite[(len(finite) - 1) // 2][1]


def epoch_rows(run: TrainRun, host: Mapping, epoch: int, reported_dead: set, write) -> list[dict]:
    """One metrics row per live seed; a seed that died this epoch is reported once."""
    rows = []
    for i, seed in enumerate(run.seeds):
        if not host["alive"][i]:
            if i not in reported_dead:
                reported_dead.add(i)
                rec = divergence_record(seed, host["div_epoch"][i], host["div_step"][i], host["div_term"][i],
                                         run.progs.steps)
                write(f"[divergence guard] {rec['message']}")
            continue
        row = {"epoch": epoch, "seed": seed}
        for k in VAL_METRICS:
            v = host["val"][k][i]
            row[k] = int(v) if k == "active_dims" else float(v)
        for k, v in host["train"].items():
            row[k] = int(v[i]) if k == "train_steps_ok" else float(v[i])
        rows.append(row)
    return rows


def tensorboard_logs(run: TrainRun, start_epoch: int) -> dict:
    """One TensorBoard run folder per seed, ``out_dir/tensorboard/seed_<s>`` (TensorBoard overlays
    them); on resume the epochs after the checkpoint are purged, as ``metrics.jsonl`` is cut."""
    purge = start_epoch + 1 if start_epoch else None
    return {s: ScalarLog(run.out_dir / "tensorboard" / f"seed_{s}", purge_step=purge) for s in run.seeds}


def tensorboard_tags(row: Mapping) -> dict:
    """A metrics row as TensorBoard tags: ``val/<metric>`` and ``train/<metric>``."""
    out = {}
    for k, v in row.items():
        if k in VAL_METRICS:
            out[f"val/{k}"] = v
        elif k.startswith("train_"):
            out[f"train/{k[len('train_'):]}"] = v
    return out


def append_rows(path: Path, rows: list[dict]) -> None:
    """Append rows to ``metrics.jsonl`` and fsync, so a row on disk survives a kill."""
    with open(path, "a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))
        f.flush()
        os.fsync(f.fileno())


def summarise(run: TrainRun, resolved: dict, loop: dict, dev: dict, devices, start_epoch: int) -> dict:
    """``summary.json`` and the median model (lower middle of the final validation losses)."""
    tc, progs, seeds, state = run.tc, run.progs, run.seeds, loop["state"]
    S = tc.num_seeds
    host = to_host({"alive": state.alive, "div_epoch": state.div_epoch, "div_step": state.div_step,
                    "div_term": state.div_term})
    last_val = loop["last_val"]
    if last_val is None:  # nothing left to train: evaluate the restored state for the summary
        last_val = to_host(progs.evaluate(state.params, loop["seed_idx"], dev["val_img"], dev["val_vec"]))
    final_loss = {seeds[i]: float(last_val["loss"][i]) for i in range(S)}
    diverged = [
        divergence_record(seeds[i], host["div_epoch"][i], host["div_step"][i], host["div_term"][i], progs.steps)
        if not host["alive"][i] else nonfinite_loss_record(seeds[i], tc.epochs, final_loss[seeds[i]])
        for i in range(S) if not host["alive"][i] or not math.isfinite(final_loss[seeds[i]])
    ]
    median_seed = median_index({seeds[i]: final_loss[seeds[i]] for i in range(S) if host["alive"][i]})
    epochs_run, train_time, first = loop["epochs_run"], loop["train_time"], loop["first_epoch_s"]
    ipe = loop["images_per_epoch"]
    summary = {
        "label": resolved["label"],
        "epochs": tc.epochs,
        "seeds": seeds,
        "median_seed": median_seed,
        "median_index": None if median_seed is None else seeds.index(median_seed),
        "selection": "median of the final validation loss over the seeds that did not diverge "
                     "(lower middle for an even count)",
        "final_val_loss": {str(s): v for s, v in final_loss.items()},
        "final_val": {str(seeds[i]): {k: (int(last_val[k][i]) if k == "active_dims" else float(last_val[k][i]))
                                      for k in VAL_METRICS} for i in range(S)},
        "diverged": diverged,
        "images_per_s": (ipe * (epochs_run - 1) / (train_time - first)) if epochs_run > 1
        else (ipe / train_time if train_time > 0 else None),
        "images_per_s_note": "training images/s over all seeds, first epoch of this call (compilation) excluded "
                             "when more than one epoch ran",
        "first_epoch_s_incl_compile": first,
        "train_wall_s": train_time,
        "epochs_run_this_call": epochs_run,
        "resumed_from_epoch": start_epoch,
        "steps_per_epoch": progs.steps,
        "devices": len(devices),
        "platform": devices[0].platform,
    }
    if "temperature" in resolved:  # the temperature rule's record (temperature="auto")
        summary["temperature"] = resolved["temperature"]
    if median_seed is not None:
        i = seeds.index(median_seed)
        params_i = to_host(jax.tree.map(lambda x: x[i], state.params))
        if run.is_main:
            mm = resolved["model"]
            save_median(run.out_dir, params_i, {
                "format_version": FORMAT_VERSION, "latent_dim": mm["latent_dim"], "vec_dim": mm["vec_dim"],
                "img_shape": mm["img_shape"], **({"vec_norm": mm["vec_norm"]} if "vec_norm" in mm else {}),
                **{k: mm[k] for k in MODEL_LIKELIHOOD_DEFAULTS if k in mm},
                "seed": median_seed, "epoch": tc.epochs,
                "fingerprint": run.fingerprint, "qvae": resolved["qvae"], "label": resolved["label"],
                "val_loss": final_loss[median_seed],
            })
    else:
        print(f"[train-vae] every seed diverged; no median model saved in {run.out_dir}", file=sys.stderr)
    if run.is_main:
        atomic_write_text(run.out_dir / "summary.json", dumps(summary))
    return summary
