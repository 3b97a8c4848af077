"""The offline stabilizer: two passes over a re-iterable frame source.

    source() -> pass 1 (analyse: SIFT, MSAC, cell motion, saliency; features only)
             -> plan (Eq. 1-5: spatial consistency, EMD, IMF ratios, feature-centric)
    source() -> pass 2 (render: mesh warp, completion from a bounded window of neighbours)

A source is a callable returning a fresh iterator of (H, W, 3) uint8 BGR frames, so a clip
never has to be held in memory; pass 2 keeps at most ``2 * completion.max_range + 1``
frames. ``progress(stage, fraction)`` is called as the work advances (stages "analyse",
"plan", "render"); ``should_stop()`` is polled between frames and raises
:class:`Cancelled`. Conventions: docs/CONVENTIONS.md, "Offline stabilizer".
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Frame
from service.emd.completion import Completer, CompletionSource
from service.emd.config import EmdConfig
from service.emd.errors import Cancelled, EmdError, FrameError, SourceError
from service.emd.features import Features
from service.emd.geometry import mesh_vertices
from service.emd.motion import MotionAnalyzer
from service.emd.planner import plan_paths
from service.emd.render import MapGrid, border_reads_outside, coarse_missing, remap
from service.emd.results import Analysis, FrameMotion, Plan, RenderedFrame, Report

FrameSource = Callable[[], Iterable[Frame]]
ProgressFn = Callable[[str, float], None]
StopFn = Callable[[], bool]


@dataclass(frozen=True, slots=True)
class StabilizationResult:
    """What :meth:`EmdStabilizer.stabilize` returns (the frames went to the sink)."""

    analysis: Analysis
    plan: Plan
    report: Report


def check_frame(frame: object, index: int, size: tuple[int, int] | None) -> Frame:
    """``frame`` as (H, W, 3) uint8 BGR of ``size`` (W, H) if given; else FrameError."""
    if not isinstance(frame, np.ndarray):
        raise FrameError(index, f"not an image array but {type(frame).__name__}")
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise FrameError(index, f"expected (H, W, 3) uint8 BGR, got {frame.shape} {frame.dtype}")
    if frame.shape[0] < 16 or frame.shape[1] < 16:
        raise FrameError(index, f"frame of {frame.shape[1]}x{frame.shape[0]} px is too small")
    if size is not None and (frame.shape[1], frame.shape[0]) != size:
        raise FrameError(
            index, f"size {frame.shape[1]}x{frame.shape[0]} differs from {size[0]}x{size[1]}"
        )
    return frame


def _frames(source: FrameSource, stage: str) -> Iterator[Frame]:
    """Iterate a fresh pass of ``source``, turning its failures into SourceError."""
    try:
        it = iter(source())
    except EmdError:
        raise
    except Exception as exc:
        raise SourceError(f"{stage}: the frame source failed to start: {exc}") from exc
    while True:
        try:
            frame = next(it)
        except StopIteration:
            return
        except EmdError:
            raise
        except Exception as exc:
            raise SourceError(f"{stage}: the frame source failed: {exc}") from exc
        yield frame


class EmdStabilizer:
    """Offline stabilizer of the EMD joint-optimisation paper, configured once."""

    def __init__(self, config: EmdConfig | None = None) -> None:
        self.config = config or EmdConfig()

    # -- pass 1 ----------------------------------------------------------------------------
    def analyse(
        self,
        source: FrameSource,
        progress: ProgressFn | None = None,
        should_stop: StopFn | None = None,
        n_frames: int | None = None,
    ) -> Analysis:
        """Pass 1: the motion of every frame. ``n_frames``: a hint for progress only."""
        t0 = time.perf_counter()
        analyzer: MotionAnalyzer | None = None
        size: tuple[int, int] | None = None
        motions: list[FrameMotion] = []
        ahead = max(0, self.config.threads - 1)  # frames prepared on the pool ahead
        pending: deque[Future[tuple[Features, NDArray[np.float64]]]] = deque()
        with ThreadPoolExecutor(max(1, ahead), thread_name_prefix="emd-analyse") as pool:
            try:
                for i, raw in enumerate(_frames(source, "analyse")):
                    if should_stop is not None and should_stop():
                        raise Cancelled("analyse")
                    frame = check_frame(raw, i, size)
                    if analyzer is None:
                        size = (frame.shape[1], frame.shape[0])
                        analyzer = MotionAnalyzer(self.config, *size)
                    if ahead == 0:
                        motions.append(analyzer.add(frame))
                    else:
                        pending.append(pool.submit(analyzer.prepare, frame))
                        if len(pending) > ahead:
                            motions.append(analyzer.add_prepared(*pending.popleft().result()))
                    if progress is not None and n_frames:
                        progress("analyse", min(1.0, (len(motions)) / n_frames))
                while pending and analyzer is not None:
                    motions.append(analyzer.add_prepared(*pending.popleft().result()))
            finally:
                for f in pending:
                    f.cancel()
        if analyzer is None or size is None:
            raise SourceError("analyse: the frame source yielded no frames")
        if progress is not None:
            progress("analyse", 1.0)
        return Analysis(size[0], size[1], analyzer.proc, tuple(motions), time.perf_counter() - t0)

    # -- path optimisation -----------------------------------------------------------------
    def plan(self, analysis: Analysis, progress: ProgressFn | None = None) -> Plan:
        """The smoothed paths and every frame's warp (Eq. 1-5)."""
        cb = None if progress is None else (lambda f: progress("plan", f))
        return plan_paths(analysis, self.config, cb)

    # -- pass 2 ----------------------------------------------------------------------------
    def render(
        self,
        source: FrameSource,
        analysis: Analysis,
        plan: Plan,
        progress: ProgressFn | None = None,
        should_stop: StopFn | None = None,
    ) -> Iterator[RenderedFrame]:
        """Pass 2: yields every stabilized frame in order (a generator: lazy)."""
        cfg = self.config
        w, h, n = analysis.width, analysis.height, analysis.n_frames
        grid = MapGrid(w, h, cfg.render.map_step)
        verts = mesh_vertices(w, h, cfg.mesh.rows, cfg.mesh.cols)
        complete = cfg.completion.enabled
        completer = Completer(cfg.completion)
        reach = cfg.completion.max_range if complete else 0
        window: dict[int, Frame] = {}
        frames = _frames(source, "render")
        read = 0

        def fill_to(last: int) -> None:
            nonlocal read
            while read <= last:
                raw = next(frames, None)
                if raw is None:
                    raise SourceError(
                        f"render: the source yielded {read} frames, pass 1 saw {n} "
                        "(the source must be re-iterable)"
                    )
                window[read] = check_frame(raw, read, (w, h))
                read += 1

        def render_one(t: int, near: dict[int, Frame]) -> RenderedFrame:
            coarse = grid.from_mesh(plan.vertices[t], verts)
            dense = grid.upsample(coarse)
            image = remap(near[t], dense)
            missing = coarse_missing(coarse, w, h)
            if complete and border_reads_outside(dense, w, h):
                own = CompletionSource(near[t], np.eye(3))
                c0 = time.perf_counter()
                sources = _neighbour_sources(analysis, t, near)
                done = completer.complete(image, dense, own, sources)
                spent = time.perf_counter() - c0
                return RenderedFrame(
                    t, done.image, missing, done.filled, done.extrapolated, done.used, spent
                )
            return RenderedFrame(t, image, missing)

        ahead = max(0, cfg.threads - 1)  # frames rendered on the pool ahead of the caller
        queued: deque[Future[RenderedFrame]] = deque()
        submitted = 0
        with ThreadPoolExecutor(max(1, ahead), thread_name_prefix="emd-render") as pool:
            try:
                for t in range(n):
                    if should_stop is not None and should_stop():
                        raise Cancelled("render")
                    # frame k needs the window [k - reach, k + reach]
                    while submitted < min(n, t + ahead + 1):
                        k = submitted
                        fill_to(min(n - 1, k + reach))
                        near = {j: window[j] for j in range(max(0, k - reach), k + reach + 1)
                                if j in window}  # fmt: skip
                        if ahead == 0:
                            done_now: Future[RenderedFrame] = Future()
                            done_now.set_result(render_one(k, near))
                            queued.append(done_now)
                        else:
                            queued.append(pool.submit(render_one, k, near))
                        submitted += 1
                        for old in [j for j in window if j < submitted - reach - 1]:
                            del window[old]
                    yield queued.popleft().result()
                    if progress is not None:
                        progress("render", (t + 1) / n)
            finally:
                for f in queued:
                    f.cancel()
        if next(frames, None) is not None:
            raise SourceError(
                f"render: the source yielded more frames than the {n} pass 1 saw "
                "(the source must be re-iterable)"
            )

    # -- everything --------------------------------------------------------------------------
    def stabilize(
        self,
        source: FrameSource,
        sink: Callable[[RenderedFrame], None] | None = None,
        progress: ProgressFn | None = None,
        should_stop: StopFn | None = None,
        n_frames: int | None = None,
    ) -> StabilizationResult:
        """Both passes and the plan; every rendered frame goes to ``sink`` (if given)."""
        analysis = self.analyse(source, progress, should_stop, n_frames)
        if should_stop is not None and should_stop():
            raise Cancelled("plan")
        plan = self.plan(analysis, progress)
        t0 = time.perf_counter()
        missing = filled = extra = comp_s = 0.0
        for out in self.render(source, analysis, plan, progress, should_stop):
            missing += out.missing
            filled += out.filled
            extra += out.extrapolated
            comp_s += out.completion_seconds
            if sink is not None:
                sink(out)
        render_s = time.perf_counter() - t0
        n = analysis.n_frames
        report = Report(
            frames=n,
            failed_frames=analysis.failed_frames,
            mean_missing=missing / n,
            mean_filled=filled / n,
            mean_extrapolated=extra / n,
            analysis_seconds=analysis.seconds,
            plan_seconds=plan.seconds,
            render_seconds=render_s,
            completion=self.config.completion.enabled,
            completion_seconds=comp_s,
        )
        return StabilizationResult(analysis, plan, report)


def _neighbour_sources(
    analysis: Analysis, t: int, window: dict[int, Frame]
) -> list[CompletionSource]:
    """The adaptive temporal range of frame t, nearest first (earlier before later at the
    same distance): frame t-k through the link found at t, frame t+k through the inverse of
    the link found at t+k. Each range stops at its first missing link."""
    back = {-link.offset: link.homography for link in analysis.motions[t].back_links}
    fwd: dict[int, NDArray[np.float64]] = {}
    k = 1
    while t + k < analysis.n_frames:
        links = {lk.offset: lk.homography for lk in analysis.motions[t + k].back_links}
        if -k not in links:
            break
        fwd[k] = np.asarray(np.linalg.inv(links[-k]), dtype=np.float64)
        k += 1
    out: list[CompletionSource] = []
    for d in range(1, max([0, *back, *fwd]) + 1):
        for sign, table in ((-1, back), (1, fwd)):
            hom = table.get(d)
            if hom is not None and t + sign * d in window:
                out.append(CompletionSource(window[t + sign * d], hom))
    return out
