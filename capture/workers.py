"""Worker processes of trial detection (:func:`capture.detect_trial.detect_trial`).

One process pool per worker count is kept for the rest of the process, so that workers stay
warm between trials. Workers start clean (no inherited OpenCV threads) but fast: from a fork
server that has imported :mod:`capture.detect_trial` (POSIX), else by spawning. Each worker
runs OpenCV with one thread and loads the compiled edge-fit kernel when it starts. A pool
whose workers died, or whose run was interrupted (KeyboardInterrupt, SystemExit), is dropped,
and the next run starts a fresh one; the pools left are shut down at exit.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

import cv2
import numpy as np

__all__ = ["WORKER_START_HINT", "WorkersStopped", "run_pooled", "starting_worker"]

WORKER_START_HINT = (
    "Worker processes re-import the main script: in a script, call detect_trial under "
    "`if __name__ == \"__main__\":`, or pass n_workers=1.")


class WorkersStopped(Exception):
    """Worker processes stopped unexpectedly during a run (their pool has been dropped)."""


def starting_worker() -> bool:
    """Whether this process is a worker that is still starting (re-importing the main script)."""
    return bool(getattr(mp.current_process(), "_inheriting", False))


def run_pooled(n_workers: int, function: Callable, tasks: Iterable, on_result: Callable) -> None:
    """Run ``function(task)`` for every task in the pool of `n_workers` processes, calling
    ``on_result(result)`` in this process as each task finishes (in the order they finish).

    Raises
    ------
    WorkersStopped
        A worker process stopped unexpectedly while the tasks ran; the pool is dropped.
    BrokenProcessPool
        The pool was already broken when the tasks were submitted.
    BaseException
        Whatever a task or `on_result` raised; the tasks not yet started are cancelled, and on
        an interruption (an exception that is not an ``Exception``) the pool is dropped.
    """
    pool = _pool(n_workers)
    futures = [pool.submit(function, task) for task in tasks]
    try:
        for fut in as_completed(futures):
            on_result(fut.result())
    except BrokenProcessPool:
        _drop_pool(n_workers)
        raise WorkersStopped from None
    except BaseException:
        for fut in futures:
            fut.cancel()
        if not isinstance(sys.exc_info()[1], Exception):   # interrupted: start afresh
            _drop_pool(n_workers)
        raise


def _mp_context():
    """Worker processes that start clean (no inherited OpenCV threads) but fast: a fork server
    that has imported capture.detect_trial (POSIX), else spawn."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["capture.detect_trial"])
        return ctx
    return mp.get_context("spawn")


def _worker_init():
    cv2.setNumThreads(1)
    # load the compiled edge-fit kernel now rather than inside the first chunk
    from capture.edges import refine_tag_corners

    img = np.zeros((40, 40), np.uint8)
    img[10:30, 10:30] = 255
    refine_tag_corners(img, np.array([[[10.0, 10], [30, 10], [30, 30], [10, 30]]]), 4)


_POOLS: dict[int, ProcessPoolExecutor] = {}


def _pool(n_workers: int) -> ProcessPoolExecutor:
    """A worker pool kept for the rest of the process (workers stay warm between trials)."""
    pool = _POOLS.get(n_workers)
    if pool is None:
        from capture.kernels import prepare_kernels

        prepare_kernels(["edges"])  # compiled once here, if need be, not in every worker at once
        pool = _POOLS[n_workers] = ProcessPoolExecutor(n_workers, mp_context=_mp_context(),
                                                       initializer=_worker_init)
    return pool


def _drop_pool(n_workers: int) -> None:
    pool = _POOLS.pop(n_workers, None)
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


@atexit.register
def _close_pools() -> None:
    for n in list(_POOLS):
        _drop_pool(n)
