"""A small typed Python SDK over Stillpoint's REST API (httpx).

>>> with StillpointClient("http://127.0.0.1:8000", api_key="...") as api:
...     api.create_feed(FeedSpec(id="cam1"))
...     api.update_feed("cam1", FeedPatch(engine={"method": "stabkal-per"}))
...     jpeg = api.snapshot("cam1")

Every non-2xx answer raises :class:`ApiError` carrying the status and the server's
``detail`` message; an unreachable server raises :class:`ApiUnavailableError`.
"""

from __future__ import annotations

import time
from typing import Any

import httpx

from service.api.models import FeedOut, Health
from service.feeds.models import FeedPatch, FeedSpec, FeedStats, Which

DEFAULT_URL = "http://127.0.0.1:8000"
API_KEY_HEADER = "X-API-Key"


class ApiError(Exception):
    """The server answered with an error status; ``detail`` is its message."""

    def __init__(self, status: int, detail: str, method: str, path: str) -> None:
        super().__init__(f"{method} {path} -> {status}: {detail}")
        self.status = status
        self.detail = detail


class ApiUnavailableError(Exception):
    """The server could not be reached (connection refused, timeout, ...)."""


def _detail(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        return response.text.strip() or response.reason_phrase
    if isinstance(body, dict) and "detail" in body:
        return str(body["detail"])
    return str(body)


class StillpointClient:
    """Synchronous client of one Stillpoint service.

    base_url: e.g. ``http://127.0.0.1:8000``. api_key: sent as ``X-API-Key`` on every
    call (the server needs it for POST, PATCH and DELETE). timeout: per request, seconds.
    transport: an httpx transport to use instead of the network (tests of the app).
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        *,
        timeout: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {API_KEY_HEADER: api_key} if api_key else {}
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"), headers=headers, timeout=timeout, transport=transport
        )

    def __enter__(self) -> StillpointClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # -- plumbing -----------------------------------------------------------------------
    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ApiUnavailableError(
                f"cannot reach {self._http.base_url}{path}: {exc or type(exc).__name__}"
            ) from exc
        if response.is_error:
            raise ApiError(response.status_code, _detail(response), method, path)
        return response

    # -- service ------------------------------------------------------------------------
    def health(self) -> Health:
        """``GET /health``; raises ApiError(503) with the body when degraded."""
        return Health.model_validate(self._request("GET", "/health").json())

    def wait_healthy(self, timeout_s: float = 30.0, interval_s: float = 0.2) -> Health:
        """Poll ``/health`` until it answers 200 or ``timeout_s`` passes (then re-raise)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.health()
            except (ApiError, ApiUnavailableError):
                if time.monotonic() >= deadline:
                    raise
            time.sleep(interval_s)

    def metrics(self) -> str:
        """``GET /metrics``: Prometheus text exposition."""
        return self._request("GET", "/metrics").text

    # -- feeds --------------------------------------------------------------------------
    def list_feeds(self) -> list[FeedOut]:
        return [FeedOut.model_validate(f) for f in self._request("GET", "/feeds").json()]

    def create_feed(self, spec: FeedSpec) -> FeedOut:
        body = spec.model_dump(mode="json", exclude_unset=True)
        return FeedOut.model_validate(self._request("POST", "/feeds", json=body).json())

    def get_feed(self, feed_id: str) -> FeedOut:
        return FeedOut.model_validate(self._request("GET", f"/feeds/{feed_id}").json())

    def update_feed(self, feed_id: str, patch: FeedPatch | dict[str, Any]) -> FeedOut:
        """PATCH a feed; ``patch`` is a FeedPatch or its JSON as a dict (sent as is, so the
        server validates it)."""
        body = (
            patch.model_dump(mode="json", exclude_unset=True)
            if isinstance(patch, FeedPatch)
            else patch
        )
        return FeedOut.model_validate(self._request("PATCH", f"/feeds/{feed_id}", json=body).json())

    def delete_feed(self, feed_id: str) -> None:
        self._request("DELETE", f"/feeds/{feed_id}")

    def reset_reference(self, feed_id: str) -> None:
        self._request("POST", f"/feeds/{feed_id}/reference")

    def adopt_calibration(self, feed_id: str, freeze: bool = False) -> FeedOut:
        """Make the feed's online calibration estimate its camera model (persisted); with
        ``freeze`` also freeze the calibration. ApiError(409) while there is none."""
        params = {"freeze": "true"} if freeze else None
        response = self._request("POST", f"/feeds/{feed_id}/calibration", params=params)
        return FeedOut.model_validate(response.json())

    def stats(self, feed_id: str) -> FeedStats:
        return FeedStats.model_validate(self._request("GET", f"/feeds/{feed_id}/stats").json())

    def snapshot(self, feed_id: str, which: Which = "stabilized") -> bytes:
        """The latest frame as JPEG bytes; ApiError(409) when none has arrived yet."""
        response = self._request("GET", f"/feeds/{feed_id}/snapshot.jpg", params={"which": which})
        return response.content


__all__ = ["DEFAULT_URL", "ApiError", "ApiUnavailableError", "StillpointClient"]
