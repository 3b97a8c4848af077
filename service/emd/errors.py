"""Exceptions of the offline stabilizer. Per-frame estimation failures are data (see
``results.FrameMotion.ok``); these are raised only for inputs that cannot be processed."""

from __future__ import annotations


class EmdError(RuntimeError):
    """Base class of every error the offline stabilizer raises."""


class SourceError(EmdError):
    """The frame source failed: it raised, yielded no frames, or a second pass over it
    yielded a different number of frames than the first (it is not re-iterable)."""


class FrameError(EmdError):
    """A frame is not a (H, W, 3) uint8 BGR image of the clip's size. ``index``: the frame."""

    def __init__(self, index: int, message: str) -> None:
        super().__init__(f"frame {index}: {message}")
        self.index = index


class Cancelled(EmdError):
    """``should_stop()`` returned True; ``stage`` is where the work stopped."""

    def __init__(self, stage: str) -> None:
        super().__init__(f"cancelled during {stage}")
        self.stage = stage
