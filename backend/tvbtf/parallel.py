"""Process pools for the per-image stages.

Workers start from a fork server, not a plain fork: LibRaw (rawpy) and OpenCV keep OpenMP
thread pools that a forked child can deadlock on. Tasks return small results; images go to
disk, so memory stays bounded by the number of workers.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator


def worker_count(requested: int = 0) -> int:
    return requested if requested and requested > 0 else (os.cpu_count() or 1)


def run_tasks(fn: Callable, tasks: Iterable, workers: int, initializer: Callable | None = None,
              initargs: tuple = ()) -> Iterator:
    """Yield fn(task) for every task (in order), in `workers` processes, or inline for one worker."""
    tasks = list(tasks)
    if workers <= 1 or len(tasks) <= 1:
        if initializer:
            initializer(*initargs)
        for t in tasks:
            yield fn(t)
        return
    ctx = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=initializer, initargs=initargs) as pool:
        yield from pool.map(fn, tasks)
