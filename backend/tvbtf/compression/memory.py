"""Memory budgets of the out-of-core stages (assemble, compress).

A budget is given in one of two scopes:
- "process" (what `--memory-budget` means on the command line): the whole process's peak
  resident memory, interpreter and libraries included. The stage measures what the process
  holds when it starts, subtracts that and what it must keep (results, read-ahead), and sizes
  its data buffers from the rest; a budget too small for even one buffer is refused.
- "buffers" (the library default): memory for the stage's data buffers alone, for callers
  that share a process whose size is not theirs to budget (tests, notebooks, benchmarks).
"""

from __future__ import annotations

import os
import resource

from ..format.errors import TvbtfError

SCOPES = ("process", "buffers")
# kept free under a process budget for what no stage counts exactly: allocator slack,
# thread stacks, library caches
SLACK = 0.06


def resident_bytes() -> int:
    """This process's resident memory now (Linux /proc; elsewhere the peak so far)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def peak_resident_bytes() -> int:
    """This process's peak resident memory: the kernel's high-water mark of its memory map
    (VmHWM, reset by exec, unlike ru_maxrss, which a child inherits from its forking parent)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter number


def return_freed_blocks() -> None:
    """Ask glibc to serve every allocation over 1 MiB by mmap and give it back when freed.

    By default glibc raises its mmap threshold after the first large free, so later blocks
    come from per-thread heaps that it never returns: a compression that frees and re-reads
    one row block per pass then grew by ~60 % over its budget (measured, bench/full_dome.py).
    Setting the threshold explicitly turns that adjustment off. A no-op off glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(_M_MMAP_THRESHOLD, 1 << 20)
    except (OSError, AttributeError):
        pass


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def buffer_bytes(budget: int, scope: str, held: int, least: int, what: str) -> int:
    """Bytes the stage may use for its data buffers under `budget`.

    held: what the stage keeps besides its buffers; least: the smallest buffer it can work
    with. In the process scope both come out of the budget after what the process holds now."""
    if scope not in SCOPES:
        raise ValueError(f"unknown budget scope {scope!r}")
    if scope == "buffers":
        return max(int(budget), least)
    return_freed_blocks()
    resident = resident_bytes()
    free = int(budget * (1 - SLACK)) - resident - held
    if free < least:
        need = (resident + held + least) / (1 - SLACK)
        raise TvbtfError("--memory-budget", f"{human(budget)} is too small for {what}: the process already holds "
                         f"{human(resident)} and needs {human(held + least)} more; give at least {human(need)}")
    return free
