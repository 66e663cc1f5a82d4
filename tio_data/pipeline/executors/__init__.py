"""Executors only orchestrate: they call a per-task function ``fn(ctx, index)`` for every
index, in this process, in a pool of processes (:mod:`.local`) or on a Ray cluster
(:mod:`.ray`, imported only when asked for). Tasks write their own outputs and the driver
reads them back in index order, so the result never depends on the executor, the number
of workers or the order tasks finish in.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from tio_data.io.progress import progress_bar
from tio_data.pipeline.executors.local import local_session, release_memory, run_local
from tio_data.pipeline.executors.spec import Advance, ExecutorSpec, TaskFn

__all__ = ["Advance", "ExecutorSpec", "TaskFn", "executor_session", "release_memory", "run_tasks"]


@contextmanager
def executor_session(executor: ExecutorSpec) -> Iterator[None]:
    """Hold what an executor needs across several :func:`run_tasks` calls (the stages of
    one build), started once and stopped at the end: the local pool's worker processes,
    or for Ray the connection (and the local cluster started for it). Without a session
    each :func:`run_tasks` call starts its own (seconds per stage)."""
    if executor.kind == "ray":
        from tio_data.pipeline.executors import ray as ray_executor

        with ray_executor.ray_session(executor):
            yield
        return
    with local_session(executor):
        yield


def run_tasks(
    fn: TaskFn,
    ctx: Any,
    n_tasks: int,
    *,
    executor: ExecutorSpec,
    desc: str,
    unit: str,
    progress: bool = True,
) -> int:
    """Run ``fn(ctx, i)`` for ``i in range(n_tasks)``; returns the sum of what they return
    (records or samples), shown with its rate on the progress bar. A task's exception is
    raised here as the task raised it (type, message, errno and filename), whatever the
    executor, after the tasks still running have stopped. The progress is a bar on a
    terminal, a line every few seconds and at the end in a log (:mod:`tio_data.io.progress`)."""
    total = 0
    start = time.monotonic()
    bar = progress_bar(total=n_tasks, desc=desc, unit="task", enabled=progress)

    def advance(done: int) -> None:
        nonlocal total
        total += done
        rate = total / max(time.monotonic() - start, 1e-9)
        bar.set_postfix_str(f"{total} {unit}, {rate:.0f} {unit}/s")
        bar.update(1)

    try:
        if executor.kind == "ray":
            from tio_data.pipeline.executors import ray as ray_executor

            ray_executor.run_on_ray(fn, ctx, n_tasks, executor, advance, desc=desc)
        else:
            run_local(fn, ctx, n_tasks, executor, advance)
    finally:
        bar.close()
    return total
