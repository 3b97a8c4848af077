"""Video files: reading frames, probing, and writing outputs (edge I/O, OpenCV and FFmpeg).

- :func:`read_frames` / :func:`probe`: any file OpenCV opens, as (H, W, 3) uint8 BGR frames;
- :class:`VideoSink`: the output of ``stillpoint stabilize`` and of the recorder: a
  container chosen by the file's suffix, opened on the first frame, later frames of
  another size resized to it (a container holds one frame size);
- :class:`LosslessWriter`: lossless Matroska for the evaluation's peers: H.264 RGB at qp 0
  (``libx264rgb``, bit-exact BGR, fast to decode, so the peers' timings are not dominated by
  decoding) through the system FFmpeg when it is installed, else FFV1 through OpenCV's
  bundled encoder (needs no system FFmpeg).
"""

from __future__ import annotations

import math
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import cv2
import numpy as np
from numpy.typing import NDArray


class VideoFileError(OSError):
    """A video file could not be opened, written or decoded."""


#: FFmpeg encoder arguments of the lossless peer input (bit-exact 8-bit BGR)
X264_RGB_LOSSLESS = ["-c:v", "libx264rgb", "-qp", "0", "-preset", "ultrafast"]


class LosslessWriter:
    """Lossless Matroska writer: ``with LosslessWriter(path, fps) as w: w.write(frame)``.

    frame: (H, W, 3) uint8 BGR or (H, W) uint8 gray (stored as BGR); the size is taken
    from the first frame and every later frame must match it. use_ffmpeg: None = the system
    FFmpeg (libx264rgb, qp 0) when installed, else OpenCV's FFV1; True / False forces it.
    """

    def __init__(self, path: Path, fps: float, use_ffmpeg: bool | None = None) -> None:
        self.path = path
        self.fps = fps
        self.count = 0
        self.use_ffmpeg = shutil.which("ffmpeg") is not None if use_ffmpeg is None else use_ffmpeg
        self._writer: cv2.VideoWriter | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._size: tuple[int, int] | None = None

    def _open(self, size: tuple[int, int]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._size = size
        if self.use_ffmpeg:
            cmd = ["ffmpeg", "-y", "-hide_banner", "-loglevel", "error", "-f", "rawvideo"]
            cmd += ["-pix_fmt", "bgr24", "-s", f"{size[0]}x{size[1]}", "-r", f"{self.fps:g}"]
            cmd += ["-i", "-", *X264_RGB_LOSSLESS, str(self.path)]
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
            return
        fourcc = cv2.VideoWriter.fourcc(*"FFV1")
        self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, size, True)
        if not self._writer.isOpened():
            raise VideoFileError(f"cannot open an FFV1 writer for {self.path}")

    def write(self, frame: NDArray[np.uint8]) -> None:
        bgr = frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        size = (bgr.shape[1], bgr.shape[0])
        if self._size is None:
            self._open(size)
        elif size != self._size:
            raise VideoFileError(f"frame size {size} differs from the first frame's {self._size}")
        data = np.ascontiguousarray(bgr)
        if self._proc is not None:
            stdin: IO[bytes] | None = self._proc.stdin
            assert stdin is not None
            try:
                stdin.write(data.tobytes())
            except BrokenPipeError as exc:
                raise VideoFileError(f"ffmpeg stopped writing {self.path}") from exc
        elif self._writer is not None:
            self._writer.write(data)
        self.count += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self._proc is not None:
            proc, self._proc = self._proc, None
            assert proc.stdin is not None
            proc.stdin.close()
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            if proc.wait() != 0:
                raise VideoFileError(f"ffmpeg failed writing {self.path}: {err.strip()[-300:]}")

    def __enter__(self) -> LosslessWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


#: container suffix -> OpenCV fourcc of :class:`VideoSink`
FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "XVID"}


class VideoSink:
    """Writes frames to ``path`` (fourcc by suffix, :data:`FOURCC`; mp4v otherwise).

    Opened on the first frame (its size is the video's); gray frames are stored as BGR and
    frames of another size are resized to the first one. Raises VideoFileError when the
    file cannot be opened for writing.
    """

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self.count = 0
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None

    def write(self, image: NDArray[np.uint8]) -> None:
        """image: (H, W, 3) uint8 BGR or (H, W) uint8 gray."""
        bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
        size = (int(bgr.shape[1]), int(bgr.shape[0]))
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fourcc = cv2.VideoWriter.fourcc(*FOURCC.get(self.path.suffix.lower(), "mp4v"))
            writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, size)
            if not writer.isOpened():
                raise VideoFileError(f"cannot write video: {self.path}")
            self._writer, self._size = writer, size
        if size != self._size:
            assert self._size is not None
            bgr = cv2.resize(bgr, self._size, interpolation=cv2.INTER_AREA)
        self._writer.write(bgr)
        self.count += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> VideoSink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def read_frames(path: Path, max_frames: int | None = None) -> Iterator[NDArray[np.uint8]]:
    """Yield the frames of a video file as (H, W, 3) uint8 BGR, at most ``max_frames``.

    Raises VideoFileError when the file cannot be opened."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoFileError(f"cannot open {path}")
    try:
        n = 0
        while max_frames is None or n < max_frames:
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            n += 1
            yield np.asarray(frame, dtype=np.uint8)
    finally:
        cap.release()


def probe(path: Path) -> tuple[int, int, float, int]:
    """(width, height, fps, frame count as reported by the container) of a video file.

    A missing, zero or non-finite frame rate reads as 25 fps; the count may be 0 (unknown)
    or wrong (containers misreport it)."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoFileError(f"cannot open {path}")
    try:
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        n = max(0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
    finally:
        cap.release()
    if not math.isfinite(fps) or fps <= 0.0:
        fps = 25.0
    return w, h, fps, n
