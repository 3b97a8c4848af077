"""The operator dashboard in real headless Chromium, against a real ``stillpoint serve``.

A synthetic 720p feed streams over zenoh; the page is driven like an operator would: it
loads and lists the feed, both videos move, the plots fill, the reset-reference button makes
the service report a new reference, a feed added in the page appears (and can be removed),
and a wrong API key is refused with a clear message. A screenshot is saved to
``artifacts/dashboard.png``; the frame rate the browser displays is printed (no timed
assertion).
"""

from __future__ import annotations

from typing import Any

import httpx
import numpy as np
import pytest

from tests.browser.conftest import ARTIFACTS, FEED_ID, FRAME_SIZE, Camera, Service
from tests.fixtures import wait_until

pytestmark = pytest.mark.browser

BANNER_TEXT_JS = "document.querySelector('#banner-text').textContent"

# Draws a canvas into a 64x36 thumbnail and returns [frame version, frames drawn, grey pixels].
SAMPLE_JS = """
(id) => {
  const src = document.getElementById(id);
  const thumb = document.createElement("canvas");
  thumb.width = 64; thumb.height = 36;
  const ctx = thumb.getContext("2d");
  ctx.drawImage(src, 0, 0, 64, 36);
  const rgba = ctx.getImageData(0, 0, 64, 36).data;
  const grey = [];
  for (let i = 0; i < rgba.length; i += 4) grey.push((rgba[i] + rgba[i + 1] + rgba[i + 2]) / 3);
  return [Number(src.dataset.version ?? -1), Number(src.dataset.frames ?? 0), grey];
}
"""


def sample(page: Any, canvas_id: str) -> tuple[int, int, np.ndarray]:
    version, frames, grey = page.evaluate(SAMPLE_JS, canvas_id)
    return int(version), int(frames), np.asarray(grey, dtype=np.float64)


def feed_engine(service: Service, feed_id: str = FEED_ID) -> dict[str, Any]:
    with service.client() as c:
        r = c.get(f"/feeds/{feed_id}")
        r.raise_for_status()
        engine: dict[str, Any] = r.json()["engine"]
        return engine


def use_key(page: Any, key: str) -> None:
    page.fill("#api-key", key)
    page.click("#key-save")


def wait_key_state(page: Any, state: str) -> None:
    page.wait_for_selector(f"#key-status[data-state={state}]", timeout=10_000)


def test_page_loads_and_lists_the_feed_with_its_state(page: Any, service: Service) -> None:
    assert page.title().startswith("Stillpoint")
    item = page.locator(f'#feed-list [data-feed-id="{FEED_ID}"]')
    item.wait_for(timeout=10_000)
    page.wait_for_function(
        f"""() => {{
            const li = document.querySelector('[data-feed-id="{FEED_ID}"]');
            return li && /fps/.test(li.textContent) && li.querySelector('[data-lock]')
                && li.querySelector('[data-lock]').dataset.lock !== 'waiting';
        }}""",
        timeout=20_000,
    )
    assert item.locator("[data-lock]").get_attribute("data-lock") in {"locked", "coasting", "lost"}
    assert service.stats()["lock"] in {"locked", "coasting", "lost"}
    assert "dropped" in item.text_content() and "ms p50" in item.text_content()
    # the first feed is opened: detail with its id and lock badge
    assert page.text_content("#d-id") == FEED_ID
    assert page.get_attribute("#d-lock", "data-lock") in {"locked", "coasting", "lost"}


def test_an_imu_feed_shows_its_gyro_and_imu_lag(page: Any, service: Service) -> None:
    """The synthetic camera streams its IMU with the frames: the feed's detail says whether
    the gyro covers the frames, how far the samples trail them and the gyro noise the
    calibration measured, as the stats do."""
    page.wait_for_selector('#d-summary [data-stat="gyro"]', timeout=20_000)
    page.wait_for_function(
        """() => {
            const el = document.querySelector('#d-summary [data-stat="IMU lag"]');
            return el && / ms$/.test(el.textContent);
        }""",
        timeout=20_000,
    )
    imu = service.stats()["imu"]  # its size depends on the load (the processing delay)
    assert imu is not None and isinstance(imu["lag_s"], float), imu
    gyro = page.text_content('#d-summary [data-stat="gyro"]') or ""
    assert gyro.split(" ", 1)[1] in {"in use", "not covering"}, gyro
    # the calibration's measured gyro noise, as the stats report it
    page.wait_for_selector('#d-summary [data-stat="gyro noise"]', timeout=30_000)
    shown = page.text_content('#d-summary [data-stat="gyro noise"]') or ""
    assert shown.endswith("rad/s/√Hz"), shown
    measured = service.stats()["imu"]["calibration"]["gyro_noise"]
    assert measured is not None and float(shown.split()[-2]) == pytest.approx(measured, rel=0.5)


def test_both_streams_show_moving_720p_images(page: Any, service: Service) -> None:
    for canvas in ("raw-canvas", "stab-canvas"):
        page.wait_for_function(
            f"() => Number(document.getElementById('{canvas}').dataset.frames) >= 3",
            timeout=20_000,
        )
        v0, n0, first = sample(page, canvas)
        page.wait_for_function(
            f"() => Number(document.getElementById('{canvas}').dataset.version) > {v0} + 2",
            timeout=20_000,
        )
        v1, n1, later = sample(page, canvas)
        assert v1 > v0 and n1 > n0
        assert first.std() > 10.0, f"{canvas} shows a flat image"  # a real picture, not blank
        diff = np.abs(later - first).mean()
        print(f"{canvas}: mean abs diff {diff:.2f} over versions {v0}->{v1}")
        assert diff > 0.5, f"{canvas}: successive frames do not differ (mean |d| = {diff:.2f})"
        size = page.evaluate(
            f"() => [document.getElementById('{canvas}').width, "
            f"document.getElementById('{canvas}').height]"
        )
        assert tuple(size) == FRAME_SIZE
    # frames/s the browser displays, over the page's 2 s window (printed, not asserted)
    page.wait_for_timeout(2500)
    raw_fps = float(page.get_attribute("#raw-canvas", "data-fps") or 0)
    stab_fps = float(page.get_attribute("#stab-canvas", "data-fps") or 0)
    print(
        f"\nbrowser displayed fps at {FRAME_SIZE[0]}x{FRAME_SIZE[1]} (stream asks 15, "
        f"synthetic camera 15): raw {raw_fps:.1f}, stabilized {stab_fps:.1f}"
    )


def test_plots_update_with_new_history(page: Any) -> None:
    plots = page.locator(".plots")
    page.wait_for_function(
        "() => Number(document.querySelector('.plots').dataset.points) > 0", timeout=20_000
    )
    t0 = float(plots.get_attribute("data-last-t") or 0)
    updates0 = int(plots.get_attribute("data-updates") or 0)
    page.wait_for_function(
        f"() => Number(document.querySelector('.plots').dataset.lastT) > {t0}", timeout=20_000
    )
    assert int(plots.get_attribute("data-updates") or 0) > updates0
    # four uPlot charts drew their canvases
    assert page.locator(".plots .uplot canvas").count() == 4
    legends = page.locator(".plots .u-legend").all_text_contents()
    assert any("correction" in t for t in legends) and any("mpvd" in t for t in legends)


def test_reset_reference_makes_the_service_report_a_new_reference(
    page: Any, service: Service
) -> None:
    use_key(page, service.api_key)
    wait_key_state(page, "accepted")
    before = service.stats()
    page.click("#reset-ref")
    page.wait_for_selector("#banner[data-kind=info]", timeout=10_000)
    assert "Reference reset" in (page.text_content("#banner-text") or "")
    assert wait_until(
        lambda: service.stats()["reference_resets"] > before["reference_resets"], 20.0
    ), "the service never reported the reset"
    after = service.stats()
    assert after["reference_index"] is not None
    assert before["reference_index"] is None or after["reference_index"] > before["reference_index"]
    # the page shows the new count too
    page.wait_for_function(
        f"""() => {{
            const s = document.querySelector('[data-stat="resets"]');
            return s && Number(s.textContent.replace('resets', '')) >= {after["reference_resets"]};
        }}""",
        timeout=10_000,
    )


def test_adding_a_feed_shows_it_in_the_list_and_removing_it_drops_it(
    page: Any, service: Service
) -> None:
    use_key(page, service.api_key)
    wait_key_state(page, "accepted")
    page.fill("#add-id", "cam2")
    page.select_option("#add-method", "stabkal-rig")
    page.click("#add-submit")
    page.locator('#feed-list [data-feed-id="cam2"]').wait_for(timeout=10_000)
    with service.client() as c:
        r = c.get("/feeds/cam2")
        assert r.status_code == 200
        assert r.json()["engine"]["method"] == "stabkal-rig"
    assert page.text_content("#d-id") == "cam2"  # the new feed is opened
    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#remove-feed")
    page.locator('#feed-list [data-feed-id="cam2"]').wait_for(state="detached", timeout=10_000)
    with service.client() as c:
        assert c.get("/feeds/cam2").status_code == 404


def test_wrong_api_key_shows_a_clear_error_and_changes_nothing(page: Any, service: Service) -> None:
    use_key(page, "not-the-key-" + "x" * 12)
    wait_key_state(page, "rejected")
    page.wait_for_selector("#banner[data-kind=error]", timeout=10_000)
    text = page.text_content("#banner-text") or ""
    assert "API key rejected (HTTP 401)" in text and "wrong API key" in text
    resets = service.stats()["reference_resets"]
    page.click("#banner-close")
    page.click("#reset-ref")
    page.wait_for_selector("#banner[data-kind=error]", timeout=10_000)
    assert "API key rejected (HTTP 401)" in (page.text_content("#banner-text") or "")
    page.fill("#add-id", "cam3")
    page.click("#add-submit")
    page.wait_for_selector("#banner[data-kind=error]", timeout=10_000)
    with service.client() as c:
        assert c.get("/feeds/cam3").status_code == 404
    assert service.stats()["reference_resets"] == resets


def test_mjpeg_endpoint_serves_multipart_jpeg_and_404s_unknown_feeds(
    service: Service, camera: Camera
) -> None:
    with httpx.Client(base_url=service.url, timeout=10.0) as c:
        assert c.get("/feeds/nope/stream.mjpg").status_code == 404
        assert c.get(f"/feeds/{FEED_ID}/stream.mjpg?which=sideways").status_code == 422
        with c.stream("GET", f"/feeds/{FEED_ID}/stream.mjpg?which=raw&fps=30") as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
            data = b""
            for chunk in r.iter_bytes():
                data += chunk
                if data.count(b"\xff\xd9\r\n--") >= 2:
                    break
        assert data.startswith(b"--stillpoint-frame\r\n")
        assert data.count(b"Content-Type: image/jpeg") >= 2


def test_method_and_filter_changes_go_through_the_api(page: Any, service: Service) -> None:
    use_key(page, service.api_key)
    wait_key_state(page, "accepted")
    page.select_option("#method", "regkal-per")
    page.click("#method-apply")
    page.wait_for_selector("#banner[data-kind=info]", timeout=10_000)
    page.fill("#filter-measurement_noise", "2.5")
    page.fill("#filter-decay", "0.05")
    page.click("#filter-apply")
    page.wait_for_function(
        f"() => /Filter parameters applied/.test({BANNER_TEXT_JS})",
        timeout=10_000,
    )
    engine = feed_engine(service)
    assert engine["method"] == "regkal-per"
    assert engine["filter"]["measurement_noise"] == pytest.approx(2.5)
    assert engine["filter"]["decay"] == pytest.approx(0.05)
    # a value the engine refuses (process noise must be > 0) is reported, nothing changes
    page.fill("#filter-process_noise", "0")
    page.click("#filter-apply")
    page.wait_for_selector("#banner[data-kind=error]", timeout=10_000)
    assert "HTTP 422" in (page.text_content("#banner-text") or "")
    assert feed_engine(service) == engine
    # back to the default method so the feed keeps locking for the other tests
    page.select_option("#method", "combi-per")
    page.click("#method-apply")
    assert wait_until(
        lambda: service.client().get(f"/feeds/{FEED_ID}").json()["engine"]["method"] == "combi-per",
        10.0,
    )


def test_screenshot_of_the_live_dashboard(page: Any, service: Service) -> None:
    """Last: by now the feed has run for a while (and had a reference reset), so the
    screenshot shows filled plots. Saved to artifacts/dashboard.png."""
    use_key(page, service.api_key)
    wait_key_state(page, "accepted")
    page.wait_for_function(
        "() => Number(document.querySelector('.plots').dataset.points) > 50", timeout=20_000
    )
    for canvas in ("raw-canvas", "stab-canvas"):
        page.wait_for_function(
            f"() => Number(document.getElementById('{canvas}').dataset.frames) >= 5",
            timeout=20_000,
        )
    assert page.is_hidden("#raw-nosignal") and page.is_hidden("#stab-nosignal")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)
    assert (ARTIFACTS / "dashboard.png").stat().st_size > 50_000


def test_dashboard_routes_over_http(service: Service, camera: Camera) -> None:
    with service.client() as c:
        assert c.get("/dashboard/auth").status_code == 401
        assert c.get("/dashboard/auth", headers={"X-API-Key": "wrong"}).status_code == 401
        assert c.get("/dashboard/auth", headers={"X-API-Key": service.api_key}).json() == {
            "ok": True,
            "role": "operator",
        }
        config = c.get("/dashboard/config.json").json()
        assert "combi-per" in config["methods"]
        assert set(config["filter"]) == {"process_noise", "measurement_noise", "decay"}
        # the camera has just started: wait for a history to cut (a condition, not a rate)
        assert wait_until(lambda: len(c.get(f"/feeds/{FEED_ID}/history").json()["t"]) > 10)
        full = c.get(f"/feeds/{FEED_ID}/history").json()
        assert full["time_key"] == "t" and len(full["t"]) > 10
        assert {"correction_px", "reg_inliers", "latency_ms", "mpvd", "fd"} <= set(full["columns"])
        since = full["t"][-5]
        cut = c.get(f"/feeds/{FEED_ID}/history", params={"since": since}).json()
        assert cut["t"] and min(cut["t"]) > since
        assert all(len(col) == len(cut["t"]) for col in cut["columns"].values())
        assert c.get("/feeds/nope/history").status_code == 404
        page = c.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert "script-src 'self'" in page.headers["content-security-policy"]
        assert c.get("/dashboard/static/../routes.py").status_code == 404
