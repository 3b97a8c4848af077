"""Fixtures of the offline stabilizer's tests: small synthetic handheld clips with ground
truth (procedural texture, deterministic seeds), analysed once per session."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from service.emd import Analysis, EmdConfig, EmdStabilizer, Plan
from service.emd.synthetic import ShakeSpec, ShakyClip, procedural_texture


@dataclass
class Analysed:
    clip: ShakyClip
    frames: list[NDArray[np.uint8]]
    analysis: Analysis
    plan: Plan


@pytest.fixture(scope="session")
def texture() -> NDArray[np.uint8]:
    return procedural_texture(1100, 520, seed=1)


@pytest.fixture(scope="session")
def shaky(texture: NDArray[np.uint8]) -> Analysed:
    """480x270, 72 frames: pan 1.5 px/frame, sway 15 px, jitter 5 px and 0.4 deg RMS."""
    spec = ShakeSpec(width=480, height=270, n_frames=72, pan=1.5, sway=15.0, jitter=5.0,
                     jitter_deg=0.4, seed=2)  # fmt: skip
    clip = ShakyClip(spec, texture)
    frames = [clip.frame(t) for t in range(spec.n_frames)]
    stab = EmdStabilizer(EmdConfig())
    analysis = stab.analyse(lambda: iter(frames))
    return Analysed(clip, frames, analysis, stab.plan(analysis))
