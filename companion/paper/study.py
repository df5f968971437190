"""The set of runs `uam paper` makes, run on a process pool with live progress."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import queue
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from companion.paper.controller import CONTROLLER_METHODS, ControllerMethod
from companion.paper.metrics import run_metrics
from companion.paper.scenario import RunResult, Scenario, run
from companion.progress import Progress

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


def run_tasks(tasks: Sequence[Task], jobs: int, show_progress: bool = False) -> list[TaskResult]:
    """Run every task (in parallel when jobs > 1) and return results in task order; `show_progress` draws which
    runs are going, how many are done and the time left on the terminal."""
    total = sum(t.cost for t in tasks) or 1.0
    fractions = [0.0] * len(tasks)

    with Progress("uam paper", show_progress) as bar:

        def report(i: int, fraction: float) -> None:
            fractions[i] = fraction
            done = sum(f >= 1.0 for f in fractions)
            running = [t.key for f, t in zip(fractions, tasks, strict=True) if 0.0 < f < 1.0]
            note = f"{done}/{len(tasks)} runs done" + (f", running {' + '.join(running)}" if running else "")
            bar.update(sum(f * t.cost for f, t in zip(fractions, tasks, strict=True)) / total, note)

        if jobs <= 1 or len(tasks) == 1:
            results = []
            for i, task in enumerate(tasks):
                res = run(task.scenario, task.method, lambda fraction, i=i: report(i, fraction))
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
                    report(*q.get(timeout=0.2))
                except queue.Empty:
                    bar.update()  # the clock and the estimate move on between reports
            return [futures[i].result() for i in range(len(tasks))]


def default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def comparison_tasks(scenario: Scenario, prefix: str, keep_series: bool) -> list[Task]:
    return [Task(f"{prefix}/{m}", scenario, m, keep_series) for m in CONTROLLER_METHODS]
