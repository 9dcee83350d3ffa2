"""Dask worker preload: a LocalCluster's worker process dies with the process that spawned it.

A LocalCluster (``processes=True``) spawns its workers from the sweep's own process (the
nannies live there). Dask's own watch (a thread in the worker that exits when a pipe from the
parent closes) did not end them: 2 s after ``kill -9`` of ``scripts/bench --only sweep`` its
worker processes were still running, and the multiprocessing resource tracker with them. Preloaded into every worker
(``local_cluster``: ``preload=[__name__]``, so also into a worker its nanny restarts), this
arms the kernel's death signal (ops/lifetime.py, PR_SET_PDEATHSIG): SIGKILL when the parent
exits, however it ends; a worker whose parent is already gone exits at once. The results are the
client's (sweep.csv, written as they come): a worker has nothing to save.
"""
from __future__ import annotations

import multiprocessing
import signal

from ..ops import lifetime


def dask_setup(worker=None) -> None:
    parent = multiprocessing.parent_process()
    if parent is not None and parent.pid is not None:
        lifetime.arm(parent.pid, signal.SIGKILL)
