"""The public API: two passes over a re-iterable source, progress, cancellation, failures
as data or as the package's exceptions."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.arrays import U8 as Frame
from service.emd import (
    Cancelled,
    CompletionConfig,
    EmdConfig,
    EmdStabilizer,
    FrameError,
    RenderConfig,
    RenderedFrame,
    SourceError,
)
from service.emd.geometry import mesh_vertices, scale_angle
from service.emd.planner import _fit_warp
from service.media.shared import find_shared_dir

from .conftest import Analysed


def _short(shaky: Analysed, n: int = 24) -> list[Frame]:
    return shaky.frames[:n]


def test_stabilize_streams_every_frame_and_reports(shaky: Analysed) -> None:
    frames = _short(shaky)
    events: list[tuple[str, float]] = []
    out: list[RenderedFrame] = []
    res = EmdStabilizer().stabilize(
        lambda: iter(frames), sink=out.append, progress=lambda s, f: events.append((s, f)),
        n_frames=len(frames),
    )  # fmt: skip
    assert [o.index for o in out] == list(range(len(frames)))
    assert all(o.image.shape == frames[0].shape and o.image.dtype == np.uint8 for o in out)
    assert res.report.frames == len(frames) and res.report.failed_frames == 0
    assert 0.0 < res.report.mean_missing < 0.3 and res.report.fps > 0
    stages = [s for s, _ in events]
    assert stages.index("analyse") < stages.index("plan") < stages.index("render")
    for stage in ("analyse", "plan", "render"):
        fr = [f for s, f in events if s == stage]
        assert fr == sorted(fr) and fr[-1] == 1.0


def test_completion_leaves_no_black_border(shaky: Analysed) -> None:
    frames = _short(shaky, 30)
    cfg = EmdConfig(completion=CompletionConfig(enabled=True))
    out: list[RenderedFrame] = []
    res = EmdStabilizer(cfg).stabilize(lambda: iter(frames), sink=out.append)
    assert res.report.mean_missing > 0.005
    assert res.report.mean_filled > 0.8 * res.report.mean_missing  # neighbours, not guesses
    assert res.report.mean_extrapolated < 0.2 * res.report.mean_missing
    for o in out:
        assert (~o.image.any(axis=2)).mean() < 1e-3
    links = [len(m.back_links) for m in res.analysis.motions[1:]]
    assert min(links) >= 1  # the range is adaptive but never empty on this clip


def test_cancellation_between_frames(shaky: Analysed) -> None:
    frames = _short(shaky)
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] > 5

    with pytest.raises(Cancelled) as exc:
        EmdStabilizer().stabilize(lambda: iter(frames), should_stop=stop)
    assert exc.value.stage == "analyse"
    stab = EmdStabilizer()
    an = stab.analyse(lambda: iter(frames))
    plan = stab.plan(an)
    gen = stab.render(lambda: iter(frames), an, plan, should_stop=lambda: True)
    with pytest.raises(Cancelled):
        next(gen)


def test_bad_frames_raise_frame_error(shaky: Analysed) -> None:
    good = _short(shaky, 6)
    cases: list[tuple[list[object], int]] = [
        ([*good[:3], good[3][:, :, 0], *good[4:]], 3),  # grey
        ([*good[:2], good[2].astype(np.float32)], 2),  # wrong dtype
        ([*good[:4], cv2.resize(good[4], (200, 100))], 4),  # size change
        ([*good[:1], None], 1),  # not an array
    ]
    for frames, index in cases:
        with pytest.raises(FrameError) as exc:
            EmdStabilizer().analyse(lambda f=frames: iter(f))  # type: ignore[misc]
        assert exc.value.index == index
        assert f"frame {index}" in str(exc.value)


def test_unreadable_sources_raise_source_error(tmp_path: Path, shaky: Analysed) -> None:
    with pytest.raises(SourceError, match="no frames"):
        EmdStabilizer().analyse(lambda: iter([]))

    def broken() -> Iterator[Frame]:
        yield shaky.frames[0]
        raise OSError("decoder exploded")

    with pytest.raises(SourceError, match="decoder exploded"):
        EmdStabilizer().analyse(broken)

    def not_a_source() -> Iterator[Frame]:
        raise FileNotFoundError("clip.mp4")

    with pytest.raises(SourceError, match="failed to start"):
        EmdStabilizer().analyse(not_a_source)

    # a corrupt file, read through OpenCV by the caller: nothing decodes
    bad = tmp_path / "corrupt.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40)

    def read(path: Path = bad) -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(path))
        while True:
            ok, f = cap.read()
            if not ok:
                return
            yield np.asarray(f, dtype=np.uint8)

    with pytest.raises(SourceError, match="no frames"):
        EmdStabilizer().stabilize(read)


def test_a_source_that_is_not_re_iterable(shaky: Analysed) -> None:
    frames = iter(_short(shaky, 12))
    with pytest.raises(SourceError, match="re-iterable"):
        EmdStabilizer().stabilize(lambda: frames)


def test_featureless_frames_are_data_not_errors(shaky: Analysed) -> None:
    frames = _short(shaky, 16)
    grey = np.full_like(frames[0], 128)
    mixed = [*frames[:6], grey, grey, *frames[6:]]
    out: list[RenderedFrame] = []
    res = EmdStabilizer().stabilize(lambda: iter(mixed), sink=out.append)
    bad = [m.index for m in res.analysis.motions if not m.ok]
    assert bad == [0, 6, 7, 8]  # frame 0 has no predecessor; 6-8 touch a blank frame
    assert all(np.array_equal(res.analysis.motions[i].to_previous, np.eye(3)) for i in bad)
    assert len(out) == len(mixed)
    assert res.report.failed_frames == 3


@pytest.mark.media
def test_real_phone_clip_end_to_end() -> None:
    shared = find_shared_dir()
    path = None if shared is None else shared / "media" / "handheld_phone_realshort_320x240.mp4"
    if path is None or not path.is_file():
        pytest.skip("../shared/media not present")

    def read() -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(path))
        while True:
            ok, f = cap.read()
            if not ok:
                return
            yield np.asarray(f, dtype=np.uint8)

    cfg = EmdConfig(completion=CompletionConfig(enabled=True))
    out: list[RenderedFrame] = []
    res = EmdStabilizer(cfg).stabilize(read, sink=out.append)
    assert res.report.frames == len(out) >= 30
    assert res.report.failed_frames == 0
    assert all(abs(f.gap) < 1e-6 * max(1.0, f.objective) for f in res.plan.fits)


def test_plan_needs_the_mesh_that_analysed(shaky: Analysed) -> None:
    from service.emd import EmdError, MeshConfig

    other = EmdStabilizer(EmdConfig(mesh=MeshConfig(rows=4, cols=4)))
    with pytest.raises(EmdError, match="8x8 mesh"):
        other.plan(shaky.analysis)


def test_neutral_zoom_keeps_the_input_scale_on_average(shaky: Analysed) -> None:
    """The plan's warps have a geometric-mean scale of 1 (no systematic zoom-in), and the
    vertex samples agree with the warps (the fitted homography is the zoomed one)."""
    scales = np.array([scale_angle(w / w[2, 2])[0] for w in shaky.plan.warps])
    assert abs(float(np.exp(np.log(scales).mean())) - 1.0) < 1e-9
    w, h = shaky.analysis.width, shaky.analysis.height
    verts = mesh_vertices(w, h, 8, 8)
    for t in (0, 30, 71):
        assert np.allclose(_fit_warp(shaky.plan.vertices[t], verts), shaky.plan.warps[t], atol=1e-3)
    off = EmdStabilizer(EmdConfig(render=RenderConfig(neutral_zoom=False))).plan(shaky.analysis)
    raw = np.array([scale_angle(w / w[2, 2])[0] for w in off.warps])
    assert np.allclose(scales, raw / np.exp(np.log(raw).mean()), atol=1e-6)


def test_results_do_not_depend_on_the_thread_count(shaky: Analysed) -> None:
    """Both passes run frames ahead on a pool; the plan and every output frame are the same
    with 1 and 3 threads (with completion, whose window the pool must keep intact)."""
    frames = _short(shaky, 30)
    outs: dict[int, list[RenderedFrame]] = {}
    plans = {}
    for threads in (1, 3):
        cfg = EmdConfig(threads=threads, completion=CompletionConfig(enabled=True))
        got: list[RenderedFrame] = []
        res = EmdStabilizer(cfg).stabilize(lambda: iter(frames), sink=got.append)
        outs[threads], plans[threads] = got, res.plan
    assert np.array_equal(plans[1].vertices, plans[3].vertices)
    assert [o.index for o in outs[3]] == list(range(30))
    for a, b in zip(outs[1], outs[3], strict=True):
        assert np.array_equal(a.image, b.image) and a.filled == b.filled
