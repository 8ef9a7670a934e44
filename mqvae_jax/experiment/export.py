"""``mqvae export RUN DEST``: a finished run folder's small artifacts, enough to regenerate its
report, without its multi-hundred-MB datasets and checkpoints (for committing a run's report
inputs to the repository).

DEST gets ``config.json``, every ``stage.json`` and of each stage's recorded outputs the ones
:func:`kept` says: the JSON / JSONL records after collect's (summaries, the training runs' ``config.json`` and
``metrics.jsonl``, analyses, episodes; not the world models' ``history.json`` nor evaluate's
``vae_seed_<s>.json`` resume markers), analyze's ``recon.npz``, train-world's ``test_eval.npz``
and the whole report. Everything else (the dataset, checkpoints, median models,
``latents.npz``, ``world_model.npz``, TensorBoard files) is left out and listed in
``DEST/EXPORT.json`` with the size and sha256 its stage recorded, beside the source folder.

Every copy is checked against its stage's manifest, so a file that changed while it was copied
is refused, and DEST appears whole (built aside, renamed into place) or not at all. The run
folder's checks (:func:`mqvae_jax.experiment.records.check_inputs`) accept a left-out file for
the report only: ``mqvae report --out DEST --force`` regenerates the report, any other stage
refuses in one line.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import time
from pathlib import Path, PurePosixPath

from mqvae_jax.experiment.artifacts import (
    CONFIG_FILE,
    EXPORT_FILE,
    STAGE_FILE,
    load_run_config,
    read_export,
    read_stage_record,
)
from mqvae_jax.experiment.errors import CLIExit, ConfigError, Parser, StageError, cli_errors
from mqvae_jax.experiment.layout import write_json
from mqvae_jax.experiment.lock import check_out_dir
from mqvae_jax.experiment.records import (
    _sha256_file,
    command_line,
    rerun_command,
    stage_status,
)
from mqvae_jax.experiment.schema import task_stages

#: Folders of a stage whose files are never exported (models, training state, event files, a
#: subsampled dataset).
DROPPED_DIRS = frozenset({"checkpoints", "median", "tensorboard", "train_subset"})
#: Binary outputs the report reads (Fig. 7; the test-set figures and NLL tables).
KEPT_ARRAYS = frozenset({"recon.npz", "test_eval.npz"})
#: JSON files that are not report inputs: the world models' training curves, and evaluate's
#: per-VAE-seed resume markers (``evaluation.UNIT_DONE``; their episodes are in ``episodes.json``).
DROPPED_JSON = re.compile(r"history\.json|vae_seed_.+\.json")


def kept(stage: str, rel: str) -> bool:
    """Whether an exported run folder keeps output ``rel`` (relative to the stage's folder) of ``stage``."""
    if stage == "report":
        return True
    if stage == "collect":  # the report reads the collect stage's record (its sizes), not the dataset
        return False
    parts = PurePosixPath(rel).parts
    name = parts[-1]
    if DROPPED_DIRS.intersection(parts[:-1]) or DROPPED_JSON.fullmatch(name):
        return False
    return name.endswith((".json", ".jsonl")) or name in KEPT_ARRAYS


def _finished_records(run: Path, cfg) -> dict[str, dict]:
    """``{stage: stage.json}`` of every stage of the run's task, each up to date and its kept
    files intact (a file the export leaves out may be absent already: a run folder brought back
    from another machine without its checkpoints and datasets exports the same)."""
    records = {}
    for s in task_stages(cfg):
        rec = read_stage_record(run, s)
        dropped = {rel: info for rel, info in (rec or {}).get("outputs", {}).items() if not kept(s, rel)}
        status, info = stage_status(run, cfg, s, left_out=dropped)
        if status != "done":
            why = info.get("why") or ("never completed" if status == "new" else f"needs {info.get('missing')!r}")
            raise StageError(f"{run}: stage {s!r} is not complete ({why}); finish the run "
                             f"(`{rerun_command(cfg, run, s)}`) before exporting it")
        records[s] = read_stage_record(run, s)
    return records


def _copy_checked(src: Path, dst: Path, info: dict) -> None:
    """Copy ``src`` to ``dst`` and check the copy against the stage's manifest entry ``info``."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    if dst.stat().st_size != info["size"] or _sha256_file(dst) != info["sha256"]:
        raise StageError(f"{src}: changed while it was exported (its sha256 is not the one its stage recorded); "
                         "export again once no command works in the run folder")


def _fill(tmp: Path, run: Path, records: dict[str, dict]) -> tuple[dict, int, int]:
    """Copy the kept files into ``tmp``: ``(left_out, files kept, bytes kept)``."""
    shutil.copyfile(run / CONFIG_FILE, tmp / CONFIG_FILE)
    left_out, n, size = {}, 0, 0
    for s, rec in records.items():
        (tmp / s).mkdir()
        shutil.copyfile(run / s / STAGE_FILE, tmp / s / STAGE_FILE)
        for rel, info in sorted(rec["outputs"].items()):
            if kept(s, rel):
                _copy_checked(run / s / rel, tmp / s / rel, info)
                n, size = n + 1, size + info["size"]
            else:
                left_out[f"{s}/{rel}"] = {"stage": s, "size": info["size"], "sha256": info["sha256"]}
    return left_out, n, size


def export_run(run, dest, progress: bool = True) -> dict:
    """Export finished run folder ``run`` into the new folder ``dest`` (see the module
    docstring); returns the ``EXPORT.json`` record. Refused (nothing created) when ``run`` is not
    a finished run folder, is an export itself, or ``dest`` is not new and writable."""
    run, dest = Path(run), Path(dest)
    cfg, *_ = load_run_config(run)
    if (prev := read_export(run)) is not None:
        raise StageError(f"{run} is an exported run folder itself; export from the full run ({prev['source']})")
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise ConfigError("DEST", f"{dest} exists and is not an empty folder; export into a new folder")
    records = _finished_records(run, cfg)
    check_out_dir(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.export-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)  # left by a killed export of this pid's number
    tmp.mkdir()
    try:
        left_out, n, size = _fill(tmp, run, records)
        rec = {"source": str(run), "command": command_line(), "exported": time.time(),
               "task": cfg.task, "preset": cfg.preset,
               "fingerprints": {s: r["fingerprint"] for s, r in records.items()},
               "kept": {"files": n, "bytes": size},
               "left_out_bytes": sum(v["size"] for v in left_out.values()), "left_out": left_out}
        write_json(tmp / EXPORT_FILE, rec)
        os.replace(tmp, dest)  # whole or not at all (an empty dest folder is replaced)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if progress:
        print(f"exported {n} files ({size / 1e6:.1f} MB) of {run} to {dest}; {len(left_out)} files "
              f"({rec['left_out_bytes'] / 1e6:.1f} MB) left out, listed in {dest / EXPORT_FILE}", file=sys.stderr)
    return rec


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mqvae export`` (also read by the docs-command test)."""
    p = Parser(prog="mqvae export", description="Copy a finished run folder's report inputs "
                                "(records, summaries, the report) to DEST without its datasets and models; "
                                "DEST/EXPORT.json lists what was left out. Layout: docs/pipeline.md.")
    p.add_argument("run", help="finished run folder (mqvae run ... --out RUN)")
    p.add_argument("dest", help="new folder to create")
    p.add_argument("--no-progress", action="store_true", help="no summary line")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    return p


def export_main(argv=None) -> int:
    """``mqvae export RUN DEST [--no-progress] [--debug]``: exit codes as ``mqvae run``
    (docs/pipeline.md): 2 DEST not new or not writable, 6 RUN not a finished full run folder."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        with cli_errors("mqvae export", debug=args.debug):
            export_run(args.run, args.dest, progress=not args.no_progress)
    except CLIExit as e:
        return e.code
    return 0
