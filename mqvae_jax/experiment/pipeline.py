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
from typing import Mapping, Sequence


from mqvae_jax.experiment.presets import make_config
from mqvae_jax.experiment.errors import CLIExit, cli_errors
from mqvae_jax.experiment.lock import run_folder_lock
from mqvae_jax.experiment.records import (  # noqa: F401  (P.content_manifest etc.)
    ATTEMPT_FILE, BOOKKEEPING, TENSORBOARD_PREFIX, VOLATILE_KEYS, _orbax_dirs, _sha256_file, command_line,
    content_manifest, output_manifest,
)
from mqvae_jax.experiment.stages import (  # noqa: F401
    STAGE_CHECKS, STAGE_FUNCS, StageContext, StageError, preflight, task_module,
)
from mqvae_jax.experiment.layout import (
    STAGE_FILE, read_json, read_stage, write_json,
)
from mqvae_jax.experiment.config import (
    PRESET_NAMES,
    STAGES,
    TASKS,
    ConfigError,
    RunConfig,
    apply_overrides,
    save_config,
    stage_config,
    stage_hash,
    to_dict,
    validate,
)

CONFIG_FILE = "config.json"

#: Upstream stages each stage reads (its inputs). ``report`` reads whichever are complete.
STAGE_DEPS: dict[str, tuple[str, ...]] = {
    "collect": (),
    "train-vae": ("collect",),
    "analyze": ("collect", "train-vae"),
    "train-world": ("collect", "train-vae", "analyze"),
    "evaluate": ("train-vae", "analyze", "train-world"),
    "report": (),
}
OPTIONAL_DEPS = {"report": ("collect", "train-vae", "analyze", "train-world", "evaluate")}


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
    import jax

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


def _outputs_intact(folder: Path, manifest: Mapping) -> str | None:
    """``None`` when every recorded output is there with its size and (outside orbax folders,
    which are verified by their own checksums when read) its sha256; else what is wrong."""
    orbax = {d.relative_to(folder).as_posix() + "/" for d in _orbax_dirs(folder)} if folder.is_dir() else set()
    for rel, info in manifest.items():
        p = folder / rel
        if not p.is_file():
            return f"{p} is missing"
        if p.stat().st_size != info["size"]:
            return f"{p} changed size"
        if not any(rel.startswith(o) for o in orbax) and _sha256_file(p) != info["sha256"]:
            return f"{p} changed content (sha256)"
    return None


def _environment() -> dict:
    import jax

    return {"python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "machine": platform.machine(),
            "node": platform.node(), "cpus": os.cpu_count()}


def stage_status(root, cfg: RunConfig, stage: str) -> tuple[str, dict]:
    """``(status, inputs)``: status ``"done"`` (skippable), ``"stale"`` (config or an input
    changed, or an output is missing or altered), ``"new"`` (never completed) or ``"blocked"``
    (an upstream stage is not complete). ``inputs`` maps upstream stage -> fingerprint; a
    ``"stale"`` status carries the reason under ``"why"``."""
    root = Path(root)
    inputs = {}
    for dep in STAGE_DEPS[stage]:
        rec = read_stage(root, dep)
        if rec is None:
            return "blocked", {"missing": dep}
        inputs[dep] = rec["fingerprint"]
    for dep in OPTIONAL_DEPS.get(stage, ()):
        rec = read_stage(root, dep)
        if rec is not None:
            inputs[dep] = rec["fingerprint"]
    rec = read_stage(root, stage)
    if rec is None:
        return "new", inputs
    if rec.get("config_hash") != stage_hash(cfg, stage):
        return "stale", {**inputs, "why": "its config changed"}
    if rec.get("inputs") != inputs:
        return "stale", {**inputs, "why": "an upstream stage changed"}
    why = _outputs_intact(root / stage, rec.get("outputs", {}))
    if why:
        return "stale", {**inputs, "why": why}
    return "done", inputs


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

    Raises :class:`StageError` when an upstream stage is missing or the outputs are invalid,
    :class:`ConfigError` when the config breaks a rule that depends on upstream outputs.
    """
    if name not in STAGE_FUNCS:
        raise ConfigError("stage", f"unknown stage {name!r}; expected one of {list(STAGES)}")
    root = Path(root)
    with run_folder_lock(root):
        return _run_stage_locked(name, cfg, root, force, progress)


def _run_stage_locked(name: str, cfg: RunConfig, root: Path, force: bool, progress: bool) -> StageResult:
    _recover(root, name)
    status, inputs = stage_status(root, cfg, name)
    if status == "blocked":
        dep = inputs["missing"]
        raise StageError(f"stage {name!r} needs stage {dep!r} first: run `mqvae {dep} --out {root}` "
                         f"(or `mqvae run {cfg.task} --preset {cfg.preset} --out {root}`)")
    if status == "done" and not force:
        rec = read_stage(root, name)
        if progress:
            print(f"[{name}] up to date (config {rec['config_hash']}), skipped; --force {name} reruns",
                  file=sys.stderr, flush=True)
        return StageResult(name, True, rec)
    why = inputs.pop("why", None)
    preflight(cfg, root, name)  # before anything is written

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
    outputs = output_manifest(folder)
    content = content_manifest(folder)
    rec = {
        "stage": name,
        "config_hash": h,
        "config": stage_config(cfg, name),
        "inputs": inputs,
        "outputs": outputs,
        "content": content,
        "fingerprint": _fingerprint(h, inputs, content),
        "started": t0,
        "finished": time.time(),
        "wall_s": wall,
        "summary": summary,
        "environment": _environment(),
        "command": command_line(),
    }
    attempt.unlink(missing_ok=True)
    write_json(folder / STAGE_FILE, rec)
    _swap_in(root, name)
    ctx.log(f"done in {wall:.1f} s")
    return StageResult(name, False, rec)


def _read_attempt(path: Path) -> dict | None:
    try:
        return read_json(path)
    except (OSError, json.JSONDecodeError):
        return None


def run_pipeline(cfg: RunConfig, root, stages: Sequence[str] | None = None, force: Sequence[str] | bool = (),
                 progress: bool = True, overrides: Sequence[str] = ()) -> dict[str, StageResult]:
    """Run ``stages`` (default: all six) in order, skipping those that are up to date.

    ``force``: ``True`` reruns every stage; a list reruns the named ones (their downstream
    stages rerun when the forced stage's outputs change). Returns ``{stage: StageResult}``.
    """
    cfg = validate(cfg)
    root = Path(root)
    stages = list(STAGES) if stages is None else list(stages)
    for s in stages:
        if s not in STAGES:
            raise ConfigError("stages", f"unknown stage {s!r}; expected some of {list(STAGES)}")
    stages = [s for s in STAGES if s in stages]  # pipeline order
    forced = set(STAGES) if force is True else set(force or ())
    for s in forced:
        if s not in STAGES:
            raise ConfigError("force", f"unknown stage {s!r}; expected some of {list(STAGES)}")
    with run_folder_lock(root):
        save_config(cfg, root / CONFIG_FILE, task=cfg.task, preset=cfg.preset, overrides=list(overrides))
        results = {}
        t0 = time.time()
        for i, s in enumerate(stages):
            if progress:
                print(f"== stage {i + 1}/{len(stages)}: {s} ({time.time() - t0:.0f} s elapsed)", file=sys.stderr,
                      flush=True)
            results[s] = run_stage(s, cfg, root, force=s in forced, progress=progress)
    if progress:
        print(f"== pipeline finished in {time.time() - t0:.0f} s; report: {root / 'report' / 'report.md'}",
              file=sys.stderr, flush=True)
    return results


# --------------------------------------------------------------------------- CLI


def _parser(prog: str, stage: str | None) -> argparse.ArgumentParser:
    what = "the whole pipeline" if stage is None else f"stage {stage!r} of the pipeline"
    p = argparse.ArgumentParser(prog=prog, description=f"Run {what}. Layout of --out: docs/pipeline.md.")
    p.add_argument("task", nargs="?" if stage else None, choices=TASKS,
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
    else:
        p.add_argument("--force", action="store_true", help="rerun even if up to date")
    p.add_argument("--no-progress", action="store_true", help="no progress bars / stage messages")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    return p


def resolve_config(task: str | None, preset: str | None, overrides: Sequence[str], out: str | None):
    """``(cfg, out_dir, overrides)`` from CLI arguments; a stage run without ``task`` reuses
    ``OUT/config.json``."""
    if task is None:
        if out is None:
            raise ConfigError("task", "give TASK, or --out of an existing run to reuse its config")
        saved = Path(out) / CONFIG_FILE
        if Path(out).exists() and not Path(out).is_dir():
            raise ConfigError("--out", f"{out} is a file, not a run folder")
        if not saved.exists():
            raise ConfigError("task", f"no TASK given and {saved} does not exist")
        try:
            d = read_json(saved)
        except json.JSONDecodeError as e:
            raise ConfigError("--out", f"{saved}: not valid JSON ({e})") from None
        task, preset = d["task"], preset or d["preset"]
        base_overrides = list(d.get("overrides", []))
        overrides = base_overrides + list(overrides) if preset == d["preset"] else list(overrides)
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
        with cli_errors(prog, debug=args.debug):
            cfg, out, overrides = resolve_config(args.task, args.preset, args.overrides, args.out)
            if args.print_config:
                print(json.dumps(to_dict(cfg), indent=2))
                return 0
            progress = not args.no_progress
            with run_folder_lock(out, command=" ".join([prog, *argv])):  # before anything is written
                if stage is None:
                    stages = None if args.stages is None else [s.strip() for s in args.stages.split(",") if s.strip()]
                    force = True if "all" in args.force else list(args.force)
                    run_pipeline(cfg, out, stages=stages, force=force, progress=progress, overrides=overrides)
                else:
                    save_config(cfg, out / CONFIG_FILE, task=cfg.task, preset=cfg.preset, overrides=overrides)
                    run_stage(stage, cfg, out, force=args.force, progress=progress)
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
