"""The native thread pools of a real-time process: BLAS gets ``STILLPOINT_BLAS_THREADS``.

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
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

DEFAULT_BLAS_THREADS = 1
"""``Settings.blas_threads``'s default."""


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
