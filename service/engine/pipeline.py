"""Pipelined wrapper: overlaps a :class:`Stabilizer`'s stages on threads.

While frame i is estimated on the calling thread, frame i+1 (and i+2) are prepared
(grayscale + resize) on one worker and frame i-1 is rendered on another. OpenCV releases
the GIL inside its calls, so on two cores the stages genuinely overlap. Results come back
in input order and are bit-identical to sequential ``Stabilizer.process`` calls: estimation
stays sequential on one thread, preparation is a pure function of the frame, and rendering
runs on a single worker in order (the KEEP border policy depends on that order).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

from service.engine.result import FrameResult
from service.engine.stabilizer import Frame, Prepared, Stabilizer


class PipelinedStabilizer:
    """Runs ``stabilizer`` over a frame stream with its stages overlapped.

    ``ahead``: frames prepared in advance; ``render``: whether outputs are rendered.
    Use as a context manager (or call :meth:`close`) to stop the worker threads.
    """

    def __init__(self, stabilizer: Stabilizer, render: bool = True, ahead: int = 2) -> None:
        self.stabilizer = stabilizer
        self._render = render
        self._ahead = max(1, ahead)
        self._prep_pool = ThreadPoolExecutor(1, thread_name_prefix="stillpoint-prepare")
        self._render_pool = ThreadPoolExecutor(1, thread_name_prefix="stillpoint-render")

    def __enter__(self) -> PipelinedStabilizer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._prep_pool.shutdown(wait=True)
        self._render_pool.shutdown(wait=True)

    def run(
        self, frames: Iterable[Frame], ts: Callable[[int], float] | None = None
    ) -> Iterator[tuple[Frame, FrameResult]]:
        """Yield ``(frame, result)`` for every input frame, in order. ``ts(i)``: frame i's
        timestamp (camera clock, s; IMU feeds), default the engine's index / fps.

        A frame that is not an image (``ValueError`` from ``Stabilizer.prepare``) raises
        here, at its position in the stream, as ``Stabilizer.process`` would.
        """
        stab = self.stabilizer
        source = iter(frames)
        preps: deque[tuple[Frame, Future[Prepared]]] = deque()
        renders: deque[tuple[Frame, Future[FrameResult]]] = deque()

        def fill() -> None:
            while len(preps) < self._ahead:
                try:
                    frame = next(source)
                except StopIteration:
                    return
                preps.append((frame, self._prep_pool.submit(stab.prepare, frame)))

        fill()
        i = 0
        while preps:
            frame, fut = preps.popleft()
            prepared = fut.result()
            fill()
            res = stab.estimate(frame, prepared, ts=None if ts is None else ts(i))
            i += 1
            if not self._render:
                yield frame, res
                continue
            renders.append((frame, self._render_pool.submit(stab.render, frame, res)))
            while len(renders) > 1:
                done_frame, done = renders.popleft()
                yield done_frame, done.result()
        while renders:
            done_frame, done = renders.popleft()
            yield done_frame, done.result()
