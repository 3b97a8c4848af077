"""/metrics of an IMU feed: message and sample counters, rejections by reason, whether the
gyro is in use, and the online calibration's estimates with their standard deviations."""

from __future__ import annotations

from typing import cast

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from service.api.metrics import FeedStatsCollector
from service.api.protocols import FeedService
from service.feeds.models import FeedSpec, FeedStats, ImuStats
from service.transport import CalibrationReport, CalibrationStdReport

CAL = CalibrationReport(
    f_px=1108.5,
    cx_px=639.5,
    cy_px=359.5,
    readout_s=0.0301,
    delay_s=0.0042,
    gyro_bias=(0.01, -0.02, 0.003),
    cam_from_gyro=(0.0, 0.0, 0.0436194, 0.9990482),
    std=CalibrationStdReport(
        f_px=2.5,
        cx_px=1.0,
        cy_px=1.5,
        readout_s=2e-4,
        delay_s=1e-4,
        gyro_bias=(1e-3, 1e-3, 2e-3),
        rot_deg=(0.1, 0.2, 0.3),
    ),
    updates=40,
    frozen=False,
    gyro_noise=4.1e-3,
)


class _Manager:
    def __init__(self, stats: list[FeedStats]) -> None:
        self._stats = {s.id: s for s in stats}

    def list(self) -> list[FeedSpec]:
        return [FeedSpec(id=i) for i in self._stats]

    def stats(self, feed_id: str) -> FeedStats:
        return self._stats[feed_id]


def _scrape(stats: list[FeedStats]) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(FeedStatsCollector(cast(FeedService, _Manager(stats))))
    out: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for family in text_string_to_metric_families(generate_latest(registry).decode()):
        for sample in family.samples:
            out.setdefault(sample.name, {})[tuple(sorted(sample.labels.items()))] = sample.value
    return out


def test_imu_feed_metrics() -> None:
    imu = ImuStats(
        key="stillpoint/cam/imu",
        batches_received=120,
        samples_received=1920,
        batches_rejected=3,
        rejected={"non_finite": 2, "bad_count": 1},
        samples_dropped={"late": 4, "duplicate": 0},
        in_use=True,
        lag_s=-0.04,
        calibration=CAL,
    )
    got = _scrape([FeedStats(id="cam", imu=imu), FeedStats(id="plain")])
    assert got["stillpoint_feed_imu_batches_received_total"] == {(("feed", "cam"),): 120.0}
    assert got["stillpoint_feed_imu_samples_received_total"] == {(("feed", "cam"),): 1920.0}
    rejected = got["stillpoint_feed_imu_rejected_total"]
    assert rejected == {
        (("feed", "cam"), ("reason", "bad_count")): 1.0,
        (("feed", "cam"), ("reason", "non_finite")): 2.0,
    }
    assert (
        got["stillpoint_feed_imu_samples_dropped_total"][(("feed", "cam"), ("reason", "late"))]
        == 4.0
    )
    assert got["stillpoint_feed_gyro_in_use"] == {(("feed", "cam"),): 1.0}
    assert got["stillpoint_feed_imu_lag_seconds"] == {(("feed", "cam"),): -0.04}
    est, std = got["stillpoint_feed_calibration"], got["stillpoint_feed_calibration_std"]

    def key(param: str) -> tuple[tuple[str, str], ...]:
        return (("feed", "cam"), ("param", param))

    assert est[key("delay_seconds")] == 0.0042 and std[key("delay_seconds")] == 1e-4
    assert est[key("readout_seconds")] == 0.0301 and std[key("readout_seconds")] == 2e-4
    assert est[key("f_px")] == 1108.5 and std[key("f_px")] == 2.5
    assert est[key("gyro_bias_y_rad_s")] == -0.02 and std[key("gyro_bias_z_rad_s")] == 2e-3
    assert est[key("cam_from_gyro_qw")] == 0.9990482
    assert std[key("cam_from_gyro_rot_z_deg")] == 0.3
    assert est[key("gyro_noise_rad_s_sqrt_hz")] == 4.1e-3
    assert key("gyro_noise_rad_s_sqrt_hz") not in std
    # a feed without IMU exposes none of it
    for name in ("stillpoint_feed_gyro_in_use", "stillpoint_feed_calibration"):
        assert all(("feed", "plain") not in labels for labels in got[name])
