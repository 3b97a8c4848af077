"""The measurement path on a synthetic clip with a perfect and a null 'method'."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.evaluation.clips import Source
from service.evaluation.ecc import EccResidualEstimator
from service.evaluation.meter import MethodMeter
from service.quality import registration_error
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H, N = 384, 216, 30


@pytest.fixture(scope="module")
def source() -> Source:
    clip = SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=N, seed=7))
    return Source("t", "synthetic", W, H, 25.0, N, clip=clip, reference=clip.frame(0))


def feed(source: Source, meter: MethodMeter, perfect: bool) -> None:
    for i, frame in enumerate(source.frames()):
        truth = source.ground_truth(i)
        assert truth is not None
        warp = truth if perfect else np.eye(3)
        out = np.asarray(cv2.warpPerspective(frame, warp, (W, H), flags=cv2.INTER_LINEAR), np.uint8)
        meter.add(i, frame, out, warp if meter.known_warps else None)


def test_perfect_registration_exact_and_estimated(source: Source) -> None:
    ref = source.clean_reference
    assert ref is not None
    exact = MethodMeter(source, known_warps=True, ecc=EccResidualEstimator(ref), ecc_stride=2)
    feed(source, exact, perfect=True)
    r = exact.result()
    assert r["registration"]["source"] == "exact"
    assert r["registration"]["mean_px"] == pytest.approx(0.0, abs=1e-9)
    assert r["ecc_disagreement"]["mean_px"] < 0.3
    assert r["cropping_ratio"] != 1.0 and r["warp_source_liu"] == "exact"

    blind = MethodMeter(source, known_warps=False, ecc=EccResidualEstimator(ref), ecc_stride=2)
    feed(source, blind, perfect=True)
    b = blind.result()
    assert b["registration"]["source"] == "ecc"
    assert b["registration"]["mean_px"] < 0.3
    assert b["registration"]["n"] == N // 2
    assert b["fd"] < 0.5  # a registered output barely moves against its first frame
    assert b["warp_source_liu"] == "estimated"


def test_raw_input_error_is_the_ground_truth_motion(source: Source) -> None:
    m = MethodMeter(source, known_warps=True)
    feed(source, m, perfect=False)
    r = m.result()
    truths = source.ground_truths(N)
    want = registration_error([np.eye(3)] * N, truths, (W, H), 25.0)
    assert r["registration"]["mean_px"] == pytest.approx(want.mean_px)
    assert r["registration"]["mean_px"] > 2.0
    assert r["cropping_ratio"] == 1.0 and r["distortion"] == 1.0
    assert r["frames"] == N and np.isfinite(r["mpvd"]) and np.isfinite(r["itf_db"])
