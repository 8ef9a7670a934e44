"""Stand-ins for the evaluate stage's tests: a highway-like task whose evaluation calls given
functions instead of simulating (the stage's bookkeeping is what these tests check)."""

from __future__ import annotations

from envs.highway.task import HighwayTask, normalize
from envs.task import Evaluation


class FakeEvaluation(Evaluation):
    """``run`` / ``run_parallel`` call ``fake.evaluate(policy, episodes, seed, max_steps, progress,
    first)`` / ``fake.evaluate_parallel(policy, episodes, counts, seed, max_steps, workers, progress,
    first)`` (the highway module's signatures) and normalise their records as highway does."""

    def __init__(self, fake, episodes):
        self.fake, self.cfg = fake, episodes

    @property
    def count(self) -> int:
        return self.cfg.episodes

    def run(self, policy, seed, first=0, count=None, progress=True):
        n = self.count - first if count is None else count
        return [normalize(r) for r in self.fake.evaluate(policy, n, seed, self.cfg.max_steps, progress, first=first)]

    def run_parallel(self, policy, counts, seed, first=0, count=None, progress=True, workers=0):
        n = self.count - first if count is None else count
        return [normalize(r) for r in self.fake.evaluate_parallel(policy, n, counts, seed, self.cfg.max_steps, workers,
                                                                   progress, first)]

    def episode_key(self, record):
        return (int(record["seed"]),)


def fake_task(fake):
    """A :class:`HighwayTask` whose evaluation is :class:`FakeEvaluation` of ``fake``."""

    class Task(HighwayTask):
        def evaluation(self, episodes, collect):
            return FakeEvaluation(fake, episodes)

    return Task()


def use_task(monkeypatch, task) -> None:
    """Every :class:`StageContext` of the test asks ``task``."""
    from mqvae_jax.experiment.context import StageContext

    monkeypatch.setattr(StageContext, "task", property(lambda self: task))
