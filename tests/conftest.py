"""Shared test fixtures.

- ``shared_dir``: the read-only shared materials directory (env ``STILLPOINT_SHARED``, else
  ``<repo root>/../shared``); tests using it skip cleanly when it is missing.
- ``media_dir`` / ``aerial_dir``: its ``media/`` and ``aerial/`` subfolders (skip when absent).
- ``small_scene`` / ``small_clip``: a small deterministic synthetic ground-truth clip
  (320x180, 120 frames, calm preset with cars), built once per session.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from service.media.shared import find_shared_dir
from service.sim.synthetic import SceneConfig, SyntheticClip

pytest_plugins = ["tests.fixtures"]


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    path = find_shared_dir()
    if path is None:
        pytest.skip(
            "shared materials not found (set STILLPOINT_SHARED or put shared/ beside the repo)"
        )
    return path


@pytest.fixture(scope="session")
def media_dir(shared_dir: Path) -> Path:
    path = shared_dir / "media"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


@pytest.fixture(scope="session")
def aerial_dir(shared_dir: Path) -> Path:
    path = shared_dir / "aerial"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


@pytest.fixture(scope="session")
def small_scene() -> SceneConfig:
    return SceneConfig.calm(width=320, height=180, n_frames=120, seed=3, n_cars=12)


@pytest.fixture(scope="session")
def small_clip(small_scene: SceneConfig) -> SyntheticClip:
    return SyntheticClip(small_scene)
