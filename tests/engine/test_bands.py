"""The render in bands (service/engine/bands.py): the same pixels as one OpenCV call for
every border policy and sensor geometry, bands that cover the frame, failures that wait for
the other bands."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from service.arrays import U8
from service.engine.bands import BAND_POOL, MIN_BAND_ROWS, BandPool, scratch
from service.engine.config import BorderMode
from service.engine.render import make_warper
from service.engine.sensor import Geometry
from tests.engine.test_sensor import WARP, H, W, lens, wobble_rows


@pytest.fixture
def bands() -> Iterator[BandPool]:
    """The process's band pool, restored after the test."""
    before = BAND_POOL.threads
    try:
        yield BAND_POOL
    finally:
        BAND_POOL.configure(before)


def frame(channels: int, seed: int = 0) -> U8:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (H, W, channels), dtype=np.uint8), (5, 5), 1.5)
    return np.asarray(img, np.uint8).reshape(H, W, channels)


@pytest.mark.parametrize("threads", [0, 1, 2, 3])
def test_bands_cover_the_rows_once(threads: int) -> None:
    pool = BandPool(threads)
    try:
        for rows in (1, MIN_BAND_ROWS, 2 * MIN_BAND_ROWS - 1, 360, 1080):
            parts = pool.split(rows)
            assert parts[0][0] == 0 and parts[-1][1] == rows
            assert all(a[1] == b[0] for a, b in itertools.pairwise(parts))
            assert len(parts) == max(1, min(threads, rows // MIN_BAND_ROWS))
            assert len(parts) == 1 or min(b - a for a, b in parts) >= MIN_BAND_ROWS
    finally:
        pool.configure(0)


@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("border", list(BorderMode))
def test_every_border_renders_the_same_pixels_in_bands(
    bands: BandPool, channels: int, border: BorderMode
) -> None:
    """Plain homography: each band is the whole warp shifted by its first row: bit for bit
    what one call on the caller draws (KEEP's transparent border: within a grey level).
    Two frames, so KEEP draws over its previous output and MOSAIC composites its
    background."""
    frames = [frame(channels, seed) for seed in (1, 2)]
    warps = [WARP, WARP @ np.array([[1.0, 0.0, 7.0], [0.0, 1.0, -5.0], [0.0, 0.0, 1.0]])]
    outs: dict[int, list[U8]] = {}
    for threads in (0, 3):
        bands.configure(threads)
        warper = make_warper(border)
        outs[threads] = [warper.render(f, w) for f, w in zip(frames, warps, strict=True)]
    for one, banded in zip(outs[0], outs[3], strict=True):
        assert one.shape == banded.shape == frames[0].shape
        if border is BorderMode.KEEP:
            # OpenCV's transparent-border warp rounds a shifted matrix's coordinates on
            # another path: a grey level apart on a few pixels (0.03 % of 30 random 1080p
            # warps), never more
            diff = np.abs(one.astype(np.int16) - banded)
            assert diff.max() <= 1 and np.count_nonzero(diff) < 1e-3 * diff.size
        else:
            assert np.array_equal(one, banded)
    if border is BorderMode.BLACK and channels != 4:
        inv = np.linalg.inv(WARP)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        ref = cv2.warpPerspective(frames[0], inv, (W, H), flags=flags).reshape(frames[0].shape)
        assert np.array_equal(outs[3][0], ref), "the bands are one cv2.warpPerspective"


@pytest.mark.parametrize("with_lens", [False, True])
@pytest.mark.parametrize("with_rows", [False, True])
def test_a_lens_and_rolling_shutter_rows_render_the_same_in_bands(
    bands: BandPool, with_lens: bool, with_rows: bool
) -> None:
    geom = Geometry((W, H), lens() if with_lens else None, wobble_rows() if with_rows else None)
    src = frame(3, 4)
    outs = []
    for threads in (0, 2):
        bands.configure(threads)
        outs.append(make_warper(BorderMode.BLACK).render(src, WARP, geom))
    assert np.array_equal(outs[0], outs[1])
    assert outs[0].any()


def test_a_failing_band_raises_after_the_others_end(bands: BandPool) -> None:
    bands.configure(3)
    ended: list[int] = []
    gate = threading.Event()

    def ok(i: int) -> None:
        gate.wait(5.0)
        ended.append(i)

    def bad() -> None:
        gate.set()
        raise RuntimeError("band failed")

    with pytest.raises(RuntimeError, match="band failed"):
        bands.run([bad, lambda: ok(1), lambda: ok(2)])
    assert sorted(ended) == [1, 2], "the caller returns only when no band still draws"


def test_resizing_the_pool_while_another_thread_renders(bands: BandPool) -> None:
    """A pool replaced mid-render: every frame still comes out whole and right."""
    src = frame(3, 5)
    bands.configure(0)
    ref = make_warper(BorderMode.BLACK).render(src, WARP)
    stop = threading.Event()
    errors: list[BaseException] = []

    def render() -> None:
        warper = make_warper(BorderMode.BLACK)
        try:
            while not stop.is_set():
                assert np.array_equal(warper.render(src, WARP), ref)
        except BaseException as exc:  # reported below
            errors.append(exc)

    t = threading.Thread(target=render)
    t.start()
    try:
        for k in range(40):
            bands.configure(2 + k % 3)
    finally:
        stop.set()
        t.join(10.0)
    assert not errors


def test_a_band_no_pool_thread_has_started_is_drawn_by_the_caller(bands: BandPool) -> None:
    """Feeds share the pool: a band queued behind another feed's is not waited for."""
    bands.configure(2)  # one pool thread and the caller
    started, release = threading.Event(), threading.Event()

    def blocker() -> None:  # another feed's band, holding the pool's one thread
        started.set()
        release.wait(10.0)

    other = threading.Thread(target=bands.run, args=([lambda: started.wait(10.0), blocker],))
    other.start()
    try:
        assert started.wait(10.0)
        drawn_on: list[str] = []
        bands.run(
            [lambda: drawn_on.append("x"), lambda: drawn_on.append(threading.current_thread().name)]
        )
        assert drawn_on == ["x", threading.current_thread().name]
        assert not release.is_set(), "returned while the other feed's band still draws"
    finally:
        release.set()
        other.join(10.0)


def test_scratch_is_reused_per_thread_and_slot() -> None:
    a = scratch("test-slot", (4, 5, 3))
    assert a.shape == (4, 5, 3) and a.flags.c_contiguous and a.dtype == np.uint8
    b = scratch("test-slot", (2, 5, 3))  # smaller: a view of the same memory
    assert np.shares_memory(a, b) and b.flags.c_contiguous
    assert not np.shares_memory(a, scratch("other-slot", (4, 5, 3)))
    assert scratch("test-slot", (4, 5, 3), np.float32).dtype == np.float32
    big = scratch("test-slot", (40, 50, 3))  # larger: a new buffer, kept from now on
    assert not np.shares_memory(a, big) and np.shares_memory(big, scratch("test-slot", (3,)))
    elsewhere: list[np.ndarray] = []
    t = threading.Thread(target=lambda: elsewhere.append(scratch("test-slot", (40, 50, 3))))
    t.start()
    t.join(5.0)
    assert not np.shares_memory(big, elsewhere[0]), "every thread has its own"
