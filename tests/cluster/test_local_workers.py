"""A control plane's local workers, real processes on loopback: ``stillpoint serve``
starts them before it imports its API stack (their imports overlap), so a worker can be
ready before the control plane's router listens; it waits for the router instead of
failing and being restarted."""

from __future__ import annotations

import time
from pathlib import Path

from service.cluster import keys
from service.cluster.local import start_local_workers
from service.settings import Settings
from service.transport import Transport, ZenohOptions
from service.transport.cluster import live_tokens
from tests.fixtures import free_port, wait_until

IMPORTED_S = 6.0
"""Long enough for a worker to import its stack and reach its session's open on an
unloaded 2-core machine (about 2.5 s); on a loaded one it may not have, and the test then
checks only the join."""


def test_a_local_worker_started_before_the_router_waits_for_it(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(
        dev_mode=True, workers=1, zenoh_listen=(endpoint,), state_file=tmp_path / "state.json"
    )
    workers = start_local_workers(settings)
    assert workers is not None and workers.count == 1
    router = Transport(ZenohOptions(mode="router", listen=(endpoint,)))
    try:
        time.sleep(IMPORTED_S)  # the worker tries its router, which is not there yet
        router.open()
        wid = workers.ids[0]
        assert wait_until(
            lambda: keys.worker_token(wid) in live_tokens(router, f"{keys.WORKERS}/*"), 30.0
        )
        assert workers.restarts == 0  # it waited: it never exited
    finally:
        workers.close()
        workers.close()  # again: nothing more to do
        router.close()
