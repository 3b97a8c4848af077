"""The client command lines: ``python -m clients.publisher`` and ``python -m clients.recorder``,
in process and as real processes against a real FeedManager over loopback zenoh."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from clients import publisher, recorder
from service.engine.config import EngineConfig, Method
from service.feeds import FeedManager
from service.feeds.models import FeedSpec
from service.transport import Transport
from tests.fixtures import ROOT as REPO
from tests.fixtures import free_port


@pytest.fixture()
def manager(service_transport: Transport) -> Iterator[FeedManager]:
    with FeedManager(service_transport) as mgr:
        mgr.create(FeedSpec(id="demo", engine=EngineConfig(method=Method.STABKAL_RIG)))
        yield mgr


def test_publisher_cli_reports_a_missing_source(capsys: pytest.CaptureFixture[str]) -> None:
    assert publisher.main(["/nonexistent/video.mp4", "--connect", "tcp/127.0.0.1:1"]) == 1
    assert "cannot open" in capsys.readouterr().err


def test_publisher_cli_refuses_a_malformed_endpoint(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        publisher.main(["synthetic", "--connect", "nonsense"])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert "argument --connect: 'nonsense' is not a zenoh endpoint" in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["Bad!", "out.mp4"], "argument feed: 'Bad!' is not a feed id"),
        (["demo", "out.mp4", "--duration", "-1"], "argument --duration: must be positive"),
        (["demo", "out.mp4", "--max-frames", "0"], "argument --max-frames: must be positive"),
    ],
)
def test_recorder_cli_refuses_bad_arguments(
    capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    with pytest.raises(SystemExit) as exited:
        recorder.main(argv)
    assert exited.value.code == 2 and says in capsys.readouterr().err


def test_recorder_cli_that_records_nothing_says_so(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """No service at the endpoint (a peer does not fail to connect): the recording is
    empty, and the exit status and the message say so instead of a plain success."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = ["demo", str(tmp_path / "o.mp4"), "--duration", "0.5", "--connect", endpoint]
    assert recorder.main(argv) == 1
    out, err = capsys.readouterr()
    assert "recorded 0 frames" in out
    assert "nothing arrived on stillpoint/demo/stabilized" in err and endpoint in err, err


def test_clients_as_processes(manager: FeedManager, port: int, tmp_path: Path) -> None:
    """``python -m clients.publisher`` and ``python -m clients.recorder`` as real processes."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    connect = ["--connect", f"tcp/127.0.0.1:{port}"]
    out = tmp_path / "proc.mp4"
    rec = subprocess.Popen(
        [sys.executable, "-m", "clients.recorder", "demo", str(out), "--max-frames", "5",
         "--duration", "60", *connect],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    pub = subprocess.Popen(
        [sys.executable, "-m", "clients.publisher", "synthetic", "--size", "160x96",
         "--clip-frames", "20", "--fps", "30", "--loop", "--encoding", "i420", *connect],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        rec_out, rec_err = rec.communicate(timeout=90)
    finally:
        pub.send_signal(signal.SIGINT)
        pub_out, pub_err = pub.communicate(timeout=30)
    assert rec.returncode == 0, rec_err
    assert "recorded 5 frames" in rec_out
    assert pub.returncode == 0, pub_err
    assert pub_out.startswith("published ")
    assert out.stat().st_size > 0 and out.with_suffix(".csv").stat().st_size > 0
