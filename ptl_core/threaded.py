"""Work on a few threads, results in order: for loops whose work is in NumPy, OpenCV and image codecs, which
release the GIL (stitching sessions, reading panoramas), where processes would copy the arrays."""

from __future__ import annotations

import itertools
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor


def cpu_threads(most: int = 4) -> int:
    """The CPU cores this process may run on, at most ``most``."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(most, n))


def in_order(fn: Callable, items: Iterable, threads: int) -> Iterator:
    """``map(fn, items)`` on ``threads`` threads, results in the order of ``items``, at most ``2 * threads``
    of them computed ahead of the consumer (so a slow consumer does not make them pile up)."""
    if threads <= 1:
        yield from map(fn, items)
        return
    it = iter(items)
    ex = ThreadPoolExecutor(threads, thread_name_prefix="ptl")
    try:
        pending = deque(ex.submit(fn, x) for x in itertools.islice(it, 2 * threads))
        while pending:
            out = pending.popleft().result()
            for x in itertools.islice(it, 1):
                pending.append(ex.submit(fn, x))
            yield out
    finally:
        ex.shutdown(wait=True, cancel_futures=True)  # stopped early (an error, Ctrl-C): drop what has not started
