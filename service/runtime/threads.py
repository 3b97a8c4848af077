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

OpenCV's pool (one thread per core by default) splits each resize, filter, LK call and warp
of a frame into stripes, and its threads spin after every call (docs/DEPLOY.md: about 4 ms
of CPU per serial 1080p frame). Whether that pays depends on what the process's feeds do
(docs/DEPLOY.md, "Measurements", 2026-12-25): a feed whose stabilized frames are
watched warps every frame at full resolution, and the pool spreads that warp over the
cores; a feed nobody watches estimates on small images only, where the pool's stripes
and spinning cost more CPU than they save (one 720p engine loop: the same frames/s on
one thread, on two thirds of the CPU). So OpenCV keeps its default unless
``STILLPOINT_OPENCV_THREADS`` says otherwise: 1 for worker processes whose feeds are read
as meta only (one worker per core: the feeds and the workers are the parallelism).
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

DEFAULT_BLAS_THREADS = 1
"""``Settings.blas_threads``'s default."""

DEFAULT_OPENCV_THREADS = 0
"""``Settings.opencv_threads``'s default: OpenCV's own default, one thread per core."""


def limit_threads(blas: int, opencv: int) -> None:
    """What a process that runs feeds does first: :func:`limit_blas` and
    :func:`limit_opencv` (``Settings.blas_threads`` and ``Settings.opencv_threads``)."""
    limit_blas(blas)
    limit_opencv(opencv)


def limit_opencv(threads: int) -> int:
    """OpenCV's own pool to ``threads`` threads (0: leave it as it is, by default one per
    core). Returns the threads OpenCV then uses."""
    import cv2

    if threads > 0:
        cv2.setNumThreads(threads)
    n = int(cv2.getNumThreads())
    log.debug("OpenCV runs on %d thread(s)", n)
    return n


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
