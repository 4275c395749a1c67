"""Run numpy work on row bands or pixel chunks in a few threads.

numpy releases the GIL inside its large array loops, so splitting an image into bands and
handing them to a small thread pool uses every core without copying data between processes.
``GLOSSSCAN_THREADS`` sets the number of threads (default: the cores this process may use).
While the bands run, BLAS is held to one thread of its own (threadpoolctl): otherwise its threads
and the band threads oversubscribe the cores (measured 3× slower on two cores). For the same
reason a ``map_chunks`` called inside a band shares out only that band's threads (on two cores:
it runs its parts in the band's own thread).
"""
import os
import threading
from concurrent.futures import ThreadPoolExecutor

from threadpoolctl import threadpool_limits

from .errors import GlossScanError


def thread_count():
    """Threads to use: ``GLOSSSCAN_THREADS`` if set, else the cores available to this process."""
    env = os.environ.get("GLOSSSCAN_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise GlossScanError(f"GLOSSSCAN_THREADS={env!r} is not a whole number of threads; "
                                 "set it to 1, 2, … or unset it to use every core") from None
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


_local = threading.local()


def available_threads():
    """Threads that work started here may use: :func:`thread_count`, or inside a worker of
    :func:`map_chunks` that worker's share of them."""
    return getattr(_local, "threads", None) or thread_count()


def chunks(total, size):
    """Slices that cover range(total) in steps of ``size``."""
    size = max(1, int(size))
    return [slice(start, min(start + size, total)) for start in range(0, total, size)]


def map_chunks(function, total, size):
    """[function(s) for s in chunks(total, size)], computed in parallel, in order."""
    parts = chunks(total, size)
    available = available_threads()
    workers = min(available, len(parts))
    if workers <= 1:
        return [function(s) for s in parts]
    share = max(1, available // workers)

    def work(part):
        _local.threads = share
        try:
            return function(part)
        finally:
            _local.threads = None

    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(workers) as pool:
        return list(pool.map(work, parts))
