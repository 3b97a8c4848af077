"""Two control planes (``stillpoint serve`` with ``STILLPOINT_WORKERS``) as clients of one
router, each with its own state file: they read the same registry (a feed made through
one is listed, patched and deleted through the other), and control calls through either
reach the feed's owner, with the same errors."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from clients.sdk import ApiError, StillpointClient
from service.feeds.models import FeedPatch, FeedSpec
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import Transport, ZenohOptions, encode_frame
from service.transport.session import Channel
from tests.fixtures import MetaLog, Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e

KEY = "cluster-two-planes-key-8d2e61b04c"
W, H = 320, 180


def _env(router: int, api: int, state: Path, **extra: str) -> dict[str, str]:
    return {
        "STILLPOINT_API_KEY": KEY,
        "STILLPOINT_API_PORT": str(api),
        "STILLPOINT_ZENOH_MODE": "client",
        "STILLPOINT_ZENOH_CONNECT": f"tcp/127.0.0.1:{router}",
        "STILLPOINT_ZENOH_LISTEN": "",
        "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": "-1",
        "STILLPOINT_STATE_FILE": str(state),
        "STILLPOINT_RESULTS_DIR": str(state.parent / f"results-{state.stem}"),
        "STILLPOINT_LOG_LEVEL": "INFO",
        **extra,
    }


def test_two_control_planes_share_the_registry(tmp_path: Path) -> None:
    router, api1, api2 = free_port(), free_port(), free_port()
    clip = SyntheticClip(SceneConfig.calm(width=W, height=H, n_frames=600, seed=2))
    metas = MetaLog()

    with processes() as procs:
        r = Proc("router", ["-m", "service.runtime.router", "--listen", f"tcp/127.0.0.1:{router}"])
        procs.append(r)
        r.wait_for("router ready")
        one = Proc(
            "cp1",
            ["-m", "service.cli", "serve"],
            _env(router, api1, tmp_path / "cp1.json", STILLPOINT_WORKERS="1"),
        )
        procs.append(one)
        one.wait_for("stillpoint serving", timeout_s=60.0)
        two = Proc(
            "cp2",
            ["-m", "service.cli", "serve"],
            _env(
                router,
                api2,
                tmp_path / "cp2.json",
                STILLPOINT_WORKERS="1",
                STILLPOINT_LOCAL_WORKERS="false",
            ),
        )
        procs.append(two)
        two.wait_for("stillpoint serving", timeout_s=60.0)
        options = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{router}",), listen=())
        with (
            StillpointClient(f"http://127.0.0.1:{api1}", KEY) as c1,
            StillpointClient(f"http://127.0.0.1:{api2}", KEY) as c2,
            Transport(options) as t,
        ):
            t_create = time.time()
            c1.create_feed(FeedSpec(id="mast"))
            assert wait_until(lambda: [f.id for f in c2.list_feeds()] == ["mast"], 10.0)
            with pytest.raises(ApiError) as exc:
                c2.create_feed(FeedSpec(id="mast"))
            assert exc.value.status == 409

            t.subscribe("stillpoint/mast/meta", metas.add)
            pub = t.publisher("stillpoint/mast/raw", Channel.FRAMES)
            stop = threading.Event()

            def camera() -> None:
                i = 0
                while not stop.is_set():
                    enc = encode_frame(clip.frame(i % len(clip)), index=i)
                    pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
                    i += 1
                    stop.wait(1 / 12)

            cam = threading.Thread(target=camera, daemon=True)
            cam.start()
            try:
                # a new feed starts at once (no hand-over wait: nobody ran it before)
                assert wait_until(lambda: bool(metas.snapshot()), 20.0)
                first = metas.snapshot()[0].received
                print(f"new feed: first output {first - t_create:.2f} s after it was created")
                assert first - t_create < 4.5
                assert wait_until(lambda: c2.stats("mast").frames_processed >= 5, 60.0), one.output[
                    -3000:
                ]
                # both control planes name the same owner, the one in the meta
                owner = c1.stats("mast").worker
                assert owner is not None and c2.stats("mast").worker == owner
                assert {m.worker for _, m in metas.received()[-3:]} == {owner}

                # PATCH through the second control plane: the first one sees it, the
                # owner applies it
                c2.update_feed("mast", FeedPatch(engine={"method": "raw"}))
                assert wait_until(lambda: c1.get_feed("mast").engine.method.value == "raw", 10.0)
                t_patch = time.time()

                def patched() -> bool:
                    # the owner applies the patch a moment after the registry has it: frames
                    # it processed before may still arrive after t_patch, so judge the
                    # latest three
                    ms = [m for r, m in metas.received() if r > t_patch][-3:]
                    return len(ms) == 3 and all(np.allclose(m.warp, np.eye(3)) for m in ms)

                assert wait_until(patched, 20.0)
                # reference reset through the second control plane reaches the owner
                t_reset = time.time()
                c2.reset_reference("mast")

                def reset_seen() -> bool:
                    return any(m.reference_reset for r, m in metas.received() if r > t_reset)

                assert wait_until(reset_seen, 20.0)
                assert len(c2.snapshot("mast")) > 100  # a JPEG from the owner
                # delete through the second: gone from the first too, and processed nowhere
                c2.delete_feed("mast")
                assert wait_until(lambda: c1.list_feeds() == [], 10.0)
                with pytest.raises(ApiError) as exc:
                    c1.stats("mast")
                assert exc.value.status == 404
                time.sleep(1.5)
                t_gone = time.time()
                time.sleep(1.0)
                assert not [m for r, m in metas.received() if r > t_gone]
            finally:
                stop.set()
                cam.join(5.0)
        # the deletion is persisted by both control planes
        assert '"mast"' not in (tmp_path / "cp1.json").read_text()
        assert '"mast"' not in (tmp_path / "cp2.json").read_text()
