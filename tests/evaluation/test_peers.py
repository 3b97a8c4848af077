"""Each peer on a small lossless clip: same frame count and size out, clear skip reasons."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from service.evaluation.peers import Deshake, Peer, PyVidStab, VidStabTwoPass
from service.media.video import LosslessWriter, probe, read_frames
from service.sim.synthetic import SceneConfig, SyntheticClip

N = 24


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    clip = SyntheticClip(SceneConfig.windy(width=320, height=180, n_frames=N, seed=2))
    path = tmp_path_factory.mktemp("peers") / "in.mkv"
    with LosslessWriter(path, 25.0) as w:
        for i in range(N):
            w.write(clip.frame(i))
    return path


@pytest.mark.parametrize("use_ffmpeg", [False, True], ids=["ffv1-opencv", "x264rgb-ffmpeg"])
def test_lossless_roundtrip(tmp_path: Path, use_ffmpeg: bool) -> None:
    if use_ffmpeg and shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg not installed")
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (36, 64, 3), dtype=np.uint8) for _ in range(3)]
    with LosslessWriter(tmp_path / "x.mkv", 25.0, use_ffmpeg=use_ffmpeg) as w:
        for f in frames:
            w.write(f)
    back = list(read_frames(tmp_path / "x.mkv"))
    assert len(back) == 3
    assert all(np.array_equal(a, b) for a, b in zip(frames, back, strict=True))
    assert probe(tmp_path / "x.mkv")[:2] == (64, 36)


@pytest.mark.parametrize(
    "peer",
    [VidStabTwoPass(), VidStabTwoPass(tripod=True), Deshake(), PyVidStab()],
    ids=lambda p: p.name,
)
def test_peer_writes_every_frame(peer: Peer, clip_file: Path, tmp_path: Path) -> None:
    why = peer.unavailable_reason()
    if why is not None:
        pytest.skip(why)
    out = tmp_path / f"{peer.name}.mkv"
    run = peer.run(clip_file, out, N)
    frames = list(read_frames(out))
    assert len(frames) == N
    assert frames[0].shape == (180, 320, 3)
    assert run.cost.wall > 0 and run.cost.cpu > 0 and run.passes in (1, 2)
    assert run.lookahead_frames == peer.lookahead_frames(N)


def test_ffmpeg_peers_say_what_is_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", "/nonexistent")
    reason = VidStabTwoPass(filters=set()).unavailable_reason()
    assert reason is not None and "ffmpeg" in reason
    assert Deshake().unavailable_reason() is not None
