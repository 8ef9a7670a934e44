"""What every stage function gets (:class:`StageContext`), the error a stage raises, and the task
modules the stages drive (``envs.stretch_reach``, ``envs.highway``)."""

from __future__ import annotations

import dataclasses
import importlib
import sys
from pathlib import Path

from mqvae_jax.experiment.config import TASKS, ConfigError, RunConfig


class StageError(RuntimeError):
    """A stage cannot run (a missing upstream stage, a bad artifact)."""


@dataclasses.dataclass
class StageContext:
    """What a stage function gets: the config, the run folder and its own folder.

    ``dir`` is where the stage writes: ``workdir`` when given (the pipeline passes the
    stage's temporary folder ``ROOT/.<stage>.partial``, swapped in for ``ROOT/<stage>`` once the
    outputs are valid), else ``ROOT/<stage>``. Other stages' outputs are read through
    :meth:`path`. ``progress`` turns on log lines and bars, ``bars`` can turn the bars off
    alone (in worker processes, whose bars would overwrite each other)."""

    cfg: RunConfig
    root: Path
    stage: str
    progress: bool = True
    workdir: Path | None = None
    bars: bool = True

    @property
    def dir(self) -> Path:
        return self.workdir if self.workdir is not None else self.root / self.stage

    def path(self, stage: str) -> Path:
        return self.root / stage

    def log(self, msg: str):
        if self.progress:
            print(f"[{self.stage}] {msg}", file=sys.stderr, flush=True)


def task_module(task: str):
    """``envs.stretch_reach`` or ``envs.highway`` (imported lazily: mujoco / highway-env)."""
    name = {"stretch-reach": "envs.stretch_reach", "highway": "envs.highway"}.get(task)
    if name is None:
        raise ConfigError("task", f"unknown task {task!r}; expected one of {list(TASKS)}")
    return importlib.import_module(name)


def progress_items(items, progress: bool, desc: str):
    """``items`` as a list, behind a transient tqdm bar when ``progress``."""
    items = list(items)
    if not progress:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, desc=desc, unit="item", leave=False)
