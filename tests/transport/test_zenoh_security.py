"""The compose router's zenoh security, with real sessions on loopback: the router runs
deploy/zenoh-router.json5 (user/password authentication, deny-by-default access control)
in router mode, with the secrets ``stillpoint keygen`` writes. Wrong credentials cannot
connect, a put the access control does not allow never reaches a subscriber, and the
authorized flow (camera -> service -> viewer) works end to end."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from service.feeds import FeedManager, MemoryStore
from service.feeds.models import FeedSpec
from service.runtime.keygen import write_secrets
from service.transport import Channel, Message, Transport, TransportError, ZenohOptions
from tests.fixtures import ROOT, FeedClient, free_port, wait_until

ROUTER_CONFIG = ROOT / "deploy" / "zenoh-router.json5"


@dataclass
class Router:
    endpoint: str
    secrets: Path

    def client(self, user: str | None, password: str | None = None) -> ZenohOptions:
        if user is not None and password is None:
            password_file = self.secrets / f"zenoh_{user}_password"
            return ZenohOptions(
                mode="client", connect=(self.endpoint,), user=user, password_file=password_file
            )
        return ZenohOptions(mode="client", connect=(self.endpoint,), user=user, password=password)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    secrets = tmp_path_factory.mktemp("secrets")
    write_secrets(secrets, force=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohOptions(
        mode="router",
        listen=(endpoint,),
        config_file=ROUTER_CONFIG,
        auth_dictionary_file=secrets / "zenoh_users",
    )
    with Transport(options):
        yield Router(endpoint, secrets)


@pytest.mark.parametrize(
    ("user", "password"),
    [(None, None), ("camera", "wrong-password-123456"), ("intruder", "whatever-123456789")],
)
def test_wrong_credentials_cannot_connect(
    router: Router, user: str | None, password: str | None
) -> None:
    with pytest.raises(TransportError, match="cannot open zenoh session"):
        Transport(router.client(user, password)).open()


class Inbox:
    def __init__(self) -> None:
        self.messages: list[Message] = []
        self._lock = threading.Lock()

    def add(self, msg: Message) -> None:
        with self._lock:
            self.messages.append(msg)

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [m.payload for m in self.messages]


def test_access_control_refuses_unauthorized_puts(router: Router) -> None:
    with (
        Transport(router.client("camera")) as camera,
        Transport(router.client("stillpoint")) as service,
        Transport(router.client("viewer")) as viewer,
    ):
        raw, out = Inbox(), Inbox()
        service.subscribe("stillpoint/cam1/raw", raw.add)
        viewer.subscribe("stillpoint/cam1/stabilized", out.add)
        cam_raw = camera.publisher("stillpoint/cam1/raw", Channel.CONTROL)
        cam_forged = camera.publisher("stillpoint/cam1/stabilized", Channel.CONTROL)
        view_forged = viewer.publisher("stillpoint/cam1/raw", Channel.CONTROL)
        svc_out = service.publisher("stillpoint/cam1/stabilized", Channel.CONTROL)
        svc_forged = service.publisher("stillpoint/cam2/raw", Channel.CONTROL)
        assert wait_until(lambda: cam_raw.has_subscribers and svc_out.has_subscribers)
        # the forgeries go out beside authorized traffic, on the same routes
        for i in range(30):
            cam_forged.put(b"forged by a camera", encoding="text/plain")
            view_forged.put(b"forged by a viewer", encoding="text/plain")
            svc_forged.put(b"forged by the service", encoding="text/plain")
            cam_raw.put(b"frame %d" % i, encoding="text/plain")
            svc_out.put(b"output %d" % i, encoding="text/plain")
            time.sleep(0.01)
        assert wait_until(lambda: len(raw.payloads()) >= 30 and len(out.payloads()) >= 30)
        time.sleep(0.3)  # anything still in flight arrives now
        assert all(p.startswith(b"frame") for p in raw.payloads())
        assert all(p.startswith(b"output") for p in out.payloads())
        # nobody but the service may subscribe to raw frames, only viewers to outputs
        spy = Inbox()
        camera.subscribe("stillpoint/cam1/stabilized", spy.add)
        camera.subscribe("stillpoint/**", spy.add)
        time.sleep(0.3)
        for i in range(10):
            svc_out.put(b"output %d" % i, encoding="text/plain")
        assert wait_until(lambda: len(out.payloads()) >= 40)
        time.sleep(0.3)
        assert spy.payloads() == []


def test_cluster_keys_are_shared_by_the_service_processes_only(router: Router) -> None:
    """Control plane and feed workers (user ``stillpoint``) share the cluster keys: a
    worker's liveliness token, a control queryable, state snapshots. A camera or a viewer
    can neither see, query nor forge them."""
    from service.cluster import keys
    from service.transport.cluster import Queryable, declare_token, get, live_tokens

    with (
        Transport(router.client("stillpoint")) as worker,
        Transport(router.client("stillpoint")) as control,
        Transport(router.client("camera")) as camera,
        Transport(router.client("viewer")) as viewer,
    ):
        token = declare_token(worker, keys.worker_token("w1"))
        ctl = Queryable(worker, keys.ctl_key("cam1", "*"), lambda request: b"true")
        states = Inbox()
        control.subscribe(keys.state_key("*"), states.add)
        try:
            assert wait_until(lambda: live_tokens(control, f"{keys.WORKERS}/*") != [])
            assert [r.payload for r in get(control, keys.ctl_key("cam1", "alive"))] == [b"true"]
            snapshot = worker.publisher(keys.state_key("cam1"), Channel.CONTROL)
            assert wait_until(lambda: snapshot.has_subscribers)
            forged = [
                c.publisher(keys.state_key("cam1"), Channel.CONTROL) for c in (camera, viewer)
            ]
            for i in range(20):
                for pub in forged:
                    pub.put(b"forged", encoding="text/plain")
                snapshot.put(b"state %d" % i, encoding="text/plain")
                time.sleep(0.01)
            assert wait_until(lambda: len(states.payloads()) >= 20)
            time.sleep(0.3)
            assert all(p.startswith(b"state") for p in states.payloads())
            for outsider in (camera, viewer):
                assert live_tokens(outsider, f"{keys.WORKERS}/*") == []
                assert get(outsider, keys.ctl_key("cam1", "alive"), timeout=1.0) == []
        finally:
            ctl.close()
            token.close()


def test_imu_batches_pass_from_cameras_only(router: Router) -> None:
    """The IMU key is a camera input like the frames' (docs/WIRE.md, "IMU"): a camera's
    batches reach the service; a viewer's forgeries never do."""
    with (
        Transport(router.client("camera")) as camera,
        Transport(router.client("stillpoint")) as service,
        Transport(router.client("viewer")) as viewer,
    ):
        imu = Inbox()
        service.subscribe("stillpoint/cam1/imu", imu.add)
        cam_imu = camera.publisher("stillpoint/cam1/imu", Channel.CONTROL)
        view_forged = viewer.publisher("stillpoint/cam1/imu", Channel.CONTROL)
        assert wait_until(lambda: cam_imu.has_subscribers)
        # forgeries beside authorized batches until 20 batches are in (on a loaded machine
        # the first puts after the route appears can be late: count arrivals, not puts)
        deadline = time.monotonic() + 30.0
        i = 0
        while len(imu.payloads()) < 20 and time.monotonic() < deadline:
            view_forged.put(b"forged by a viewer", encoding="text/plain")
            cam_imu.put(b"imu %d" % i, encoding="text/plain")
            i += 1
            time.sleep(0.01)
        assert len(imu.payloads()) >= 20, (i, len(imu.payloads()))
        time.sleep(0.3)  # anything still in flight arrives now
        assert all(p.startswith(b"imu") for p in imu.payloads())


def test_authorized_flow_end_to_end(router: Router) -> None:
    """A feed of the service (user stillpoint) stabilizes a camera's frames (user camera)
    for a viewer (user viewer), all through the secured router."""
    with (
        Transport(router.client("stillpoint")) as service,
        FeedManager(service, MemoryStore()) as manager,
        Transport(router.client("camera")) as camera,
        Transport(router.client("viewer")) as viewer,
    ):
        spec = manager.create(FeedSpec(id="secure"))
        cam = FeedClient(camera, spec)
        watch = FeedClient(viewer, spec, input_key="stillpoint/secure/stabilized")
        rng = np.random.default_rng(3)
        image = np.asarray(rng.integers(0, 255, (96, 128, 3)), dtype=np.uint8)
        deadline = time.monotonic() + 30.0
        while not (watch.metas and watch.frames) and time.monotonic() < deadline:
            cam.send(image, 0)
            watch.wait_metas(1, 0.3)
        assert watch.metas and watch.frames, "stabilized frames and meta reach the viewer"
        assert watch.metas[0].feed == "secure"
        assert manager.stats("secure").frames_processed >= 1


CLUSTER_CONFIG = ROOT / "deploy" / "zenoh-router-cluster.json5"


def _mesh_router(
    secrets: Path, name: str, listen: tuple[str, ...], connect: tuple[str, ...] = ()
) -> ZenohOptions:
    """A router of the cluster compose on deploy/zenoh-router-cluster.json5, with the
    identity ``secrets`` holds for ``name`` (keygen's mesh CA, certificate and key)."""
    return ZenohOptions(
        mode="router",
        listen=listen,
        connect=connect,
        config_file=CLUSTER_CONFIG,
        auth_dictionary_file=secrets / "zenoh_users",
        user="router",
        password_file=secrets / "zenoh_router_password",
        tls_root_ca=secrets / "mesh_ca.pem",
        tls_certificate=secrets / f"{name}.pem",
        tls_private_key=secrets / f"{name}.key",
    )


def test_cluster_mesh_forwards_only_what_the_rules_allow(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """The cluster compose's two routers, both on deploy/zenoh-router-cluster.json5: zenoh2
    connects to zenoh1 over mutual TLS as user ``router``, and each knows the other by its
    certificate's common name. Frames, outputs and the cluster keys cross the mesh between
    clients of either router; a camera on the other router still sees none of the cluster
    keys and cannot forge them."""
    from service.cluster import keys
    from service.transport.cluster import Queryable, declare_token, get, live_tokens

    secrets = tmp_path_factory.mktemp("mesh-secrets")
    write_secrets(secrets, force=True)
    one, two = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    mesh = f"tls/127.0.0.1:{free_port()}"

    def client(endpoint: str, user: str) -> ZenohOptions:
        return Router(endpoint, secrets).client(user)

    with (
        Transport(_mesh_router(secrets, "zenoh1", (one, mesh))),
        Transport(_mesh_router(secrets, "zenoh2", (two,), (mesh,))),
        Transport(client(one, "stillpoint")) as worker,
        Transport(client(two, "camera")) as camera,
        Transport(client(two, "stillpoint")) as control,
        Transport(client(two, "viewer")) as viewer,
        Transport(client(two, "camera")) as outsider,
    ):
        # the worker on zenoh1, everyone else on zenoh2: every flow crosses the mesh
        raw, out, states = Inbox(), Inbox(), Inbox()
        worker.subscribe("stillpoint/cam1/raw", raw.add)
        viewer.subscribe("stillpoint/cam1/stabilized", out.add)
        control.subscribe(keys.state_key("*"), states.add)
        cam_raw = camera.publisher("stillpoint/cam1/raw", Channel.CONTROL)
        worker_out = worker.publisher("stillpoint/cam1/stabilized", Channel.CONTROL)
        snapshot = worker.publisher(keys.state_key("cam1"), Channel.CONTROL)
        forged = outsider.publisher(keys.state_key("cam1"), Channel.CONTROL)
        token = declare_token(worker, keys.worker_token("w1"))
        ctl = Queryable(worker, keys.ctl_key("cam1", "*"), lambda request: b"true")
        try:
            assert wait_until(lambda: snapshot.has_subscribers and cam_raw.has_subscribers)
            assert wait_until(lambda: live_tokens(control, f"{keys.WORKERS}/*") != [])
            # the queryable's declaration crosses the mesh on its own, after the token's
            assert wait_until(
                lambda: (
                    [r.payload for r in get(control, keys.ctl_key("cam1", "alive"))] == [b"true"]
                )
            )
            deadline = time.monotonic() + 30.0
            i = 0
            while len(states.payloads()) < 20 and time.monotonic() < deadline:
                forged.put(b"forged", encoding="text/plain")
                snapshot.put(b"state %d" % i, encoding="text/plain")
                cam_raw.put(b"frame %d" % i, encoding="text/plain")
                worker_out.put(b"output %d" % i, encoding="text/plain")
                i += 1
                time.sleep(0.01)
            assert len(states.payloads()) >= 20
            assert wait_until(lambda: raw.payloads() != [] and out.payloads() != [])
            time.sleep(0.3)  # anything still in flight arrives now
            assert all(p.startswith(b"state") for p in states.payloads())
            assert live_tokens(outsider, f"{keys.WORKERS}/*") == []
            assert get(outsider, keys.ctl_key("cam1", "alive"), timeout=1.0) == []
        finally:
            ctl.close()
            token.close()


def test_the_mesh_opens_to_a_router_certificate_only(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """What the mutual TLS of the mesh closes: neither a router's password without its
    certificate (a session on the client port as user ``router``) nor a certificate with
    a router's name from another CA (a third router joining the mesh port) gets anything
    across. Before, the user ``router`` alone carried the mesh's rights, and zenoh2 knew
    zenoh1 by a zenoh id that any session may claim."""
    from service.cluster import keys

    secrets = tmp_path_factory.mktemp("mesh-secrets")
    write_secrets(secrets, force=True)
    other = tmp_path_factory.mktemp("impostor-secrets")
    write_secrets(other, force=True)  # another CA: a "zenoh2" certificate zenoh1 must refuse
    for path in secrets.glob("zenoh_*"):
        (other / path.name).write_text(path.read_text())  # even with every password
    one, mesh = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    three = f"tcp/127.0.0.1:{free_port()}"
    with (
        Transport(_mesh_router(secrets, "zenoh1", (one, mesh))),
        Transport(_mesh_router(other, "zenoh2", (three,), (mesh,))),
        Transport(Router(one, secrets).client("stillpoint")) as worker,
        Transport(Router(one, secrets).client("router")) as password_only,
        Transport(Router(three, other).client("camera")) as impostor_camera,
    ):
        raw, states = Inbox(), Inbox()
        worker.subscribe("stillpoint/cam1/raw", raw.add)
        worker.subscribe(keys.state_key("*"), states.add)
        forged_state = password_only.publisher(keys.state_key("cam1"), Channel.CONTROL)
        forged_raw = impostor_camera.publisher("stillpoint/cam1/raw", Channel.CONTROL)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            forged_state.put(b"forged", encoding="text/plain")
            forged_raw.put(b"forged frame", encoding="text/plain")
            time.sleep(0.05)
        assert states.payloads() == [], "a router's password alone opens nothing"
        assert raw.payloads() == [], "a router certificate of another CA joins no mesh"
        assert not forged_state.has_subscribers and not forged_raw.has_subscribers
