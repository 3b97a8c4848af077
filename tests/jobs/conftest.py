"""Fixtures of the batch-job tests: a recordings folder holding a small synthetic shaky clip
(written once per session), a corrupt clip, and job managers on temporary folders."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.emd.synthetic import ShakeSpec, ShakyClip, procedural_texture
from service.jobs import JobManager, JobsConfig, JsonJobStore
from service.jobs.manager import Isolation

CLIP = "flight/shaky.avi"
CORRUPT = "broken.mp4"
CLIP_FRAMES = 36


def write_clip(path: Path, n: int = CLIP_FRAMES, size: tuple[int, int] = (256, 144)) -> None:
    """A synthetic handheld clip (procedural texture, pan + sway + jitter), MJPEG AVI."""
    spec = ShakeSpec(width=size[0], height=size[1], n_frames=n, pan=1.0, sway=8.0, jitter=3.0,
                     jitter_deg=0.3, seed=4)  # fmt: skip
    clip = ShakyClip(spec, procedural_texture(size[0] * 2, size[1] * 2, seed=3))
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, size)
    assert writer.isOpened()
    for t in range(n):
        writer.write(clip.frame(t))
    writer.release()


@pytest.fixture(scope="session")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("recordings")
    write_clip(root / CLIP)
    rng = np.random.default_rng(0)
    (root / CORRUPT).write_bytes(b"\x00\x00\x00\x18ftypmp42" + rng.bytes(4000))
    (root / "notes.txt").write_text("not a clip")
    return root


MakeManager = Callable[..., JobManager]


@pytest.fixture
def make_manager(tmp_path: Path, recordings: Path) -> Iterator[MakeManager]:
    """``make_manager(isolation="thread", start=True, **config)``: a manager on this test's
    results folder (a second call opens the same folder: a restarted service)."""
    made: list[JobManager] = []

    def make(isolation: Isolation = "thread", start: bool = True, **kw: object) -> JobManager:
        results = tmp_path / "results"
        cfg = JobsConfig(
            results_dir=results,
            recordings_dir=recordings,
            isolation=isolation,
            **kw,  # type: ignore[arg-type]
        )
        manager = JobManager(JsonJobStore(results / "jobs.json"), cfg)
        if start:
            manager.start()
        made.append(manager)
        return manager

    yield make
    for m in made:
        m.close(timeout=20.0)
