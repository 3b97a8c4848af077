"""Every client-named path stays inside the recordings folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.jobs import JobInputMissingError, JobPathError
from service.jobs.paths import confine, safe_upload_name, upload_suffix


@pytest.fixture
def root(tmp_path: Path) -> Path:
    base = tmp_path / "rec"
    (base / "a" / "b").mkdir(parents=True)
    (base / "a" / "b" / "clip.mp4").write_bytes(b"x")
    (tmp_path / "secret.mp4").write_bytes(b"s")
    (base / "out.mp4").symlink_to(tmp_path / "secret.mp4")
    (base / "outdir").symlink_to(tmp_path)
    (base / "in.mp4").symlink_to(base / "a" / "b" / "clip.mp4")
    return base


def test_a_nested_clip_and_an_inner_symlink_are_accepted(root: Path) -> None:
    assert confine(root, "a/b/clip.mp4") == (root / "a/b/clip.mp4").resolve()
    assert confine(root, "./a//b/clip.mp4") == (root / "a/b/clip.mp4").resolve()
    assert confine(root, "in.mp4") == (root / "a/b/clip.mp4").resolve()


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("../secret.mp4", "'..'"),
        ("a/../../secret.mp4", "'..'"),
        ("/etc/passwd", "absolute"),
        ("out.mp4", "outside"),
        ("outdir/secret.mp4", "outside"),
        ("a/b/clip.mp4\x00.txt", "NUL"),
        ("a\\b\\clip.mp4", "'/'"),
        ("", "1 to"),
        ("x" * 2000, "1 to"),
        ("a/b", "not a regular file"),
    ],
)
def test_refused_names(root: Path, name: str, why: str) -> None:
    with pytest.raises(JobPathError, match=why):
        confine(root, name)


def test_a_missing_clip_is_not_found(root: Path) -> None:
    with pytest.raises(JobInputMissingError):
        confine(root, "a/nothing.mp4")


def test_upload_names_are_only_displayed() -> None:
    assert safe_upload_name("../../etc/x.mp4") == "x.mp4"
    assert safe_upload_name("C:\\videos\\y.avi") == "y.avi"
    assert safe_upload_name(None) == "upload"
    assert upload_suffix("clip.MP4") == ".mp4"
    assert upload_suffix("clip.mp4/../../x") == ".bin"
    assert upload_suffix("noext") == ".bin"
