"""How many threads LungFEReg's own thread pools use (scikit-fem's assembly kernels, the output
writers). BLAS and MKL threads are threadpoolctl's business (``pipeline`` and ``batch``).

The budget is the number of cores this process may run on (its CPU affinity, which cluster
schedulers such as SLURM set, not the machine's core count), or the environment variable
``LUNGFEREG_THREADS`` (a positive integer) when it is set, e.g. for jobs that share a node; each
pool takes at most its own cap of it. Parallel ``lungfereg batch`` workers set the variable to
their share of the cores.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

from .io import InputError

THREADS_VARIABLE = "LUNGFEREG_THREADS"


def available_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # macOS and Windows have no sched_getaffinity
        return max(1, os.cpu_count() or 1)


def thread_budget(cap: int) -> int:
    """Threads for one of LungFEReg's pools: min(cap, ``LUNGFEREG_THREADS``) when the variable is
    set, else min(cap, available cores). Raises InputError when the variable is not a positive
    integer."""
    text = os.environ.get(THREADS_VARIABLE, "").strip()
    if not text:
        return max(1, min(cap, available_cores()))
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise InputError(f"{THREADS_VARIABLE}={text!r} is not a positive integer; set it to the number of "
                         f"threads to use (e.g. {THREADS_VARIABLE}=2) or unset it")
    return max(1, min(cap, value))


def worker_share(workers: int) -> int:
    """Cores for each of ``workers`` parallel worker processes: the available cores divided
    among them, at least 1."""
    return max(1, available_cores() // max(1, workers))


@contextlib.contextmanager
def budget(threads: int) -> Iterator[None]:
    """Within the block, every pool of LungFEReg uses at most ``threads`` threads (it sets
    ``LUNGFEREG_THREADS`` and restores the previous value afterwards). The variable is
    process-wide: use one budget at a time, e.g. one per worker process, not overlapping ones
    from several threads."""
    previous = os.environ.get(THREADS_VARIABLE)
    os.environ[THREADS_VARIABLE] = str(int(threads))
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(THREADS_VARIABLE, None)
        else:
            os.environ[THREADS_VARIABLE] = previous
