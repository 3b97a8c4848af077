"""Scoring against the decoded content (``service.evaluation.stress``): the codec's own
displacement is measured, and a compressed clip's engines are scored both against the
ground truth and against where the decoded frame shows the ground."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine import Method
from service.engine.warps import apply_matrix
from service.evaluation.clips import Source
from service.evaluation.stress import codec_displacement, score_clip
from service.quality.registration import grid_points
from service.sim import SceneConfig, SyntheticClip


def _source(cfg: SceneConfig) -> Source:
    clip = SyntheticClip(cfg)
    return Source("clip", "synthetic", cfg.width, cfg.height, cfg.fps, cfg.n_frames, clip=clip)


def test_codec_displacement_recovers_a_known_subpixel_homography() -> None:
    clean = SyntheticClip(SceneConfig.calm(width=640, height=360, n_frames=2, seed=4)).frame(0)
    h, w = clean.shape[:2]
    moved = np.array([[1.0008, 0.0006, 0.62], [-0.0005, 0.9995, -0.37], [2e-7, -1e-7, 1.0]])
    # the decoded frame shows at moved(p) what the clean frame shows at p
    decoded = np.asarray(cv2.warpPerspective(clean, moved, (w, h)), dtype=np.uint8)
    d = codec_displacement(clean, decoded)
    assert d is not None
    pts = grid_points(w, h)
    err = np.linalg.norm(apply_matrix(d, pts) - apply_matrix(moved, pts), axis=1)
    assert err.max() <= 0.05, err.max()  # the shift itself is 0.6-0.9 px over the grid
    same = codec_displacement(clean, clean)
    assert same is not None
    assert np.abs(apply_matrix(same, pts) - pts).max() <= 1e-3


def test_codec_displacement_rejects_mismatched_frames() -> None:
    with pytest.raises(ValueError, match="differ in size"):
        codec_displacement(np.zeros((20, 30), np.uint8), np.zeros((20, 31), np.uint8))
    with pytest.raises(ValueError, match="scale"):
        codec_displacement(np.zeros((20, 30), np.uint8), np.zeros((20, 30), np.uint8), 0.0)


def test_a_compressed_clip_is_scored_against_its_decoded_content_too() -> None:
    """On a dark, noisy clip at crf 34 the decoded content sits off its true place; the
    engine follows the content, so its error against the content is the smaller one. An
    uncompressed clip scores the same on both."""
    base = {"width": 512, "height": 288, "n_frames": 40, "seed": 6, "n_cars": 8}
    coded = SceneConfig.low_light(**base, h264_crf=34.0, exposure_s=0.0)
    (score,) = score_clip(_source(coded), (Method.COMBI_PER,))
    assert score.codec_px >= 0.1, score  # the codec moved the content
    assert score.codec_fallbacks == 0
    assert score.content_mean_px < score.mean_px - 0.05, score
    assert score.content_jitter_rms_px < score.jitter_rms_px, score

    (plain,) = score_clip(_source(SceneConfig.calm(**base)), (Method.COMBI_PER,))
    assert plain.codec_px == 0.0
    assert plain.content_mean_px == plain.mean_px
    assert plain.content_jitter_rms_px == plain.jitter_rms_px
