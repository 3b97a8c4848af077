"""API keys, roles and the throttle on failed attempts.

Two roles (docs/API.md, "Authentication"):

* **operator** (``STILLPOINT_API_KEY``): every call, including those that change state;
* **viewer** (``STILLPOINT_VIEWER_KEY``, optional): reads only (feeds, stats, snapshots,
  streams, history, metrics).

Reads need a key unless the API is bound to loopback (``Settings.reads_open``); ``/health``
and the OpenAPI docs never do. A key is sent as ``X-API-Key: <key>`` or ``Authorization:
Bearer <key>`` (Prometheus), or, for the dashboard's MJPEG ``<img>``, as the HttpOnly
cookie that ``GET /dashboard/auth`` sets. Keys are compared in constant time
(``hmac.compare_digest``). Failed attempts are logged (rate-limited, with the client
address and no key material) and throttled per client address: after ``max_failures``
within ``window_s`` every further keyed call from that address gets 429 with
``Retry-After`` until the oldest failure leaves the window.
"""

from __future__ import annotations

import hmac
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

from fastapi import HTTPException, Request, status

from service.feeds.stats import RateLimitedLog

log = logging.getLogger(__name__)

API_KEY_HEADER = "X-API-Key"
KEY_COOKIE = "stillpoint_key"
MAX_TRACKED_CLIENTS = 10_000


class Role(IntEnum):
    """What a key may do; a higher role includes the lower ones."""

    VIEWER = 1
    OPERATOR = 2


@dataclass
class FailureThrottle:
    """Failed key attempts per client address over a sliding window. Thread-safe."""

    max_failures: int = 10
    window_s: float = 60.0
    _failures: dict[str, deque[float]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _log: RateLimitedLog = field(default_factory=RateLimitedLog)

    def retry_after(self, client: str, now: float | None = None) -> int | None:
        """Seconds until ``client`` may try again, or None when it may now."""
        now = time.monotonic() if now is None else now
        with self._lock:
            times = self._failures.get(client)
            if not times:
                return None
            while times and times[0] <= now - self.window_s:
                times.popleft()
            if len(times) < self.max_failures:
                return None
            return max(1, math.ceil(times[0] + self.window_s - now))

    def failed(self, client: str, why: str, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            if client not in self._failures and len(self._failures) >= MAX_TRACKED_CLIENTS:
                self._failures.pop(next(iter(self._failures)))  # oldest tracked client
            times = self._failures.setdefault(client, deque())
            times.append(now)
            while len(times) > self.max_failures:
                times.popleft()
            count = len(times)
        ok, suppressed = self._log.allow()
        if ok:
            more = f" ({suppressed} more failures since the last report)" if suppressed else ""
            log.warning(
                "authentication failed from %s: %s (%d in the last %.0f s)%s",
                client,
                why,
                count,
                self.window_s,
                more,
            )


@dataclass(frozen=True)
class KeyRing:
    """The configured keys (UTF-8 bytes; None when not configured)."""

    operator: bytes | None
    viewer: bytes | None
    reads_open: bool

    def role_of(self, key: str) -> Role | None:
        given = key.encode("utf-8", "replace")
        # compare against both, always, so timing does not say which role exists
        op = self.operator is not None and hmac.compare_digest(given, self.operator)
        view = self.viewer is not None and hmac.compare_digest(given, self.viewer)
        if op:
            return Role.OPERATOR
        if view:
            return Role.VIEWER
        return None


def presented_key(request: Request) -> str | None:
    """The key the request carries: X-API-Key, Authorization: Bearer, or the cookie."""
    key = request.headers.get(API_KEY_HEADER)
    if key:
        return key
    auth = request.headers.get("authorization", "")
    scheme, _, token = auth.partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    if request.method in ("GET", "HEAD"):  # the cookie never authorizes a change (CSRF)
        return request.cookies.get(KEY_COOKIE) or None
    return None


def _client(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


def _refuse(detail: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail, headers={"WWW-Authenticate": API_KEY_HEADER}
    )


def authorize(request: Request, keys: KeyRing, throttle: FailureThrottle, need: Role) -> Role:
    """The caller's role when it is at least ``need``; else 401, 403 or 429."""
    key = presented_key(request)
    if need is Role.VIEWER and keys.reads_open:
        return Role.VIEWER if not key else (keys.role_of(key) or Role.VIEWER)
    client = _client(request)
    wait = throttle.retry_after(client)
    if wait is not None:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"too many failed API key attempts from {client}: retry in {wait} s",
            headers={"Retry-After": str(wait)},
        )
    if keys.operator is None and keys.viewer is None:
        raise _refuse(
            "no API key is configured on the server (set STILLPOINT_API_KEY); "
            "calls that need a key are disabled"
        )
    if not key:
        raise _refuse(f"missing API key: send it in the {API_KEY_HEADER} header")
    role = keys.role_of(key)
    if role is None:
        throttle.failed(client, f"wrong key on {request.method} {request.url.path}")
        raise _refuse(f"wrong API key in the {API_KEY_HEADER} header")
    if role < need:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"the viewer key cannot {request.method} {request.url.path}: "
            "use the operator key (STILLPOINT_API_KEY)",
        )
    return role
