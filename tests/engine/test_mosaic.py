"""The ``mosaic`` border policy: the lost border of a live output is filled with what the
reference view saw there, movers are kept out of it, and the seam is blended.

A camera looks at a smooth procedural texture; the reference frame is the crop at the
origin, later frames are crops shifted by sub-pixel amounts with a known homography to
the reference (the engine's applied warp, frame px -> reference px). Rendered with that
warp, each output is the reference view where the frame covers it and a lost border
where it does not. Error bound (stated): over the filled border, at least 6 px from the
seam, the mean absolute error against the reference view is below 2 grey levels and the
99th percentile below 8 (bilinear resampling of the frame and of the background's
refreshes); BLACK leaves the same pixels at 0.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.emd.synthetic import procedural_texture
from service.engine.config import BorderMode, EngineConfig
from service.engine.render import MosaicWarper, make_warper
from service.engine.stabilizer import Stabilizer

W, H = 320, 180
Image = NDArray[np.uint8]


@pytest.fixture(scope="module")
def texture() -> Image:
    return procedural_texture(W + 120, H + 120, seed=7)


def view(texture: Image, dx: float, dy: float) -> Image:
    """The camera's frame when it has moved by (dx, dy) px: frame px p sees texture p + d."""
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    out = cv2.warpAffine(texture, m, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return np.asarray(out, dtype=np.uint8)


def shift(dx: float, dy: float) -> NDArray[np.float64]:
    """The applied warp of a frame moved by (dx, dy): frame px -> reference px."""
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def lost_mask(dx: float, dy: float, margin: int) -> NDArray[np.bool_]:
    """Output px the moved frame does not cover, ``margin`` px away from the covered part."""
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    inside = (xs - dx >= -margin) & (xs - dx <= W - 1 + margin)
    inside &= (ys - dy >= -margin) & (ys - dy <= H - 1 + margin)
    return np.asarray(~inside)


def test_the_lost_border_shows_what_the_reference_saw(texture: Image) -> None:
    warper = make_warper(BorderMode.MOSAIC)
    reference = view(texture, 0.0, 0.0)
    first = warper.render(reference, np.eye(3))
    assert np.array_equal(first, reference)
    black = make_warper(BorderMode.BLACK)
    path = [(1.3, -0.7), (4.6, 2.2), (9.4, -5.1), (15.2, 7.7), (22.5, -11.3), (30.25, 14.6)]
    checked = 0
    for dx, dy in path:
        frame = view(texture, dx, dy)
        out = warper.render(frame, shift(dx, dy))
        lost = lost_mask(dx, dy, margin=6)
        if not lost.any():
            continue
        err = np.abs(out.astype(np.float64) - reference.astype(np.float64))[lost]
        assert err.mean() < 2.0 and np.percentile(err, 99) < 8.0, (dx, dy, err.mean())
        plain = black.render(frame, shift(dx, dy))
        assert not plain[lost].any()
        # beyond the seam, where the frame covers the output, it is the plain warp itself
        covered = ~lost_mask(dx, dy, margin=-8)
        assert np.array_equal(out[covered], plain[covered])
        checked += int(lost.sum())
    assert checked > 10_000


def test_movers_stay_out_of_the_background(texture: Image) -> None:
    warper = MosaicWarper(refresh_every=1)
    reference = view(texture, 0.0, 0.0)
    warper.render(reference, np.eye(3))
    # a bright mover in the top-left corner while the camera is still
    for _ in range(4):
        frame = reference.copy()
        frame[10:40, 10:60] = 255
        warper.render(frame, np.eye(3))
    # the camera moves right and down: the corner is in the lost border now
    dx, dy = 70.0, 45.0
    out = warper.render(view(texture, dx, dy), shift(dx, dy))
    corner = out[10:40, 10:60].astype(float)
    assert np.abs(corner - reference[10:40, 10:60].astype(float)).mean() < 2.0


def test_a_lasting_change_is_absorbed_and_reset_forgets(texture: Image) -> None:
    warper = MosaicWarper(refresh_every=1, absorb=3)
    reference = view(texture, 0.0, 0.0)
    warper.render(reference, np.eye(3))
    changed = reference.copy()
    changed[10:40, 10:60] = 255  # a car parks there
    for _ in range(5):
        warper.render(changed, np.eye(3))
    out = warper.render(view(texture, 70.0, 45.0), shift(70.0, 45.0))
    assert out[15:35, 15:55].min() >= 250
    warper.reset()
    fresh = warper.render(view(texture, 5.0, 5.0), np.eye(3))  # a new reference
    assert np.array_equal(fresh, view(texture, 5.0, 5.0))


def test_the_engine_renders_mosaic_outputs_without_black_borders(texture: Image) -> None:
    stab = Stabilizer(EngineConfig(border=BorderMode.MOSAIC))
    rng = np.random.default_rng(3)
    pos = np.zeros(2)
    black = []
    for i in range(40):
        if i:
            pos = np.clip(pos + rng.normal(0.0, 2.0, 2), -30, 30)
        res = stab.process(view(texture, 40.0 + pos[0], 40.0 + pos[1]), render=True)
        assert res.output is not None
        black.append(float(np.mean(~res.output.any(axis=2))))
    assert max(black[1:]) < 0.002
    gray = Stabilizer(EngineConfig(border=BorderMode.MOSAIC))
    one = np.asarray(cv2.cvtColor(view(texture, 0, 0), cv2.COLOR_BGR2GRAY), np.uint8)
    out = gray.process(one[:, :, None])
    assert out.output is not None and out.output.shape == (H, W, 1)


def test_with_a_lens_the_covered_output_is_the_lens_warp_and_the_border_is_filled(
    texture: Image,
) -> None:
    """Through a lens (the one remap of the undistorted view) the mosaic keeps the plain
    BLACK render wherever the frame covers the output beyond the seam, and fills the rest."""
    from service.camera_model import CameraConfig
    from service.engine.geometry import Scaling
    from service.engine.lens import Lens

    lens = Lens.of(CameraConfig(distortion=(-0.12, 0.0, 0.0, 0.0, 0.0)), Scaling((W, H), (W, H)))
    assert lens is not None
    mosaic, black = make_warper(BorderMode.MOSAIC), make_warper(BorderMode.BLACK)
    reference = view(texture, 0.0, 0.0)
    mosaic.render(reference, np.eye(3), lens)
    for dx, dy in [(6.5, -3.2), (14.2, 8.1)]:
        frame = view(texture, dx, dy)
        out = mosaic.render(frame, shift(dx, dy), lens)
        plain = black.render(frame, shift(dx, dy), lens)
        white = black.render(np.full_like(frame, 255), shift(dx, dy), lens)
        seen = (white.min(axis=2) >= 255).astype(np.uint8)  # fully covered output px
        covered = cv2.erode(seen, np.ones((19, 19), np.uint8)) > 0  # 9 px beyond the seam
        assert covered.mean() > 0.5
        assert np.array_equal(out[covered], plain[covered])
        lost = cv2.dilate(seen, np.ones((3, 3), np.uint8)) == 0
        assert lost.any() and (out[lost].max(axis=1) > 0).mean() > 0.95  # the border is filled
