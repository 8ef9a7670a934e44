"""The experiment pipeline: one command from data to the paper's figures.

``mqvae run TASK --preset quick|paper|tiny --out DIR`` runs six stages, each also a
subcommand, each reading and writing its own folder ``DIR/<stage>/`` (layout:
docs/pipeline.md):

1. ``collect``      the task's dataset (:mod:`mqvae_jax.core.data` format)
2. ``train-vae``    VAE / beta-VAE / q-VAE over ``train.num_seeds`` seeds, median model kept
3. ``analyze``      Hoyer sparsity, per-dimension std, the 0.15 mask, reconstructions
4. ``train-world``  world models on masked and unmasked latents; test NLL; H-step predictions
5. ``evaluate``     closed-loop control with the real-time CEM
6. ``report``       ``report.md`` and PNG figures

A stage that completes writes ``DIR/<stage>/stage.json`` holding the hash of the config
sections it reads (:func:`mqvae_jax.experiment.config.stage_hash`), the fingerprints of its inputs (the
upstream stages' ``stage.json``), and a manifest (size + sha256) of its output files. On a
rerun a stage is skipped when its config hash and input fingerprints are unchanged and its
outputs are still there; ``--force`` (all stages) or ``--force STAGE`` reruns. A stage whose
config changed starts from an empty folder; one that was interrupted with the same config
keeps its folder (VAE training resumes from its checkpoints).

Before a stage runs or is skipped, every upstream stage it reads must be up to date under the
config in use: its recorded config hash, inputs and output files
(:func:`mqvae_jax.experiment.records.check_inputs`). Otherwise the command stops with one line
naming the stage, the changed key or file and the command that reruns it, before anything is
written; the report is thus only made from stages built with the config it prints. A stage
command without TASK reads ``DIR/config.json`` through
:func:`mqvae_jax.experiment.artifacts.load_run_config`, which refuses a file whose config is
not its preset + overrides. A command refused before it wrote anything leaves no ``--out``
folder behind.

Python API: :func:`run_pipeline`, :func:`run_stage`, :func:`stage_status`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Collection, Mapping, Sequence

import jax

from mqvae_jax.experiment.presets import make_config
from mqvae_jax.experiment.artifacts import CONFIG_FILE, EXPORT_FILE, load_run_config, read_record
from mqvae_jax.experiment.errors import CLIExit, Parser, cli_errors, quiet_library_warnings
from mqvae_jax.experiment.lock import run_folder_lock
from mqvae_jax.experiment.records import (  # noqa: F401  (P.content_manifest, P.STAGE_DEPS etc.)
    ATTEMPT_FILE, BOOKKEEPING, OPTIONAL_DEPS, STAGE_DEPS, TENSORBOARD_PREFIX, VOLATILE_KEYS, _orbax_dirs,
    _sha256_file, check_inputs, command_line, content_manifest, output_manifest, outputs_intact, stage_status,
)
from mqvae_jax.experiment.stages import (  # noqa: F401
    STAGE_CHECKS, STAGE_FUNCS, StageContext, StageError, preflight,
)
from mqvae_jax.experiment.layout import (  # noqa: F401  (P.read_stage)
    STAGE_FILE, read_stage, write_json,
)
from envs.registry import task_names
from mqvae_jax.experiment.errors import ConfigError
from mqvae_jax.experiment.schema import task_stages
from mqvae_jax.experiment.config import (
    PRESET_NAMES,
    STAGES,
    RunConfig,
    apply_overrides,
    save_config,
    stage_config,
    stage_hash,
    to_dict,
    validate,
)


@dataclasses.dataclass
class StageResult:
    stage: str
    skipped: bool
    record: dict


# --------------------------------------------------------------------------- compilation cache


def enable_compilation_cache(path=None) -> str | None:
    """Keep XLA compilations on disk across processes.

    Compiling the VAE's training program takes tens of seconds per method on a 2-core CPU,
    far more than a tiny or quick run trains; with the cache a rerun (or the notebook after
    the tests) reuses it. The cache is keyed on the program, the compile options and the
    JAX version, so numbers do not change. ``MQVAE_JAX_CACHE=0`` turns it off,
    ``MQVAE_JAX_CACHE=DIR`` moves it (default ``~/.cache/mqvae-jax/xla``); a cache dir
    already configured in JAX is left alone. Returns the dir in use, or ``None``.
    """
    env = os.environ.get("MQVAE_JAX_CACHE")
    if env == "0":
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = env or os.path.join(base, "mqvae-jax", "xla")
    jax.config.update("jax_compilation_cache_dir", str(path))
    try:  # a compile before this call may have initialised the cache as disabled
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        pass
    return str(path)


# --------------------------------------------------------------------------- hashing / records
# (what a stage's outputs hold, by content: mqvae_jax.experiment.records)


def _fingerprint(config_hash: str, inputs: Mapping, content: Mapping) -> str:
    blob = json.dumps({"config": config_hash, "inputs": dict(inputs), "content": dict(content)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


#: The old private name of :func:`mqvae_jax.experiment.records.outputs_intact`.
_outputs_intact = outputs_intact


def _environment() -> dict:
    return {"python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "machine": platform.machine(),
            "node": platform.node(), "cpus": os.cpu_count()}


def partial_dir(root, stage: str) -> Path:
    """Where ``stage`` works until its outputs are valid: ``ROOT/.<stage>.partial``."""
    return Path(root) / f".{stage}.partial"


def _old_dir(root, stage: str) -> Path:
    return Path(root) / f".{stage}.old"


def _swap_in(root: Path, stage: str) -> None:
    """Replace ``ROOT/<stage>`` by the finished partial folder: two renames, the old outputs
    deleted only after the new ones are in place (:func:`_recover` completes a swap that a
    kill interrupted)."""
    final, partial, old = root / stage, partial_dir(root, stage), _old_dir(root, stage)
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(partial, final)
    if old.exists():
        shutil.rmtree(old)


def _recover(root: Path, stage: str) -> None:
    """Finish or undo a swap that was killed half-way (see :func:`_swap_in`)."""
    final, partial, old = root / stage, partial_dir(root, stage), _old_dir(root, stage)
    if (partial / STAGE_FILE).exists():  # complete and valid, killed before or during the swap
        _swap_in(root, stage)
    elif old.exists():
        if final.exists():
            shutil.rmtree(old)  # the swap finished; only the clean-up was cut
        else:
            os.replace(old, final)


def run_stage(name: str, cfg: RunConfig, root, force: bool = False, progress: bool = True) -> StageResult:
    """Run (or skip) one stage, holding the run folder's lock.

    The stage works in ``ROOT/.<stage>.partial`` and replaces ``ROOT/<stage>`` only once its
    outputs pass the stage's check (:data:`mqvae_jax.experiment.stages.STAGE_CHECKS`): a failed,
    invalid or interrupted attempt never deletes or alters the last complete outputs. An
    interrupted attempt with the same config and inputs is resumed in its partial folder.

    Raises :class:`StageError` when an upstream stage is missing, out of date under ``cfg``
    (:func:`mqvae_jax.experiment.records.check_inputs`) or the outputs are invalid,
    :class:`ConfigError` when the config breaks a rule that depends on upstream outputs.
    """
    _stage_list(cfg, [name], "stage")
    root = Path(root)
    with run_folder_lock(root):
        return _run_stage_locked(name, cfg, root, force, progress)


def _run_stage_locked(name: str, cfg: RunConfig, root: Path, force: bool, progress: bool,
                      verified: Collection[str] = ()) -> StageResult:
    """:func:`run_stage` under the lock; the upstream stages in ``verified`` were checked (or run)
    under ``cfg`` by the caller already."""
    _recover(root, name)
    export = check_inputs(root, cfg, name, skip=verified)
    status, inputs = stage_status(root, cfg, name, force=force)
    if status == "blocked":
        dep = inputs["missing"]
        raise StageError(f"stage {name!r} needs stage {dep!r} first: run `mqvae {dep} --out {root}` "
                         f"(or `mqvae run {cfg.task} --preset {cfg.preset} --out {root}`)")
    if export is not None and progress:
        print(f"[{name}] {root} is an exported run folder: {len(export['left_out'])} files of its stages were "
              f"exported without them ({EXPORT_FILE}); the report reads none of them", file=sys.stderr, flush=True)
    if status == "done" and not force:
        rec = read_stage(root, name)
        if progress:
            print(f"[{name}] up to date (config {rec['config_hash']}), skipped; --force {name} reruns",
                  file=sys.stderr, flush=True)
        return StageResult(name, True, rec)
    why = inputs.pop("why", None)
    preflight(cfg, root, name)  # before anything is written
    return _attempt(name, cfg, root, force, progress, inputs, why)


def _attempt(name: str, cfg: RunConfig, root: Path, force: bool, progress: bool, inputs: dict,
             why: str | None) -> StageResult:
    """Run stage ``name`` in its partial folder (resumed when the last attempt had this config and
    these inputs), check its outputs, record ``stage.json`` and swap the folder in."""
    enable_compilation_cache()
    folder = partial_dir(root, name)
    h = stage_hash(cfg, name)
    attempt = folder / ATTEMPT_FILE
    prev = _read_attempt(attempt)
    keep = not force and prev is not None and prev.get("config_hash") == h and prev.get("inputs") == inputs
    if folder.exists() and not keep:
        shutil.rmtree(folder)  # an abandoned attempt of another config: never a complete output
    folder.mkdir(parents=True, exist_ok=True)
    write_json(attempt, {"config_hash": h, "inputs": inputs, "started": time.time(),
                         "failed_before": (prev or {}).get("failed")})

    ctx = StageContext(cfg=cfg, root=root, stage=name, progress=progress, workdir=folder)
    if keep:
        ctx.log("resuming the interrupted attempt (same config)" + (" after a failure" if prev.get("failed") else ""))
    else:
        ctx.log("running" + (f" ({why})" if why else ""))
    t0 = time.time()
    summary = STAGE_FUNCS[name](ctx) or {}
    wall = time.time() - t0
    problems = STAGE_CHECKS[name](ctx) if name in STAGE_CHECKS else []
    if problems:
        write_json(attempt, {"config_hash": h, "inputs": inputs, "started": t0, "failed": problems})
        raise StageError(f"stage {name!r} failed, not marked done: " + "; ".join(problems)
                         + (f" (the previous complete outputs in {root / name} are kept)" if (root / name).exists() else ""))
    content = content_manifest(folder)
    rec = {
        "stage": name, "config_hash": h, "config": stage_config(cfg, name), "inputs": inputs,
        "outputs": output_manifest(folder), "content": content, "fingerprint": _fingerprint(h, inputs, content),
        "started": t0, "finished": time.time(), "wall_s": wall, "summary": summary,
        "environment": _environment(), "command": command_line(),
    }
    attempt.unlink(missing_ok=True)
    write_json(folder / STAGE_FILE, rec)
    _swap_in(root, name)
    ctx.log(f"done in {wall:.1f} s")
    return StageResult(name, False, rec)


def _read_attempt(path: Path) -> dict | None:
    try:
        return read_record(path, optional=True)
    except StageError:
        return None  # an attempt record cut by a kill: the attempt starts afresh


def _stage_list(cfg: RunConfig, stages: Sequence[str] | None, key: str = "stages") -> list[str]:
    """``stages`` (default: all of the task's) checked and in pipeline order; :class:`ConfigError`
    naming an unknown stage or one the task does not have."""
    own = task_stages(cfg)
    stages = list(own) if stages is None else list(stages)
    for s in stages:
        if s not in STAGES:
            raise ConfigError(key, f"unknown stage {s!r}; expected some of {list(STAGES)}")
        if s not in own:
            raise ConfigError(key, f"{s!r}: task {cfg.task} has no closed loop; its stages are {list(own)}")
    return [s for s in STAGES if s in stages]


def _forced(force: Sequence[str] | bool) -> set[str]:
    forced = set(STAGES) if force is True else set(force or ())
    for s in forced:
        if s not in STAGES:
            raise ConfigError("force", f"unknown stage {s!r}; expected some of {list(STAGES)}")
    return forced


def run_pipeline(cfg: RunConfig, root, stages: Sequence[str] | None = None, force: Sequence[str] | bool = (),
                 progress: bool = True, overrides: Sequence[str] = ()) -> dict[str, StageResult]:
    """Run ``stages`` (default: all six) in order, skipping those that are up to date.

    ``force``: ``True`` reruns every stage; a list reruns the named ones (their downstream
    stages rerun when the forced stage's outputs change). Every upstream stage a listed stage
    reads that is not listed itself must be up to date under ``cfg``, checked before anything
    is written (``config.json`` included). Returns ``{stage: StageResult}``.
    """
    cfg = validate(cfg)
    stages, forced = _stage_list(cfg, stages), _forced(force)
    with run_folder_lock(Path(root)):
        return _run_stages(cfg, Path(root), stages, forced, progress, overrides, banners=progress)


def _run_stages(cfg: RunConfig, root: Path, stages: Sequence[str], forced: Collection[str], progress: bool,
                overrides: Sequence[str], banners: bool) -> dict[str, StageResult]:
    """The stages in order under the held lock: the upstream stages outside ``stages`` checked,
    then ``config.json`` saved, then each stage run or skipped."""
    for s in stages:
        check_inputs(root, cfg, s, skip=stages)
    save_config(cfg, root / CONFIG_FILE, task=cfg.task, preset=cfg.preset, overrides=list(overrides))
    results, verified = {}, {d for s in stages for d in (*STAGE_DEPS[s], *OPTIONAL_DEPS.get(s, ()))}
    t0 = time.time()
    for i, s in enumerate(stages):
        if banners:
            print(f"== stage {i + 1}/{len(stages)}: {s} ({time.time() - t0:.0f} s elapsed)", file=sys.stderr,
                  flush=True)
        results[s] = _run_stage_locked(s, cfg, root, s in forced, progress, verified=verified)
    if banners:
        print(f"== pipeline finished in {time.time() - t0:.0f} s; report: {root / 'report' / 'report.md'}",
              file=sys.stderr, flush=True)
    return results


# --------------------------------------------------------------------------- CLI


def _parser(prog: str, stage: str | None) -> argparse.ArgumentParser:
    what = "the whole pipeline" if stage is None else f"stage {stage!r} of the pipeline"
    p = Parser(prog=prog, description=f"Run {what}. Layout of --out: docs/pipeline.md.")
    p.add_argument("task", nargs="?" if stage else None, choices=task_names(),
                   help="task; a stage run may omit it to reuse the task/preset/overrides saved in OUT/config.json")
    p.add_argument("--preset", choices=PRESET_NAMES, default=None,
                   help="settings preset (default quick; tiny is for tests)")
    p.add_argument("--out", default=None, help="run folder (default runs/<task>-<preset>)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.epochs=5 (repeatable)")
    if stage is None:
        p.add_argument("--force", action="append", nargs="?", const="all", default=[], metavar="STAGE",
                       help="rerun even if up to date: all stages, or the named one (repeatable)")
        p.add_argument("--stages", default=None, help="comma list of stages to run (default all)")
    else:  # the same form as mqvae run's, so that the skip message's "--force STAGE" works for both
        p.add_argument("--force", nargs="?", const=stage, default=None, choices=[stage], metavar="STAGE",
                       help=f"rerun even if up to date (STAGE, if given, is {stage})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars / stage messages")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    return p


def resolve_config(task: str | None, preset: str | None, overrides: Sequence[str], out: str | None):
    """``(cfg, out_dir, overrides)`` from CLI arguments; a stage run without ``task`` reuses
    ``OUT/config.json``, checked (:func:`mqvae_jax.experiment.artifacts.load_run_config`)."""
    if task is None:
        if out is None:
            raise ConfigError("task", "give TASK, or --out of an existing run to reuse its config")
        saved = Path(out) / CONFIG_FILE
        if Path(out).exists() and not Path(out).is_dir():
            raise ConfigError("--out", f"{out} is a file, not a run folder")
        if not saved.exists():
            raise ConfigError("task", f"no TASK given and {saved} does not exist")
        _, task, saved_preset, base_overrides = load_run_config(out)
        preset = preset or saved_preset
        overrides = base_overrides + list(overrides) if preset == saved_preset else list(overrides)
    preset = preset or "quick"
    cfg = validate(apply_overrides(make_config(task, preset), overrides))
    out_dir = Path(out) if out else Path("runs") / f"{task}-{preset}"
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError("--out", f"{out_dir} is a file, not a run folder")
    return cfg, out_dir, list(overrides)


def _main(argv, stage: str | None) -> int:
    prog = "mqvae run" if stage is None else f"mqvae {stage}"
    args = _parser(prog, stage).parse_args(argv)
    try:
        with cli_errors(prog, debug=args.debug), quiet_library_warnings(args.debug):
            cfg, out, overrides = resolve_config(args.task, args.preset, args.overrides, args.out)
            if args.print_config:
                print(json.dumps(to_dict(cfg), indent=2))
                return 0
            if stage is None:  # checked before the lock creates --out: a refused command leaves nothing
                listed = None if args.stages is None else [s.strip() for s in args.stages.split(",") if s.strip()]
                stages, forced = _stage_list(cfg, listed), _forced(True if "all" in args.force else args.force)
            else:
                stages, forced = _stage_list(cfg, [stage], "stage"), {stage} if args.force else set()
            with run_folder_lock(out, command=" ".join([prog, *argv])):  # before anything is written
                _run_stages(cfg, out, stages, forced, not args.no_progress, overrides,
                            banners=stage is None and not args.no_progress)
    except CLIExit as e:
        return e.code
    return 0


def run_main(argv=None) -> int:
    """``mqvae run TASK --preset P --out DIR [--set k=v] [--force [STAGE]] [--stages a,b]``."""
    return _main(sys.argv[1:] if argv is None else argv, None)


def collect_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "collect")


def train_vae_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "train-vae")


def analyze_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "analyze")


def train_world_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "train-world")


def evaluate_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "evaluate")


def report_main(argv=None) -> int:
    return _main(sys.argv[1:] if argv is None else argv, "report")
