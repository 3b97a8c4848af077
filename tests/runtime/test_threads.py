"""The real-time processes' BLAS and OpenCV threads (service/runtime/threads.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from service.engine.bands import BAND_POOL
from service.runtime.threads import AUTO, OpenCvPool, limit_blas, limit_threads
from service.settings import Settings


def blas_threads() -> list[int]:
    return [int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]


@pytest.fixture
def two_blas_threads() -> Iterator[None]:
    """Every loaded BLAS at 2 threads for the test, as on a 2-core machine; restored after."""
    import cv2  # noqa: F401  (the three libraries that bring their own OpenBLAS)
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401

    with threadpool_limits(limits=2, user_api="blas"):  # the originals come back on exit
        yield


def test_every_blas_library_gets_the_limit(two_blas_threads: None) -> None:
    # numpy, scipy and OpenCV wheels each bundle an OpenBLAS: all of them are limited
    assert blas_threads() and set(blas_threads()) == {2}
    assert limit_blas(1) == len(blas_threads()) >= 3
    assert set(blas_threads()) == {1}


def test_zero_leaves_the_libraries_as_they_are(two_blas_threads: None) -> None:
    assert limit_blas(0) == 0
    assert set(blas_threads()) == {2}


def test_the_service_runs_one_blas_thread_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STILLPOINT_DEV_MODE", "true")
    monkeypatch.delenv("STILLPOINT_BLAS_THREADS", raising=False)
    assert Settings().blas_threads == 1
    monkeypatch.setenv("STILLPOINT_BLAS_THREADS", "0")
    assert Settings().blas_threads == 0


@pytest.fixture
def two_opencv_threads() -> Iterator[None]:
    """OpenCV's pool at 2 threads for the test, as by default on a 2-core machine; the
    process's setting and its band pool are restored after."""
    import cv2

    before, bands = cv2.getNumThreads(), BAND_POOL.threads
    cv2.setNumThreads(2)
    try:
        yield
    finally:
        cv2.setNumThreads(before)
        BAND_POOL.configure(bands)


def test_auto_runs_opencv_on_one_thread_and_renders_in_a_band_per_core(
    two_opencv_threads: None,
) -> None:
    import cv2

    assert OpenCvPool().configure(AUTO) == cv2.getNumThreads() == 1
    assert BAND_POOL.threads == 2, "one band per thread of OpenCV's own pool"
    assert len(BAND_POOL.split(1080)) == 2


def test_a_number_fixes_the_pool_and_zero_leaves_it(two_opencv_threads: None) -> None:
    import cv2

    BAND_POOL.configure(2)
    assert OpenCvPool().configure(1) == cv2.getNumThreads() == 1
    assert BAND_POOL.threads == 0 and len(BAND_POOL.split(1080)) == 1, "one call a render"
    cv2.setNumThreads(2)
    assert OpenCvPool().configure(0) == cv2.getNumThreads() == 2
    assert BAND_POOL.threads == 0


def test_a_feed_process_limits_both_pools(two_blas_threads: None, two_opencv_threads: None) -> None:
    import cv2

    limit_threads(1, 1)
    assert set(blas_threads()) == {1}
    assert cv2.getNumThreads() == 1


def test_a_control_plane_keeps_opencv_as_it_is(
    two_blas_threads: None, two_opencv_threads: None
) -> None:
    import cv2

    limit_threads(1, AUTO, runs_feeds=False)  # its feeds run in worker processes
    assert set(blas_threads()) == {1}
    assert cv2.getNumThreads() == 2


def test_opencv_threads_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STILLPOINT_DEV_MODE", "true")
    monkeypatch.delenv("STILLPOINT_OPENCV_THREADS", raising=False)
    assert Settings().opencv_threads == AUTO
    for value, parsed in (("auto", AUTO), ("0", 0), ("1", 1), ("4", 4)):
        monkeypatch.setenv("STILLPOINT_OPENCV_THREADS", value)
        assert Settings().opencv_threads == parsed
    for bad in ("-1", "257", "many"):
        monkeypatch.setenv("STILLPOINT_OPENCV_THREADS", bad)
        with pytest.raises(ValueError, match="opencv_threads"):
            Settings()
