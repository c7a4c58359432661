"""Run the kernels of big meshes on every core: numpy releases the GIL inside its loops.

Work on triangles (or edges) is cut into a fixed number of equal *parts* that depends
only on the number of items, never on the machine: each part is summed into its own
per-vertex arrays and the parts are added in order (or, for the gathers of :mod:`.gather`,
each part writes only its own vertices), so a mesh gives bit-identical results on 2 cores
and on 32 (and with :data:`THREADS` = 1). Small meshes are one part and run without
threads (there, thread overhead would cost more than it brings).

Measured on the 2-core benchmark machine, 6M items: ``np.bincount`` 43.5 → 29.6 ms,
``np.take`` 36 → 23 ms, ``np.divide`` 16.7 → 9.6 ms with two threads.
"""

from __future__ import annotations

import atexit
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["THREADS", "part_slices", "map_parts", "sum_parts", "run_concurrently", "stop_workers"]

#: Items (triangles, directed edges) per part at least; fewer items make one part.
MIN_PART_ITEMS = 200_000
#: Most parts any work is cut into (and most threads used). More parts would use more cores,
#: but each part adds one per-vertex array to sum: at 4 parts and 1M vertices that is ~10 ms.
MAX_PARTS = 4
#: Worker threads (the cores this process may use, at most :data:`MAX_PARTS`).
THREADS = max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1),
                     MAX_PARTS))

_pool = None
_pool_lock = threading.Lock()


def part_slices(count):
    """Equal consecutive slices covering ``range(count)``; how many depends on ``count`` only."""
    parts = max(1, min(MAX_PARTS, count // MIN_PART_ITEMS))
    bounds = [count * p // parts for p in range(parts + 1)]
    return [slice(bounds[p], bounds[p + 1]) for p in range(parts)]


def _executor():
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=THREADS, thread_name_prefix="lapis")
        return _pool


@atexit.register
def _shutdown_at_exit():
    pool = _pool
    if pool is not None:
        pool.shutdown(wait=False)


def stop_workers():
    """Shut the worker threads down (Lapis disabled); the next parallel call starts them again."""
    global _pool
    with _pool_lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=True)


def _in_worker():
    return threading.current_thread().name.startswith("lapis")


def map_parts(function, parts):
    """``[function(p) for p in parts]``, the parts run concurrently when there are several.

    Called from one of the pool's own threads (work started by :func:`run_concurrently`),
    the parts run in that thread: waiting for the pool from inside it could deadlock.
    """
    parts = list(parts)
    if len(parts) == 1 or THREADS == 1 or _in_worker():
        return [function(p) for p in parts]
    return list(_executor().map(_with_callers_errstate(function), parts))


def _with_callers_errstate(function):
    """``function`` run under the calling thread's ``np.errstate``: numpy keeps it per thread (a
    context variable), and the pool's threads do not inherit it, so overflow that the caller
    silences (a diverging smoothing, refused afterwards) would print warnings from the parts."""
    settings = np.geterr()

    def run(*args):
        with np.errstate(**settings):
            return function(*args)

    return run


def run_concurrently(functions):
    """Call independent no-argument ``functions`` on all cores; their results, in order.

    For one-off preparations (connectivity tables of a new mesh) whose numpy work releases
    the GIL. The first exception raised is re-raised here.
    """
    functions = list(functions)
    if len(functions) <= 1 or THREADS == 1 or _in_worker():
        return [f() for f in functions]
    futures = [_executor().submit(_with_callers_errstate(f)) for f in functions]
    return [future.result() for future in futures]


def sum_parts(arrays):
    """Sum of the per-part arrays, added in part order (into the first one)."""
    total = arrays[0]
    for a in arrays[1:]:
        total += a
    return total
