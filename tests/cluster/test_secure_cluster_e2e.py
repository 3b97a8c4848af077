"""The cluster compose's security with real processes on loopback: two routers on
deploy/zenoh-router-cluster.json5 (user/password for every session, deny-by-default
access control, the mesh over mutual TLS with keygen's certificates), a control plane on
one router and two workers on the other, with the camera and a viewer on the control
plane's router, each with its own zenoh user. So every flow of the cluster (frames in, outputs out,
worker liveliness, the registry, control calls to the owner, state snapshots) has to
cross the mesh under the rules: a feed made over REST is processed by a worker behind the
other router, its stats, PATCH and errors come back through the control plane, and the
viewer gets the owner's meta."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from clients.sdk import ApiError, StillpointClient
from service.feeds.models import FeedPatch, FeedSpec
from service.runtime.keygen import write_secrets
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import Transport, ZenohOptions, encode_frame
from tests.fixtures import ROOT, FramePump, MetaLog, Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e

KEY = "secure-cluster-key-5c1e9a07d3b2"
W, H = 320, 180
CLUSTER_CONFIG = str(ROOT / "deploy" / "zenoh-router-cluster.json5")


def _router(name: str, secrets: Path, listen: list[str], connect: list[str]) -> Proc:
    argv = ["-m", "service.runtime.router", "--config", CLUSTER_CONFIG]
    argv += [a for e in listen for a in ("--listen", e)]
    argv += [a for e in connect for a in ("--connect", e)]
    argv += ["--auth-dictionary", str(secrets / "zenoh_users")]
    argv += ["--user", "router", "--password-file", str(secrets / "zenoh_router_password")]
    argv += ["--tls-ca", str(secrets / "mesh_ca.pem")]
    argv += ["--tls-cert", str(secrets / f"{name}.pem"), "--tls-key", str(secrets / f"{name}.key")]
    return Proc(name, argv)


def _service_env(secrets: Path, router: int, **extra: str) -> dict[str, str]:
    return {
        "STILLPOINT_ZENOH_MODE": "client",
        "STILLPOINT_ZENOH_CONNECT": f"tcp/127.0.0.1:{router}",
        "STILLPOINT_ZENOH_LISTEN": "",
        "STILLPOINT_ZENOH_MULTICAST_SCOUTING": "false",
        "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": "-1",
        "STILLPOINT_ZENOH_USER": "stillpoint",
        "STILLPOINT_ZENOH_PASSWORD_FILE": str(secrets / "zenoh_stillpoint_password"),
        "STILLPOINT_LOG_LEVEL": "INFO",
        **extra,
    }


def _client(secrets: Path, router: int, user: str) -> ZenohOptions:
    return ZenohOptions(
        mode="client",
        connect=(f"tcp/127.0.0.1:{router}",),
        user=user,
        password_file=secrets / f"zenoh_{user}_password",
    )


def test_the_cluster_runs_across_a_secured_mesh(tmp_path: Path) -> None:
    secrets = tmp_path / "secrets"
    write_secrets(secrets)
    one, mesh, two, api_port = free_port(), free_port(), free_port(), free_port()
    clip = SyntheticClip(SceneConfig.calm(width=W, height=H, n_frames=600, seed=3))
    metas = MetaLog()

    with processes() as procs:
        r1 = _router("zenoh1", secrets, [f"tcp/127.0.0.1:{one}", f"tls/127.0.0.1:{mesh}"], [])
        procs.append(r1)
        r1.wait_for("router ready")
        r2 = _router("zenoh2", secrets, [f"tcp/127.0.0.1:{two}"], [f"tls/127.0.0.1:{mesh}"])
        procs.append(r2)
        r2.wait_for("router ready")
        # the workers behind zenoh2; the control plane, camera and viewer on zenoh1
        for wid in ("wa", "wb"):
            procs.append(
                Proc(wid, ["-m", "service.cli", "worker", "--id", wid], _service_env(secrets, two))
            )
        control = Proc(
            "control",
            ["-m", "service.cli", "serve"],
            _service_env(
                secrets,
                one,
                STILLPOINT_WORKERS="1",
                STILLPOINT_LOCAL_WORKERS="false",
                STILLPOINT_API_KEY=KEY,
                STILLPOINT_API_PORT=str(api_port),
                STILLPOINT_STATE_FILE=str(tmp_path / "cp.json"),
                STILLPOINT_RESULTS_DIR=str(tmp_path / "results"),
            ),
        )
        procs.append(control)
        control.wait_for("stillpoint serving", timeout_s=60.0)
        with (
            StillpointClient(f"http://127.0.0.1:{api_port}", KEY) as api,
            Transport(_client(secrets, one, "camera")) as camera,
            Transport(_client(secrets, one, "viewer")) as viewer,
        ):
            api.create_feed(FeedSpec(id="mast"))
            viewer.subscribe("stillpoint/mast/meta", metas.add)
            frames = [encode_frame(clip.frame(i)).payload for i in range(len(clip))]
            with FramePump(camera, "stillpoint/mast/raw", frames, fps=12.0):
                # frames cross the mesh to a worker, its meta crosses back to the viewer
                assert wait_until(lambda: bool(metas.snapshot()), 40.0), control.output[-3000:]
                # stats through the control plane: a control call to the owner over the mesh
                assert wait_until(lambda: api.stats("mast").frames_processed >= 5, 40.0)
                owner = api.stats("mast").worker
                assert owner in {"wa", "wb"}
                assert {m.worker for _, m in metas.received()[-3:]} == {owner}
                # PATCH reaches the owner: the output becomes the identity (method raw)
                api.update_feed("mast", FeedPatch(engine={"method": "raw"}))
                t_patch = time.time()

                def patched() -> bool:
                    ms = [m for r, m in metas.received() if r > t_patch][-3:]
                    return len(ms) == 3 and all(np.allclose(m.warp, np.eye(3)) for m in ms)

                assert wait_until(patched, 20.0)
                # the same 4xx as on one machine
                with pytest.raises(ApiError) as exc:
                    api.stats("nowhere")
                assert exc.value.status == 404
                with pytest.raises(ApiError) as exc:
                    api.create_feed(FeedSpec(id="mast"))
                assert exc.value.status == 409
