"""The native thread pools of a real-time process: BLAS gets ``STILLPOINT_BLAS_THREADS``,
OpenCV's own pool ``STILLPOINT_OPENCV_THREADS``.

numpy, scipy and OpenCV each load their own OpenBLAS, and each starts one thread per core
that spins for a while after every call. The service's parallelism comes from its feeds
and their stages (threads, worker processes) and from OpenCV's own pool; its matrices are
small (the row bands' normal equations, the calibration's EKF), where a second BLAS thread
gains nothing and its spinning takes a core from the other feeds. Measured on 2 cores
(SYNTHETIC clips): the image's row-band fit of 791 tracks took 8.7 ms with the libraries'
default threads against 5.3 ms with one; in ``bench.gyro_engine_bench`` section 4 (1080p)
a bare ``cv2.warpPerspective`` interleaved with the gyro settings slowed from 176 to
79-108 frames/s; a 720p25 rolling-shutter feed held 20-24 instead of 9-17 frames/s
(docs/DEPLOY.md, "Measurements").

threadpoolctl limits the libraries loaded when it is called, so :func:`limit_blas` loads the
three first.

OpenCV splits each resize, filter, LK call and warp into stripes over a pool of its own,
one thread per core, whose threads spin after every call. On the estimation's small images
the stripes and the spin cost more CPU than they save time (``service.engine.bands``): at
1080p ``Stabilizer.estimate`` took 10.0 ms of CPU a frame on one thread against 15.8 ms
with the pool, and 6 unwatched 720p feeds on 2 worker processes got 20.2-21.0 frames/s
each on one thread against 15.9-18.2 with the pool (docs/DEPLOY.md, "Measurements",
SYNTHETIC, 2 cores). The one large operation of a frame, its full-resolution warp, does
gain from the cores.

``auto`` (the default) takes both: OpenCV on one thread, and the engine's band pool
(``service.engine.bands.BAND_POOL``) drawing each render in one band per core. A number
gives OpenCV's pool that many threads (0: OpenCV's default) and draws each render in one
OpenCV call, on that pool. Watched 720p25 feeds on 2 worker processes got more frames at a
lower p99 with ``auto`` than with 0 in every pair of runs measured (docs/DEPLOY.md,
"Renders in bands"). The size is set once, before any OpenCV work: OpenCV stops its pool's
threads for a smaller size without the pool's lock, while another thread's call may be
handing them its work.
"""

from __future__ import annotations

import logging
import threading
from typing import Annotated, Literal

from pydantic import Field

log = logging.getLogger(__name__)

DEFAULT_BLAS_THREADS = 1
"""``Settings.blas_threads``'s default."""

AUTO: Literal["auto"] = "auto"

OpenCvThreads = Literal["auto"] | Annotated[int, Field(ge=0, le=256)]
"""``Settings.opencv_threads``: ``auto``, 0 (OpenCV's default, one per core) or N."""

DEFAULT_OPENCV_THREADS: OpenCvThreads = AUTO
"""``Settings.opencv_threads``'s default."""


def limit_threads(blas: int, opencv: OpenCvThreads, runs_feeds: bool = True) -> None:
    """What a real-time process does first: :func:`limit_blas`, and in a process that
    runs feeds ``OPENCV_POOL.configure`` (``Settings.blas_threads``,
    ``Settings.opencv_threads``). A control plane whose feeds run in worker processes
    keeps OpenCV as it is (its own OpenCV work: the demo's publisher, snapshots)."""
    limit_blas(blas)
    if runs_feeds:
        OPENCV_POOL.configure(opencv)


def limit_blas(threads: int) -> int:
    """Limit every loaded BLAS library to ``threads`` threads (0: leave them as they are).
    Returns how many BLAS libraries it limited."""
    if threads <= 0:
        return 0
    import cv2  # noqa: F401  (each of these three loads its own OpenBLAS)
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info, threadpool_limits

    threadpool_limits(limits=threads, user_api="blas")
    libs = [i for i in threadpool_info() if i.get("user_api") == "blas"]
    log.debug(
        "BLAS limited to %d thread(s): %s",
        threads,
        ", ".join(f"{i['internal_api']} {i['num_threads']}" for i in libs),
    )
    return len(libs)


class OpenCvPool:
    """The process's OpenCV pool size and render bands: :meth:`configure` once, before any
    OpenCV work. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._full = 0  # OpenCV's own size, read before the first limit

    def configure(self, threads: OpenCvThreads) -> int:
        """``auto``: OpenCV on one thread, renders in one band per core; 0: OpenCV's default;
        N: N threads (renders in one call). Returns the threads OpenCV uses now."""
        import cv2

        from service.engine.bands import BAND_POOL

        with self._lock:
            if not self._full:
                self._full = int(cv2.getNumThreads())
            if threads == AUTO:
                cv2.setNumThreads(1)
                BAND_POOL.configure(self._full)
            else:
                if threads > 0:
                    cv2.setNumThreads(threads)
                BAND_POOL.configure(0)
            return int(cv2.getNumThreads())


OPENCV_POOL = OpenCvPool()
"""The process's pool (OpenCV has one per process)."""
