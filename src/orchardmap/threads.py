"""How many threads the numeric libraries under a build may start.

A build's BLAS calls are small (a 3x4 transform times a frame's points, RANSAC planes times a
frame): OpenBLAS splits them over every core and its threads spin between calls, so one build
kept both cores of a 2-core machine busy for a third of the work done single-threaded
(40 s of the paper drive: 30.2 s CPU against 11.5 s with ``OPENBLAS_NUM_THREADS=1``, the same
map bit for bit). A chunk is therefore built with one thread per library
(:func:`single_threaded`), and a build scales by running chunks in processes, one per core
(:func:`limit_process`, the worker processes' initializer).

Libraries: the BLAS/OpenMP pools (through ``threadpoolctl`` when installed, else only the
environment for child processes), Arrow's CPU and I/O pools, and numba's (none of the build's
kernels is parallel; the variable keeps it so if one becomes so).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["THREAD_ENV", "limit_process", "single_threaded"]

#: environment variables the numeric libraries read when they load
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")


def _blas_limits(n: int):
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # the environment (for child processes) is all there is
        return contextlib.nullcontext()
    return threadpool_limits(limits=n)


@contextlib.contextmanager
def single_threaded(n: int = 1) -> Iterator[None]:
    """Run the block with ``n`` threads per library (BLAS/OpenMP, Arrow), restored after."""
    import pyarrow as pa

    cpu, io = pa.cpu_count(), pa.io_thread_count()
    pa.set_cpu_count(n)
    pa.set_io_thread_count(n)
    try:
        with _blas_limits(n):
            yield
    finally:
        pa.set_cpu_count(cpu)
        pa.set_io_thread_count(io)


def limit_process(n: int = 1) -> None:
    """For good, in this process: ``n`` threads per library, and the same for the
    processes it starts (a worker process's initializer)."""
    for name in THREAD_ENV:
        os.environ[name] = str(n)
    import pyarrow as pa

    pa.set_cpu_count(n)
    pa.set_io_thread_count(n)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=n)
