"""``POST /feeds/{id}/calibration``: the online calibration of a gyro feed, fed a synthetic
rolling-shutter clip and its IMU over zenoh, becomes the feed's persisted camera model."""

from __future__ import annotations

import math
import time

from service.engine import Method
from service.gyro.imu import ImuBatch
from service.media.publish import ImuStream
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import Channel, Transport, encode_frame
from service.transport.wire import FrameEncoding
from tests.fixtures import AUTH, AppService, camera_of, wait_until

FPS = 25.0


def test_adopt_the_online_calibration(app_service: AppService, camera: Transport) -> None:
    c = app_service.client
    assert c.post("/feeds", json={"id": "plain-cal"}, headers=AUTH).status_code == 201
    r = c.post("/feeds/plain-cal/calibration", headers=AUTH)
    assert r.status_code == 409 and "no IMU" in r.json()["detail"]
    assert c.post("/feeds/nothing/calibration", headers=AUTH).status_code == 404
    assert c.post("/feeds/plain-cal/calibration").status_code == 401
    c.delete("/feeds/plain-cal", headers=AUTH)

    n = 30
    clip = SyntheticClip(
        SceneConfig.rolling_shutter(width=320, height=240, n_frames=n, fps=FPS, n_cars=2)
    )
    start = camera_of(clip)  # the intrinsics known; t_r, t_d, b_g, q_c not
    engine = {
        "method": Method.COMBI_PER_GYRO.value,
        "camera": start.model_dump(mode="json"),
        "gyro": {"calibrate": True, "calibrate_every": 2},
    }
    assert c.post("/feeds", json={"id": "cal", "engine": engine}, headers=AUTH).status_code == 201
    frames = camera.publisher("stillpoint/cal/raw", Channel.CONTROL)
    imu_pub = camera.publisher("stillpoint/cal/imu", Channel.CONTROL)
    assert wait_until(lambda: frames.has_subscribers and imu_pub.has_subscribers)
    log = clip.imu()
    stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.05)
    base = float(math.floor(time.time()))

    def processed() -> int:
        return int(c.get("/feeds/cal/stats").json()["frames_processed"])

    for i in range(n):
        stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base)
        enc = encode_frame(clip.frame(i), FrameEncoding.BGR8, index=i, ts=base + clip.frame_time(i))
        frames.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
        assert wait_until(lambda: processed() > i), f"frame {i} not processed"  # noqa: B023
    # no frame comes any more: the estimate stays what the stats show
    cal = app_service.manager.stats("cal").imu.calibration  # type: ignore[union-attr]
    assert cal is not None and cal.updates >= 3
    r = c.post("/feeds/cal/calibration?freeze=true", headers=AUTH)
    assert r.status_code == 200, r.text
    adopted = r.json()["engine"]
    cam = adopted["camera"]
    assert cam["focal_px"] == cal.f_px and (cam["cx"], cam["cy"]) == (cal.cx_px, cal.cy_px)
    assert cam["readout_s"] == cal.readout_s and cam["gyro_delay_s"] == cal.delay_s
    assert tuple(cam["gyro_bias"]) == cal.gyro_bias
    assert tuple(cam["cam_from_gyro"]) == cal.cam_from_gyro
    assert cam["distortion"] == list(start.distortion), "the lens is not calibrated: kept"
    assert cam["size"] == [320, 240], "the pixel values hold at the frames' size"
    sd = cam["calibration_std"]  # the next calibration starts from these
    assert sd["f_px"] == cal.std.f_px and sd["readout_s"] == cal.std.readout_s
    assert sd["rot_deg"] == max(cal.std.rot_deg) and sd["bias"] == max(cal.std.gyro_bias)
    assert adopted["gyro"]["freeze"] is True and adopted["gyro"]["calibrate"] is True
    # persisted as a PATCH is: the definition the feed restarts from
    assert c.get("/feeds/cal").json()["engine"] == adopted
    assert app_service.manager.get("cal").engine.camera.focal_px == cal.f_px
    c.delete("/feeds/cal", headers=AUTH)
