"""The render's own threads: a frame's full-resolution output drawn in horizontal bands.

OpenCV splits every resize, filter, LK call and warp into stripes over a pool of its own
(one thread per core) whose threads spin after each call. On the small images of the
estimation the stripes and the spin cost more CPU than they save wall time: at 1080p
(576-px processing images, 2 cores, SYNTHETIC clip, 2026-12-25) ``Stabilizer.estimate``
took 10.0 ms of CPU a frame on one OpenCV thread and 15.8 ms with OpenCV's pool, for 1.5 ms
less wall time. The one large operation of a frame is its full-resolution warp, whose
output rows are independent. :class:`BandPool` gives that warp the cores instead: the
output is cut into bands, each drawn by one OpenCV call on a thread of the pool or on the
caller (``cv2`` releases the GIL), with OpenCV itself on one thread. Each band's warp is
the whole warp shifted by its first row, and its pixels are the same as one call's (a
remap's bands read the rows of the same map; OpenCV's transparent-border warp, the KEEP
border, rounds a shifted matrix on another path: a grey level apart on about 0.03 % of
the values). Measured on 1080p frames of the synthetic orthophoto clip (2026-12-25,
blocks of 60 frames alternated, medians): a warpPerspective took 5.4-5.6 ms in one call
on OpenCV's pool of 2 and 6.0 ms in 2 bands (fastest blocks 4.6 and 4.7 ms; 9.0 ms in one
call on one thread); a rolling-shutter remap (``sensor.remap_coarse``) 5.7 ms in 2 bands
against 9.5-10.2 ms in one call on one thread. A strip no pool thread has started is
drawn by the caller, from the back of the queue (see :meth:`BandPool.run`).

The pool is per process, like OpenCV's: :data:`BAND_POOL`, sized by the process's runtime
(``service.runtime.threads``); size 0 or 1 draws every frame in one call on the caller.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.arrays import F64

MIN_BAND_ROWS = 64
"""No band is cut shorter than this (a smaller frame is drawn in fewer bands)."""


class BandPool:
    """Runs a frame's bands on ``threads - 1`` threads of its own and the caller."""

    def __init__(self, threads: int = 0) -> None:
        self._lock = threading.Lock()
        self._threads = 0
        self._pool: ThreadPoolExecutor | None = None
        self.configure(threads)

    @property
    def threads(self) -> int:
        """Threads a frame is drawn on (0: the caller alone, as 1)."""
        return self._threads

    def configure(self, threads: int) -> None:
        """Draw each frame on ``threads`` threads (0 or 1: one call on the caller). A pool
        replaced while another thread draws finishes that thread's bands first."""
        if threads < 0:
            raise ValueError("threads must be >= 0")
        with self._lock:
            old, self._pool = self._pool, None
            self._threads = threads
            if threads > 1:
                self._pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="stillpoint-band")
        if old is not None:
            old.shutdown(wait=True)

    def split(self, rows: int) -> list[tuple[int, int]]:
        """(y0, y1) bands covering ``rows`` output rows: one per thread, none shorter than
        :data:`MIN_BAND_ROWS` (one band when the pool is off)."""
        n = max(1, min(self._threads, rows // MIN_BAND_ROWS))
        edges = [round(rows * k / n) for k in range(n + 1)]
        return list(itertools.pairwise(edges))

    def run(self, jobs: Sequence[Callable[[], None]]) -> None:
        """Run ``jobs`` (independent, each drawing its own part of the output) and return when
        all are done; the first job runs on the caller. The first exception is raised after
        every job has ended (no job is left writing into a buffer the caller reuses)."""
        pool = self._pool
        if pool is None or len(jobs) < 2:
            for job in jobs:
                job()
            return
        queued: list[tuple[Future[None], Callable[[], None]]] = []
        here = [jobs[0]]
        for job in jobs[1:]:
            try:
                queued.append((pool.submit(job), job))
            except RuntimeError:  # the pool was replaced (configure) meanwhile
                here.append(job)
        errors = [_attempt(job) for job in here]
        # a job no pool thread has started yet (they take the queue from its front, and
        # may be drawing another feed's bands) is run here rather than waited for: from
        # the back of the queue, so the caller and the pool meet in the middle
        started = []
        for fut, job in reversed(queued):
            if fut.cancel():
                errors.append(_attempt(job))
            else:
                started.append(fut)
        errors += [fut.exception() for fut in started]
        first = next((exc for exc in errors if exc is not None), None)
        if first is not None:
            raise first

    def rows(self, rows: int, band: Callable[[int, int], None]) -> None:
        """``band(y0, y1)`` over :meth:`split` bands of ``rows`` rows, on the pool."""
        self.run([partial(band, y0, y1) for y0, y1 in self.split(rows)])


def _attempt(job: Callable[[], None]) -> BaseException | None:
    """Run ``job``; its exception, returned (the caller raises it once every job ended)."""
    try:
        job()
    except BaseException as exc:
        return exc
    return None


def scratch(slot: str, shape: tuple[int, ...], dtype: type[np.generic] = np.uint8) -> NDArray[Any]:
    """A C-contiguous buffer of ``shape`` owned by the calling thread, reused frame after
    frame (its contents are whatever the thread last left there): the transients of a
    strip of a full-resolution remap (the frame's BGRA copy, the strip's map and its BGRA
    output, several MB each at 1080p) are not allocated for every strip. A thread draws
    one strip at a time, so one buffer per slot and thread is enough; a larger buffer
    serves a smaller shape (feeds of several sizes on one thread)."""
    bufs: dict[tuple[str, str], NDArray[Any]] = _LOCAL.__dict__.setdefault("bufs", {})
    key = (slot, np.dtype(dtype).str)
    n = math.prod(shape)
    buf = bufs.get(key)
    if buf is None or buf.size < n:
        buf = np.empty(n, dtype)
        bufs[key] = buf
    return buf[:n].reshape(shape)


_LOCAL = threading.local()


def shifted(inv: F64, y0: int) -> F64:
    """An output -> input matrix for the band starting at output row ``y0``: ``inv`` applied
    to the band's own rows (``y = y' + y0``)."""
    shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, float(y0)], [0.0, 0.0, 1.0]])
    return np.asarray(inv @ shift, dtype=np.float64)


BAND_POOL = BandPool()
"""The process's band pool (off until the runtime sizes it)."""


__all__ = ["BAND_POOL", "MIN_BAND_ROWS", "BandPool", "scratch", "shifted"]
