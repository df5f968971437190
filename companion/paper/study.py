"""The set of runs `uam paper` makes, run on a process pool with live progress."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import queue
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from companion.control.controller import CONTROLLER_METHODS, ControllerMethod
from companion.paper.metrics import run_metrics
from companion.paper.scenario import RunResult, Scenario, run
from companion.progress import ProgressBar

SWEEP_PERIODS_S = (1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 1e-2)


@dataclasses.dataclass(frozen=True, slots=True)
class Task:
    key: str
    scenario: Scenario
    method: ControllerMethod
    keep_series: bool

    @property
    def cost(self) -> float:
        """Relative run time: control steps plus plant steps."""
        steps = self.scenario.duration_s / self.scenario.dt_s
        return steps * (1.0 + max(1.0, self.scenario.dt_s / 1e-4) * 0.5)


@dataclasses.dataclass(frozen=True)
class TaskResult:
    task: Task
    metrics: dict[str, Any]
    result: RunResult | None


_progress_queue: Any = None


def _init_worker(q: Any) -> None:
    global _progress_queue
    _progress_queue = q


def _execute(index: int, task: Task) -> TaskResult:
    q = _progress_queue
    last = [0.0]

    def report(fraction: float) -> None:
        if q is not None and (fraction - last[0] >= 0.01 or fraction >= 1.0):
            last[0] = fraction
            q.put((index, fraction))

    res = run(task.scenario, task.method, report)
    return TaskResult(task, run_metrics(res), res if task.keep_series else None)


def run_tasks(tasks: Sequence[Task], jobs: int, label: str = "uam paper") -> list[TaskResult]:
    """Run every task (in parallel when jobs > 1) and return results in task order."""
    bar = ProgressBar(label)
    total = sum(t.cost for t in tasks) or 1.0
    fractions = [0.0] * len(tasks)

    def draw() -> None:
        bar.update(sum(f * t.cost for f, t in zip(fractions, tasks, strict=True)) / total)

    try:
        if jobs <= 1 or len(tasks) == 1:
            results = []
            for i, task in enumerate(tasks):

                def report(fraction: float, i: int = i) -> None:
                    fractions[i] = fraction
                    draw()

                res = run(task.scenario, task.method, report)
                results.append(TaskResult(task, run_metrics(res), res if task.keep_series else None))
            return results
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        q = ctx.Manager().Queue()
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(q,)) as pool:
            # longest first, so the pool stays busy
            order = sorted(range(len(tasks)), key=lambda i: -tasks[i].cost)
            futures = {i: pool.submit(_execute, i, tasks[i]) for i in order}
            while not all(f.done() for f in futures.values()):
                try:
                    i, fraction = q.get(timeout=0.2)
                    fractions[i] = fraction
                    draw()
                except queue.Empty:
                    pass
            return [futures[i].result() for i in range(len(tasks))]
    finally:
        bar.close()


def default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def comparison_tasks(scenario: Scenario, prefix: str, keep_series: bool) -> list[Task]:
    return [Task(f"{prefix}/{m}", scenario, m, keep_series) for m in CONTROLLER_METHODS]
