"""Stabilizer.export_state / restore_state: a restored engine continues exactly as the
original (same warps, lock, reference), through JSON, and refuses foreign states."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.camera_model import MAX_GYRO_DELAY_S
from service.engine import Stabilizer
from service.engine.config import EngineConfig, Method
from service.engine.inertial import KEEP_MARGIN_S
from service.engine.state import STATE_VERSION, StateError, decode_attrs, encode_attrs
from service.evaluation.stress import camera_config
from service.gyro.imu import DropReason, ImuBatch
from service.sim import SceneConfig, SyntheticClip
from tests.fixtures import texture_poor_scene

W, H = 320, 240


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=60, seed=3, n_cars=6))


@pytest.mark.parametrize(
    "config",
    [EngineConfig(), EngineConfig.model_validate({"border": "keep"})],
    ids=["default", "keep-border"],
)
def test_restored_engine_continues_identically(clip: SyntheticClip, config: EngineConfig) -> None:
    original = Stabilizer(config)
    for i in range(30):
        original.process(clip.frame(i))
    state = json.loads(json.dumps(original.export_state()))  # crosses a process as JSON
    restored = Stabilizer()
    restored.restore_state(state)
    assert restored.reference_index == original.reference_index
    assert restored.lock == original.lock
    assert restored.config == original.config
    for i in range(30, 60):
        a = original.process(clip.frame(i), render=False)
        b = restored.process(clip.frame(i), render=False)
        assert a.index == b.index
        assert a.lock == b.lock
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-6)
    assert restored.counters == original.counters


def test_a_texture_poor_feed_restores_without_its_ecc_templates() -> None:
    """Ground the direct (ECC) fallback registers: its templates (steepest-descent images,
    6 MB at 576 px) are a cache, left out of the state and rebuilt by the restored
    engine, which continues exactly as the original."""
    cfg = texture_poor_scene(16, 3.0)
    textureless = SyntheticClip(cfg)
    original = Stabilizer()
    for i in range(8):
        assert original.process(textureless.frame(i), render=False).estimator in ("direct", "none")
    text = json.dumps(original.export_state())
    assert len(text) < 2_000_000, len(text)  # the templates alone would be 8 MB in base64
    restored = Stabilizer()
    restored.restore_state(json.loads(text))
    for i in range(8, 16):
        a = original.process(textureless.frame(i), render=False)
        b = restored.process(textureless.frame(i), render=False)
        assert a.estimator == b.estimator == "direct"
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-6)


def test_restore_keeps_the_reference_view(clip: SyntheticClip) -> None:
    """After a restore the output still registers to the original reference (frame 0)."""
    original = Stabilizer()
    for i in range(20):
        original.process(clip.frame(i), render=False)
    restored = Stabilizer()
    restored.restore_state(original.export_state())
    res = restored.process(clip.frame(20), render=False)
    assert not res.reference_reset
    assert restored.reference_index == 0


def test_foreign_or_malformed_states_are_refused() -> None:
    engine = Stabilizer()
    with pytest.raises(StateError):
        engine.restore_state({"version": 99, "attrs": {}})
    old = Stabilizer().export_state() | {"version": STATE_VERSION - 1}
    with pytest.raises(StateError):  # an older layout (e.g. without a newer counter)
        engine.restore_state(old)
    with pytest.raises(StateError):
        engine.restore_state(
            {"version": STATE_VERSION, "attrs": {"x": {"$o": "os:system", "id": 0, "v": {}}}}
        )
    with pytest.raises(StateError):
        engine.restore_state({"version": STATE_VERSION, "attrs": {"x": {"$fn": "os:system"}}})
    with pytest.raises(StateError):
        engine.restore_state({"version": STATE_VERSION, "attrs": {}})  # no config
    assert engine.reference_index == -1


def test_a_counter_added_since_the_export_restores_at_its_default(clip: SyntheticClip) -> None:
    """A state of this version exported before a defaulted dataclass field existed (a
    new counter) restores with the field's default; everything else as exported."""
    original = Stabilizer()
    for i in range(5):
        original.process(clip.frame(i), render=False)
    state = json.loads(json.dumps(original.export_state()))

    def drop(node: object) -> int:  # remove the field from every Counters in the tree
        dropped = 0
        if isinstance(node, dict):
            if str(node.get("$o", "")).endswith(":Counters"):
                dropped += node["v"].pop("calibration_deferred", None) is not None
            dropped += sum(drop(x) for x in node.values())
        elif isinstance(node, list):
            dropped += sum(drop(x) for x in node)
        return dropped

    assert drop(state) == 1
    restored = Stabilizer()
    restored.restore_state(state)
    assert restored.counters.calibration_deferred == 0
    assert restored.counters == original.counters


def test_the_state_exports_after_the_pose_free_registration_ran(clip: SyntheticClip) -> None:
    """The re-acquisition start (ORB against the reference) leaves only plain values in the
    engine (its reference descriptors), so a state taken after it still exports."""
    original = Stabilizer()
    for i in range(10):
        original.process(clip.frame(i), render=False)
    prep = original.prepare(clip.frame(10))
    assert original._reg.global_guess(prep.features) is not None
    state = json.loads(json.dumps(original.export_state()))
    restored = Stabilizer()
    restored.restore_state(state)
    for i in range(10, 20):
        a = original.process(clip.frame(i), render=False)
        b = restored.process(clip.frame(i), render=False)
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-6)


def test_an_imu_feed_restores_and_continues_identically() -> None:
    """A gyro feed's state (orientation chain, row maps, the calibration EKF with its
    sampling generator, the buffered samples) crosses a process as JSON: the restored
    engine goes on with the same warps and the same calibration, fed the same samples."""
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=180, n_frames=40, seed=1))
    log = clip.imu()
    config = EngineConfig(method=Method.COMBI_PER_GYRO, camera=camera_config(clip.calibration))

    def samples(i: int) -> ImuBatch:  # what the feed's IMU key brings before frame i
        t = clip.frame_time(i)
        k = (log.t <= t + 0.05) & (log.t > (t - 0.04 + 0.05 if i else -1.0))
        return ImuBatch(log.t[k], log.gyro[k], log.accel[k])

    original = Stabilizer(config)
    for i in range(20):
        original.add_imu(samples(i))
        original.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    state = json.loads(json.dumps(original.export_state()))
    restored = Stabilizer()
    restored.restore_state(state)
    for i in range(20, 40):
        for engine in (original, restored):
            engine.add_imu(samples(i))
        a = original.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        b = restored.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        assert a.lock == b.lock and a.index == b.index
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-9)
        assert a.calibration is not None and b.calibration is not None
        assert b.calibration.updates == a.calibration.updates
        assert b.calibration.camera == a.calibration.camera
    assert restored.counters == original.counters
    assert original.counters.imu_frames == 40


def test_an_imu_feed_exports_only_the_samples_a_later_frame_can_read() -> None:
    """The buffer keeps 10 s of samples (late frames), the state only those from the last
    frame's row 0 under the largest allowed gyro delay, less a margin: the restored engine
    still goes on exactly as the original, which keeps all of its own."""
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=180, n_frames=100, seed=4))
    log = clip.imu()
    config = EngineConfig(method=Method.COMBI_PER_GYRO, camera=camera_config(clip.calibration))
    original = Stabilizer(config)
    original.add_imu(ImuBatch(log.t, log.gyro, log.accel))
    for i in range(80):
        original.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    held = original.imu.span if original.imu is not None else None
    restored = Stabilizer()
    restored.restore_state(json.loads(json.dumps(original.export_state())))
    assert original.imu is not None and original.imu.span == held  # the original is unchanged
    assert restored.imu is not None and restored.imu.span is not None and held is not None
    start = clip.frame_time(79) - MAX_GYRO_DELAY_S - KEEP_MARGIN_S
    step = float(np.diff(log.t).max())
    assert held[0] < start - 0.5  # the clip is long enough for the trim to matter
    assert start - step <= restored.imu.span[0] <= start
    assert restored.imu.span[1] == held[1]
    for i in range(80, 100):
        a = original.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        b = restored.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        assert a.lock == b.lock
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-9)
        assert a.calibration is not None and b.calibration is not None
        assert b.calibration.camera == a.calibration.camera
    assert restored.counters == original.counters


def test_samples_no_later_frame_can_read_are_refused_as_late() -> None:
    """After a frame, samples older than the earliest time a later frame can ask for (the
    state's trim point) are refused and counted as late; younger ones, even behind the
    newest held, are merged. Before, only samples beyond the 10 s retention were late."""
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=180, n_frames=100, seed=4))
    log = clip.imu()
    config = EngineConfig(method=Method.COMBI_PER_GYRO, camera=camera_config(clip.calibration))
    stab = Stabilizer(config)
    keep = (log.t < 1.2) | (log.t > 1.8)  # a hole of 0.6 s, filled late below
    stab.add_imu(ImuBatch(log.t[keep], log.gyro[keep], log.accel[keep]))
    for i in range(100):
        stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    start = clip.frame_time(99) - MAX_GYRO_DELAY_S - KEEP_MARGIN_S
    assert 1.2 < start < 1.8  # the hole straddles what later frames can still read
    hole = ~keep
    report = stab.add_imu(ImuBatch(log.t[hole], log.gyro[hole], log.accel[hole]))
    early = int((log.t[hole] <= start).sum())
    assert early > 0 and report.dropped[DropReason.LATE] == early
    assert report.accepted == int(hole.sum()) - early and report.reordered == report.accepted


LIVE_METHODS = [m for m in Method if m is not Method.GYRO_REGRESSION]


@pytest.mark.parametrize("method", LIVE_METHODS, ids=[m.value for m in LIVE_METHODS])
def test_every_live_setting_of_an_imu_feed_restores(method: Method) -> None:
    """Every setting a live feed can run, on a rolling-shutter IMU feed (2D settings with
    the gyro's rows, the gyro settings with their smoothers): exported through JSON,
    restored, the same warps."""
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=180, n_frames=20, seed=2))
    log = clip.imu()
    cam = camera_config(clip.calibration, gyro=True)
    original = Stabilizer(EngineConfig(method=method, camera=cam))
    original.add_imu(ImuBatch(log.t, log.gyro, log.accel))
    for i in range(12):
        original.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    restored = Stabilizer()
    restored.restore_state(json.loads(json.dumps(original.export_state())))
    for i in range(12, 20):
        a = original.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        b = restored.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        assert a.lock == b.lock
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-9)


def test_a_regkal_feed_exports_before_its_first_measurement(clip: SyntheticClip) -> None:
    """RegKal on its reference frame (a new feed, or right after a reference reset): its
    Kalman filter has no measurement yet, and filterpy keeps ``z`` as an array of None;
    the state still hands over."""
    original = Stabilizer(EngineConfig(method=Method.REGKAL_PER))
    original.process(clip.frame(0), render=False)
    restored = Stabilizer()
    restored.restore_state(json.loads(json.dumps(original.export_state())))
    for i in range(1, 12):
        a = original.process(clip.frame(i), render=False)
        b = restored.process(clip.frame(i), render=False)
        assert a.lock == b.lock
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-9)


def test_rotations_and_generators_round_trip_and_bad_ones_are_refused() -> None:
    rot = Rotation.from_rotvec([[0.1, 0.2, 0.3], [0.0, -0.4, 0.05]])
    gen = np.random.default_rng(7)
    gen.random(3)
    nones = np.full((3, 1), None, dtype=object)
    values = {"r": rot, "one": rot[0], "g": gen, "z": nones}
    out = decode_attrs(json.loads(json.dumps(encode_attrs(values))))
    assert out["z"].dtype == object and out["z"].shape == (3, 1)
    assert all(x is None for x in out["z"].flat)
    with pytest.raises(StateError):
        encode_attrs({"z": np.array([None, 1.0], dtype=object)})
    np.testing.assert_allclose(out["r"].as_quat(), rot.as_quat())
    assert out["one"].single and np.allclose(out["one"].as_quat(), rot[0].as_quat())
    assert out["g"].random() == gen.random()
    with pytest.raises(StateError):
        encode_attrs({"g": np.random.Generator(np.random.MT19937(1))})
    bad_rot = {"$rot": encode_attrs({"q": np.zeros(3)})["attrs"]["q"], "single": True}
    bad_rng = {"$rng": {"$d": [["bit_generator", "MT19937"]]}}
    too_many = {"$nones": [10**6, 10**6]}
    scalar_rot = {"$rot": 1.0, "single": False}
    zero_rot = {"$rot": encode_attrs({"q": np.zeros(4)})["attrs"]["q"], "single": True}
    pcg = {"$d": [["state", -1], ["inc", 2**200]]}
    bad_state = {"$rng": {"$d": [["bit_generator", "PCG64"], ["state", pcg]]}}
    for node in (bad_rot, bad_rng, too_many, scalar_rot, zero_rot, bad_state):
        with pytest.raises(StateError):
            decode_attrs({"version": STATE_VERSION, "attrs": {"x": node}})
