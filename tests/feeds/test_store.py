"""Feed definitions: atomic state file and declarative feeds file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.engine.config import EngineConfig, Method
from service.feeds.models import FeedSpec
from service.feeds.store import FeedStoreError, JsonFileStore, load_feeds_file

SPECS = [
    FeedSpec(id="north", engine=EngineConfig(method=Method.RAW)),
    FeedSpec(id="south", input_key="cams/south/jpeg", output_prefix="out/south"),
]


def test_round_trip_and_no_temporary_left(tmp_path: Path) -> None:
    store = JsonFileStore(tmp_path / "sub" / "state.json")
    assert store.load() == []
    store.save(SPECS)
    store.save(SPECS[:1])
    store.save(SPECS)
    assert store.load() == SPECS
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["state.json"]
    assert json.loads((tmp_path / "sub" / "state.json").read_text())["version"] == 1


def test_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = JsonFileStore(tmp_path / "state.json")
    store.save(SPECS)

    def boom(*_args: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr("service.files.os.replace", boom)
    with pytest.raises(OSError, match="disk full"):
        store.save(SPECS[:1])
    assert store.load() == SPECS
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


@pytest.mark.parametrize(
    "data",
    [
        b"{not json",
        b'{"version": 9, "feeds": []}',
        b'"x"',
        b"[" * 100_000,
        bytes(range(256)) * 40,  # random bytes: not even UTF-8
        b"\xff\xfe{}",
    ],
)
def test_invalid_state_file_is_a_clear_one_line_error(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "state.json"
    path.write_bytes(data)
    with pytest.raises(FeedStoreError, match=str(path)) as info:
        JsonFileStore(path).load()
    assert "\n" not in str(info.value)


def test_one_invalid_feed_keeps_the_others_and_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    good = SPECS[0].model_dump(mode="json")
    bad = {"id": "broken", "engine": {"method": "warp-drive"}}
    path.write_text(json.dumps({"version": 1, "feeds": [good, bad, {"id": "BAD ID"}]}))
    store = JsonFileStore(path)
    assert store.load() == [SPECS[0]]
    assert len(store.invalid) == 2
    assert "'broken'" in store.invalid[0] and "engine.method" in store.invalid[0]
    assert all("\n" not in line for line in store.invalid)
    store.save([SPECS[0], SPECS[1]])  # the invalid entries are written back, not lost
    saved = json.loads(path.read_text())["feeds"]
    assert bad in saved and {"id": "BAD ID"} in saved
    store.save([SPECS[0], FeedSpec(id="broken")])  # a valid feed of that id replaces it
    saved = json.loads(path.read_text())["feeds"]
    assert bad not in saved and [f["id"] for f in saved].count("broken") == 1


def test_feeds_file_yaml_and_json(tmp_path: Path) -> None:
    yml = tmp_path / "feeds.yaml"
    yml.write_text(
        "feeds:\n"
        "  - id: north\n"
        "    engine: {method: raw}\n"
        "  - id: south\n"
        "    input_key: cams/south/jpeg\n"
        "    output_prefix: out/south\n"
    )
    assert load_feeds_file(yml) == SPECS
    js = tmp_path / "feeds.json"
    js.write_text(json.dumps([s.model_dump(mode="json") for s in SPECS]))
    assert load_feeds_file(js) == SPECS


def test_feeds_file_rejects_duplicates_and_unknown_fields(tmp_path: Path) -> None:
    path = tmp_path / "feeds.yaml"
    path.write_text("- id: a\n- id: a\n")
    with pytest.raises(FeedStoreError, match="twice"):
        load_feeds_file(path)
    path.write_text("- id: a\n  colour: red\n")
    with pytest.raises(FeedStoreError, match="invalid"):
        load_feeds_file(path)
