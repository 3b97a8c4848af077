"""Determinism: the same input gives bit-identical warps and outputs, whatever the OpenCV
thread count and whether the stages run sequentially or pipelined on threads."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from service.engine import BorderMode, EngineConfig, Method, PipelinedStabilizer, Stabilizer
from service.sim.synthetic import SceneConfig, SyntheticClip


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    clip = SyntheticClip(SceneConfig.windy(width=480, height=270, n_frames=60, seed=8))
    return [clip.frame(i) for i in range(len(clip))]


@pytest.fixture
def threads() -> Iterator[None]:
    before = cv2.getNumThreads()
    yield
    cv2.setNumThreads(before)


def outputs(frames: list[np.ndarray], cfg: EngineConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    stab = Stabilizer(cfg)
    out = []
    for f in frames:
        res = stab.process(f)
        assert res.output is not None
        out.append((res.warp, res.output))
    return out


@pytest.mark.parametrize("method", [Method.COMBI_PER, Method.COMBI_RIG, Method.REGKAL_PER])
def test_same_input_same_output(frames: list[np.ndarray], method: Method, threads: None) -> None:
    cfg = EngineConfig(method=method, border=BorderMode.KEEP)
    cv2.setNumThreads(1)
    a = outputs(frames, cfg)
    cv2.setNumThreads(2)
    b = outputs(frames, cfg)
    for (wa, oa), (wb, ob) in zip(a, b, strict=True):
        assert np.array_equal(wa, wb)
        assert np.array_equal(oa, ob)


def test_pipelined_equals_sequential(frames: list[np.ndarray]) -> None:
    cfg = EngineConfig(border=BorderMode.KEEP)
    stab = Stabilizer(cfg)
    stab_frames = [*frames[:30], np.zeros_like(frames[0]), *frames[30:]]
    with PipelinedStabilizer(stab) as pipe:
        got = [(f, r) for f, r in pipe.run(stab_frames)]
    assert [r.index for _, r in got] == list(range(len(stab_frames)))
    assert all(f is g for f, (g, _) in zip(stab_frames, got, strict=True))
    ref = Stabilizer(cfg)
    for f, (_, r) in zip(stab_frames, got, strict=True):
        e = ref.process(f)
        assert np.array_equal(e.warp, r.warp)
        assert r.output is not None and e.output is not None
        assert np.array_equal(e.output, r.output)
