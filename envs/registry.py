"""The tasks the pipeline knows, by name: one line per task, ``"name": "module:Class"``.

A task's module is imported on first use (the simulators pull in MuJoCo or highway-env), and one
instance of it is kept. :func:`register` adds a task from outside the package (a test's toy task,
a user's own).
"""

from __future__ import annotations

import importlib
from typing import Callable

from envs.task import Task

TASKS: dict[str, str | Callable[[], Task]] = {
    "stretch-reach": "envs.stretch_reach.task:StretchReachTask",
    "highway": "envs.highway.task:HighwayTask",
    "shapes": "envs.shapes.task:ShapesTask",
}
_INSTANCES: dict[str, Task] = {}


class UnknownTaskError(KeyError):
    """A task name the registry does not know; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError quotes its argument; the message reads better plain
        return str(self.args[0])


def register(name: str, task: str | Callable[[], Task]) -> None:
    """Make ``name`` a task: ``"module:Class"`` (imported on first use) or a callable returning it."""
    TASKS[name] = task
    _INSTANCES.pop(name, None)


def unregister(name: str) -> None:
    TASKS.pop(name, None)
    _INSTANCES.pop(name, None)


def task_names() -> tuple[str, ...]:
    return tuple(TASKS)


def get_task(name: str) -> Task:
    """The task called ``name`` (one instance per process)."""
    if name not in TASKS:
        raise UnknownTaskError(f"unknown task {name!r}; expected one of {list(TASKS)}")
    if name not in _INSTANCES:
        spec = TASKS[name]
        if isinstance(spec, str):
            module, cls = spec.split(":")
            spec = getattr(importlib.import_module(module), cls)
        _INSTANCES[name] = spec()
    return _INSTANCES[name]
