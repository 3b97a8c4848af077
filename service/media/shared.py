"""Where the real camera clips and orthophotos live: the shared materials folder.

Read-only material beside the checkout (``../shared``: ``media/`` clips, ``aerial/``
orthophotos, see their SOURCES.md), never copied into the repository. Everything that
uses them (evaluation, benchmarks, tests) finds the folder here and skips cleanly when it
is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from service.arrays import U8

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_ENV = "STILLPOINT_SHARED"


def find_shared_dir(explicit: Path | None = None) -> Path | None:
    """``explicit``, else env ``STILLPOINT_SHARED``, else ``<repo root>/../shared``;
    None when that folder does not exist."""
    if explicit is not None:
        return explicit if explicit.is_dir() else None
    env = os.environ.get(SHARED_ENV)
    path = Path(env) if env else REPO_ROOT.parent / "shared"
    return path if path.is_dir() else None


def load_texture(path: Path) -> U8:
    """An orthophoto as (h, w, 3) uint8 BGR, EXIF orientation ignored (pinned convention).

    Raises FileNotFoundError when it cannot be read."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise FileNotFoundError(f"cannot read texture {path}")
    return np.asarray(img, dtype=np.uint8)
