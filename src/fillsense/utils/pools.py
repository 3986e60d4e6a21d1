"""The worker processes of the apps' parallel parts (ingestion's shards, the simulator's
recordings), started one way."""

from __future__ import annotations

import multiprocessing
import sys
import warnings
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

# What a pool's futures raise once one of its workers has died (killed for memory, a crash
# in native code), with either pool: loky's TerminatedWorkerError is one
WorkerDied = BrokenProcessPool


def forks() -> bool:
    """Whether workers are forked from this process: only on Linux (macOS's system libraries
    are not fork-safe, and Windows has no fork)."""
    return sys.platform.startswith("linux")


def process_pool(workers: int) -> Executor:
    """A pool of ``workers`` processes, started before this returns.

    On Linux they are forked from this process: they start at once, with everything
    imported. Spawned ones took 0.3-0.5 s each to start and import numpy, OpenCV and mcap,
    which cost two processes a tenth of their gain over one on a demo-size ingestion.
    OpenCV's thread pool is stopped here first: a child forked beside a running one hangs in
    its first OpenCV call, waiting on threads that were not forked. That sets this process
    to one OpenCV thread, as each worker would be anyway. The workers are forked here, from
    this thread, before the caller does anything else; threads that numpy's BLAS or torch
    hold are not used by the workers' numpy, OpenCV and file work.

    Elsewhere, loky's pool: unlike multiprocessing's spawning pool, it starts inside a sweep
    job's loky worker too."""
    if not forks():
        from joblib.externals import loky

        return loky.ProcessPoolExecutor(workers)
    import cv2

    cv2.setNumThreads(1)
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"))
    with warnings.catch_warnings():
        # Python >= 3.12 warns of any fork from a process with threads (numpy's BLAS has
        # some); the docstring says why this one is safe
        warnings.filterwarnings("ignore", r".*multi-threaded, use of fork", DeprecationWarning)
        pool.submit(int).result()  # the stdlib pool forks all its workers at the first task
    return pool
