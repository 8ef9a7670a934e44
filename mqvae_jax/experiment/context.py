"""What every stage function gets (:class:`StageContext`): the config, the run folder, the stage's
own folder and the task (:class:`envs.task.Task`) the run is about."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from mqvae_jax.experiment.schema import RunConfig, task_of
from mqvae_jax.experiment.errors import StageError  # noqa: F401  (stages raise it; re-exported)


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

    @property
    def task(self):
        """The run's :class:`envs.task.Task`."""
        return task_of(self.cfg.task)

    def path(self, stage: str) -> Path:
        return self.root / stage

    def log(self, msg: str):
        if self.progress:
            print(f"[{self.stage}] {msg}", file=sys.stderr, flush=True)


def progress_items(items, progress: bool, desc: str):
    """``items`` as a list, behind a transient tqdm bar when ``progress``."""
    from tqdm.auto import tqdm  # a bar only when asked: worker processes import this module too

    items = list(items)
    if not progress:
        return items
    return tqdm(items, desc=desc, unit="item", leave=False)
