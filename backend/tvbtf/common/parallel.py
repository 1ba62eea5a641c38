"""Process pools for the per-image stages.

Workers start from a fork server, not a plain fork: LibRaw (rawpy) and OpenCV keep OpenMP
thread pools that a forked child can deadlock on. Tasks return small results; images go to
disk, so memory stays bounded by the number of workers.

Every task computes with one BLAS / OpenMP thread, wherever it runs (inline, a local worker
process, a dask worker): OpenBLAS rounds some products differently with another thread count
(a camera's pose moved in its 16th digit), and the same footage must give the same bytes on
every machine and cluster. The parallelism is the processes'.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator


def worker_count(requested: int = 0) -> int:
    return requested if requested and requested > 0 else (os.cpu_count() or 1)


_INITIALISED: dict = {}

# glibc's mallopt parameters (malloc.h) and the largest mmap threshold it takes on 64-bit
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_MAX = 32 << 20


def tune_malloc_for_arrays() -> None:
    """Once per process, where MALLOC_TRIM_THRESHOLD_ is set, as dask's nanny sets it for every
    worker (distributed.nanny.pre-spawn-environ, to hand freed memory back to the system).
    Setting it also fixes glibc's mmap threshold at 128 KiB, so every array over that is mapped
    anew and its pages faulted in and zeroed at each allocation: a block of the fit ran 3.8x
    slower on such a worker than in a plain process (28.6 s against 7.4 s). Arrays up to 32 MiB
    come from the heap again; free memory over 64 MiB at its top still goes back."""
    if _INITIALISED.get("malloc") or "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    _INITIALISED["malloc"] = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: the variable means nothing there
        return
    libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)
    libc.mallopt(_M_TRIM_THRESHOLD, 2 * _MMAP_THRESHOLD_MAX)


def one_thread():
    """A context in which BLAS and OpenMP pools run one thread (see the module's docstring)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1)


def _with_init(task, fn, initializer, initargs):
    """Run on a dask worker: initialise this worker process once per (initializer, args)."""
    tune_malloc_for_arrays()
    key = (getattr(initializer, "__qualname__", None), repr(initargs))
    with one_thread():
        if initializer is not None and _INITIALISED.get("key") != key:
            initializer(*initargs)
            _INITIALISED["key"] = key
        return fn(task)


def _watch_parent(pid: int) -> None:
    import time

    while True:
        time.sleep(0.5)
        try:
            os.kill(pid, 0)
            with open(f"/proc/{pid}/stat", "rb") as f:  # a dead parent not yet reaped is a zombie
                dead = f.read().rsplit(b")", 1)[1].split()[0] == b"Z"
        except (ProcessLookupError, PermissionError):  # gone, or the pid now belongs to another user
            dead = True
        except OSError:  # no /proc: kill(pid, 0) alone decides
            dead = False
        if dead:
            os._exit(3)


def _worker_start(parent: int, initializer, initargs) -> None:
    """A pool worker stops when the process that started it dies: a killed run's workers
    would otherwise wait on their task queue forever (the queue never reports EOF) or go on
    writing beside the rerun."""
    import threading

    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="watch-parent").start()
    _INITIALISED["limits"] = one_thread()  # for the pool's life
    if initializer is not None:
        initializer(*initargs)


def dask_client(scheduler):
    """A dask.distributed Client for an address ('tcp://host:8786'), or the client given."""
    if scheduler is None or not isinstance(scheduler, str):
        return scheduler
    from distributed import Client

    from ..format.errors import TvbtfError

    try:
        return Client(scheduler)
    except (OSError, ValueError) as e:  # unreachable (timed out) or not an address
        raise TvbtfError("--scheduler", f"cannot reach the dask scheduler at {scheduler!r}: {e}") from None


@contextlib.contextmanager
def cluster_client(scheduler):
    """The Client to hand to every stage of one run: the one given, or one opened on the address
    (and closed after the run), or None for local processes."""
    client = dask_client(scheduler)
    try:
        yield client
    finally:
        if client is not None and isinstance(scheduler, str):
            client.close()


def run_tasks(fn: Callable, tasks: Iterable, workers: int, initializer: Callable | None = None,
              initargs: tuple = (), scheduler=None) -> Iterator:
    """Yield fn(task) for every task (in order): on a dask.distributed cluster when `scheduler`
    is given (its address or a Client), else in `workers` local processes, or inline for one."""
    tasks = list(tasks)
    if scheduler is not None:
        with cluster_client(scheduler) as client:
            futures = client.map(_with_init, tasks, fn=fn, initializer=initializer, initargs=initargs, pure=False)
            for fut in futures:
                yield fut.result()
        return
    if workers <= 1 or len(tasks) <= 1:
        if initializer:
            with one_thread():
                initializer(*initargs)
        for t in tasks:
            with one_thread():
                result = fn(t)
            yield result  # the caller's own work between tasks keeps its threads
        return
    ctx = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_start,
                             initargs=(os.getpid(), initializer, initargs)) as pool:
        yield from pool.map(fn, tasks)
