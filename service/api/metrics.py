"""Prometheus exposition of the feeds' statistics.

A custom collector reads :meth:`FeedService.stats` for every feed at scrape time, so the
frame path pays nothing per frame. Each app gets its own registry (no global state);
process metrics (CPU seconds, RSS, open fds) come from prometheus-client's
``ProcessCollector`` on the same registry.
"""

from __future__ import annotations

from collections.abc import Iterator

from prometheus_client import CollectorRegistry, ProcessCollector
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector

from service import __version__
from service.api.protocols import CapacitySource, FeedService
from service.engine.result import LockState
from service.feeds.models import FeedNotFoundError, FeedState, FeedStats

PREFIX = "stillpoint"


class FeedStatsCollector(Collector):
    """Yields per-feed metric families from the manager's rolling stats."""

    def __init__(self, manager: FeedService) -> None:
        self._manager = manager

    def _snapshot(self) -> list[FeedStats]:
        stats: list[FeedStats] = []
        for spec in self._manager.list():
            try:
                stats.append(self._manager.stats(spec.id))
            except FeedNotFoundError:  # deleted between list() and stats()
                continue
        return stats

    def collect(self) -> Iterator[Metric]:
        stats = self._snapshot()
        yield InfoMetricFamily(f"{PREFIX}_build", "Stillpoint version", {"version": __version__})
        feeds = GaugeMetricFamily(f"{PREFIX}_feeds", "Number of configured feeds")
        feeds.add_metric([], len(stats))
        yield feeds

        def counter(name: str, doc: str) -> CounterMetricFamily:
            return CounterMetricFamily(f"{PREFIX}_feed_{name}", doc, labels=["feed"])

        def gauge(name: str, doc: str, extra: tuple[str, ...] = ()) -> GaugeMetricFamily:
            return GaugeMetricFamily(f"{PREFIX}_feed_{name}", doc, labels=["feed", *extra])

        received = counter("frames_received", "Frames received from zenoh")
        processed = counter("frames_processed", "Frames stabilized and published")
        dropped = counter("frames_dropped", "Stale frames replaced by newer ones (latest wins)")
        rejected = counter("frames_rejected", "Undecodable or invalid payloads")
        resets = counter("reference_resets", "Reference resets (on demand or after loss)")
        engine = CounterMetricFamily(
            f"{PREFIX}_feed_engine_events", "Engine counters by kind", labels=["feed", "kind"]
        )
        fps = gauge("fps", "Processed frames per second over the last few seconds")
        latency = gauge(
            "latency_seconds", "Processing latency quantile (receive to publish)", ("quantile",)
        )
        lock = gauge("lock_state", "1 for the feed's current lock state", ("state",))
        up = gauge("up", "1 while the feed's stage threads run, 0 when it has failed")
        feed_state = gauge("state", "1 for the feed's current state", ("state",))
        since = gauge("seconds_since_last_frame", "Seconds since the last processed frame")
        correction = gauge("mean_correction_pixels", "Mean corner displacement of the warp, px")
        mpvd = gauge("mpvd", "Running mean pixel value difference of the output")
        fd = gauge("frame_displacement_pixels", "Frame displacement to the reference, px")
        imu_batches = counter("imu_batches_received", "IMU messages received (docs/WIRE.md)")
        imu_samples = counter("imu_samples_received", "IMU samples in the decoded messages")
        imu_rejected = CounterMetricFamily(
            f"{PREFIX}_feed_imu_rejected",
            "IMU messages refused, by reason",
            labels=["feed", "reason"],
        )
        imu_dropped = CounterMetricFamily(
            f"{PREFIX}_feed_imu_samples_dropped",
            "IMU samples the engine's buffer refused, by reason",
            labels=["feed", "reason"],
        )
        gyro_used = gauge("gyro_in_use", "1 when the gyro covered the last processed frame")
        imu_lag = gauge(
            "imu_lag_seconds", "Last frame's ts minus the newest IMU sample's time (stats lag_s)"
        )
        calib = gauge("calibration", "Online camera-gyro calibration estimate (SI, px)", ("param",))
        calib_std = gauge(
            "calibration_std", "One standard deviation of the calibration estimate", ("param",)
        )

        for s in stats:
            f = [s.id]
            received.add_metric(f, s.frames_received)
            processed.add_metric(f, s.frames_processed)
            dropped.add_metric(f, s.frames_dropped)
            rejected.add_metric(f, s.frames_rejected)
            resets.add_metric(f, s.reference_resets)
            for kind, count in sorted(s.counters.items()):
                engine.add_metric([s.id, kind], count)
            fps.add_metric(f, s.fps)
            for q, ms in (("0.5", s.latency_ms_p50), ("0.99", s.latency_ms_p99)):
                if ms is not None:
                    latency.add_metric([s.id, q], ms / 1000.0)
            if s.lock is not None:
                for state in (*(x.value for x in LockState), "stalled"):
                    lock.add_metric([s.id, state], 1.0 if s.lock == state else 0.0)
            up.add_metric(f, 1.0 if s.alive and s.state is not FeedState.FAILED else 0.0)
            for fs in FeedState:
                feed_state.add_metric([s.id, fs.value], 1.0 if s.state is fs else 0.0)
            if s.seconds_since_last_frame is not None:
                since.add_metric(f, s.seconds_since_last_frame)
            for family, val in ((correction, s.mean_correction_px), (mpvd, s.mpvd), (fd, s.fd)):
                if val is not None:
                    family.add_metric(f, val)
            if s.imu is not None:
                _imu_metrics(s, imu_batches, imu_samples, imu_rejected, imu_dropped, gyro_used)
                if s.imu.lag_s is not None:
                    imu_lag.add_metric(f, s.imu.lag_s)
                _calibration_metrics(s, calib, calib_std)
        yield from (received, processed, dropped, rejected, resets, engine)
        yield from (fps, latency, lock, up, feed_state, since, correction, mpvd, fd)
        yield from (imu_batches, imu_samples, imu_rejected, imu_dropped, gyro_used, imu_lag)
        yield from (calib, calib_std)
        yield from self._capacity()

    def _capacity(self) -> Iterator[Metric]:
        source = self._manager
        if not isinstance(source, CapacitySource):
            return
        cap = source.capacity()
        values = {
            "slots": ("Frames processed at once at most (frame governor)", cap.slots),
            "busy_ratio": ("Share of the frame slots in use, last 5 s", cap.busy),
            "fps": ("Frames/s the slots sustain at the measured cost", cap.capacity_fps),
            "granted_fps": ("Frames/s granted a slot, last 5 s", cap.granted_fps),
            "waiting_feeds": ("Feeds waiting for a frame slot now", cap.waiting),
            "saturated": ("1 when every slot is busy and feeds wait", float(cap.saturated)),
        }
        for name, (doc, value) in values.items():
            if value is not None:
                family = GaugeMetricFamily(f"{PREFIX}_capacity_{name}", doc)
                family.add_metric([], float(value))
                yield family

    def describe(self) -> Iterator[Metric]:
        return iter(())  # families depend on the feeds present at scrape time


def _imu_metrics(
    s: FeedStats,
    batches: CounterMetricFamily,
    samples: CounterMetricFamily,
    rejected: CounterMetricFamily,
    dropped: CounterMetricFamily,
    used: GaugeMetricFamily,
) -> None:
    imu = s.imu
    if imu is None:
        return
    batches.add_metric([s.id], imu.batches_received)
    samples.add_metric([s.id], imu.samples_received)
    for reason, n in sorted(imu.rejected.items()):
        rejected.add_metric([s.id, reason], n)
    for reason, n in sorted(imu.samples_dropped.items()):
        dropped.add_metric([s.id, reason], n)
    used.add_metric([s.id], 1.0 if imu.in_use else 0.0)


def _calibration_metrics(s: FeedStats, est: GaugeMetricFamily, std: GaugeMetricFamily) -> None:
    """t_d, t_r, f, c, b_g (per axis) and q_c (quaternion) with their standard deviations."""
    cal = None if s.imu is None else s.imu.calibration
    if cal is None:
        return
    sd = cal.std
    values: dict[str, tuple[float, float | None]] = {
        "f_px": (cal.f_px, sd.f_px),
        "cx_px": (cal.cx_px, sd.cx_px),
        "cy_px": (cal.cy_px, sd.cy_px),
        "readout_seconds": (cal.readout_s, sd.readout_s),
        "delay_seconds": (cal.delay_s, sd.delay_s),
    }
    for axis, b, b_sd in zip("xyz", cal.gyro_bias, sd.gyro_bias, strict=True):
        values[f"gyro_bias_{axis}_rad_s"] = (b, b_sd)
    for name, q in zip(("qx", "qy", "qz", "qw"), cal.cam_from_gyro, strict=True):
        values[f"cam_from_gyro_{name}"] = (q, None)
    for axis, r_sd in zip("xyz", sd.rot_deg, strict=True):
        values[f"cam_from_gyro_rot_{axis}_deg"] = (0.0, r_sd)
    if cal.gyro_noise is not None:
        values["gyro_noise_rad_s_sqrt_hz"] = (cal.gyro_noise, None)
    for name, (value, dev) in values.items():
        if not name.startswith("cam_from_gyro_rot_"):
            est.add_metric([s.id, name], value)
        if dev is not None:
            std.add_metric([s.id, name], dev)


def build_registry(manager: FeedService) -> CollectorRegistry:
    """A fresh registry with the feed collector and the process collector."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(FeedStatsCollector(manager))
    ProcessCollector(namespace=PREFIX, registry=registry)
    return registry
