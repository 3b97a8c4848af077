"""Shared test fixtures.

- ``shared_dir``: the read-only shared materials directory (env ``STILLPOINT_SHARED``, else
  ``<repo root>/../shared``); tests using it skip cleanly when it is missing.
- ``media_dir`` / ``aerial_dir``: its ``media/`` and ``aerial/`` subfolders (skip when absent).
- ``small_scene`` / ``small_clip``: a small deterministic synthetic ground-truth clip
  (320x180, 120 frames, calm preset with cars), built once per session.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from service.sim.synthetic import SceneConfig, SyntheticClip

REPO_ROOT = Path(__file__).resolve().parent.parent


def find_shared_dir() -> Path | None:
    """The shared materials directory, or None when it does not exist."""
    env = os.environ.get("STILLPOINT_SHARED")
    path = Path(env) if env else REPO_ROOT.parent / "shared"
    return path if path.is_dir() else None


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
