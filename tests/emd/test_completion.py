"""Completion fills a hole with the pixels that were there.

Setup: a synthetic pan (no jitter, 3.7 px/frame to the right, so every neighbour sits
at a sub-pixel offset) over the procedural texture. The target is frame t's view moved
40 px to the right, so its right 40 px strip lies outside frame t; frames t+1 ... t+11 saw
it. The truth is the texture rendered directly at those positions. The fill resamples the
neighbours (themselves bilinear renderings of the texture) bicubically at the true
positions, so it differs from the truth only by interpolation (measured: 0.40 grey levels
mean absolute error over the strip, 0.18 over the seam band). Bounds stated: mean
absolute error < 2 grey levels over the filled strip and < 3 over the seam band where
the frame's own pixels are blended with the neighbour's; no black pixel left.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.emd.completion import Completer, CompletionSource, push_pull
from service.emd.config import CompletionConfig
from service.emd.render import MapGrid, remap
from service.emd.synthetic import ShakeSpec, ShakyClip

W, H, SHIFT = 320, 180, 40
MAE_FILL, MAE_SEAM = 2.0, 3.0


@pytest.fixture(scope="module")
def pan(texture: NDArray[np.uint8]) -> ShakyClip:
    spec = ShakeSpec(width=W, height=H, n_frames=20, pan=3.7, sway=0.0, jitter=0.0,
                     jitter_deg=0.0, seed=0)  # fmt: skip
    return ShakyClip(spec, texture)


Target = tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.uint8]]


def _target(pan: ShakyClip, t: int) -> Target:
    grid = MapGrid(W, H, 8)
    base = grid.upsample(grid.identity() + np.array([SHIFT, 0.0]))
    frame = pan.frame(t)
    rendered = remap(frame, base)
    shift = np.array([[1.0, 0, SHIFT], [0, 1, 0], [0, 0, 1]])
    truth = cv2.warpPerspective(pan.texture, pan.to_texture(t) @ shift, (W, H),
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)  # fmt: skip
    return rendered, base, np.asarray(truth, dtype=np.uint8)


def _sources(pan: ShakyClip, t: int, ks: range) -> list[CompletionSource]:
    out = []
    for k in ks:
        h = np.linalg.inv(pan.path(t + k)) @ pan.path(t)  # frame t px -> frame t+k px
        out.append(CompletionSource(pan.frame(t + k), h))
    return out


def _mae(a: NDArray[np.uint8], b: NDArray[np.uint8], cols: slice) -> float:
    return float(np.abs(a[:, cols].astype(float) - b[:, cols].astype(float)).mean())


def test_hole_is_filled_with_what_was_there(pan: ShakyClip) -> None:
    t = 5
    rendered, base, truth = _target(pan, t)
    assert not rendered[:, W - SHIFT + 2 :].any()  # the strip is black before
    own = CompletionSource(pan.frame(t), np.eye(3))
    done = Completer(CompletionConfig(enabled=True)).complete(
        rendered, base, own, _sources(pan, t, range(1, 12))
    )
    strip = slice(W - SHIFT + 1, W - 1)
    assert done.extrapolated == 0.0
    assert done.filled == pytest.approx((SHIFT - 1) / W, abs=0.01)
    assert done.image[:, strip].all(axis=2).mean() > 0.99  # no black pixel left
    assert _mae(done.image, truth, strip) < MAE_FILL
    band = slice(W - SHIFT - 8, W - SHIFT + 2)
    assert _mae(done.image, truth, band) < MAE_SEAM
    # far from the seam the frame's own pixels are untouched
    np.testing.assert_array_equal(done.image[:, : W - SHIFT - 8], rendered[:, : W - SHIFT - 8])


def test_nearest_source_first_and_unneeded_sources_unused(pan: ShakyClip) -> None:
    t = 5
    rendered, base, _ = _target(pan, t)
    own = CompletionSource(pan.frame(t), np.eye(3))
    done = Completer(CompletionConfig(enabled=True)).complete(
        rendered,
        base,
        own,
        _sources(pan, t, range(11, 15)),  # each alone covers the strip
    )
    assert done.used == 1


def test_uncovered_hole_is_extrapolated_or_left_black(pan: ShakyClip) -> None:
    t = 5
    rendered, base, _ = _target(pan, t)
    own = CompletionSource(pan.frame(t), np.eye(3))
    back = _sources(pan, t, range(-3, 0))  # earlier frames saw less of the right side
    on = Completer(CompletionConfig(enabled=True)).complete(rendered, base, own, back)
    assert on.extrapolated > 0.0 and on.used == 0
    assert on.image[:, W - 5 :].any(axis=2).all()
    off = Completer(CompletionConfig(enabled=True, extrapolate=False)).complete(
        rendered, base, own, back
    )
    assert off.extrapolated == 0.0
    assert not off.image[:, W - 5 :].any()


def test_registered_background_with_validity_mask(pan: ShakyClip) -> None:
    """The live 'mosaic' use: one background image, valid only in its upper half."""
    t = 5
    rendered, base, truth = _target(pan, t)
    own = CompletionSource(pan.frame(t), np.eye(3))
    bg = pan.frame(t + 10)  # stands in for a mosaic registered to frame t + 10
    valid = np.zeros((H, W), np.uint8)
    valid[: H // 2] = 255
    h = np.linalg.inv(pan.path(t + 10)) @ pan.path(t)
    done = Completer(CompletionConfig(enabled=True)).complete(
        rendered, base, own, [CompletionSource(bg, h, valid)]
    )
    strip = slice(W - SHIFT + 1, W - 1)
    top = done.image[: H // 2 - 4, strip].astype(float)
    assert np.abs(top - truth[: H // 2 - 4, strip]).mean() < MAE_FILL
    assert done.extrapolated == pytest.approx(done.filled, rel=0.2)  # bottom half extrapolated


def test_push_pull_keeps_known_pixels_and_fills_the_rest() -> None:
    img = np.zeros((64, 96, 3), np.uint8)
    img[:, :48] = (10, 200, 90)
    known = np.zeros((64, 96), np.uint8)
    known[:, :48] = 255
    out = push_pull(img, known)
    np.testing.assert_array_equal(out[:, :48], img[:, :48])
    assert np.abs(out[:, 48:].astype(int) - np.array([10, 200, 90])).max() <= 2
