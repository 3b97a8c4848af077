"""405 and OPTIONS that tell the truth about a path's methods.

Starlette answers a method a path does not have with the ``Allow`` header of the first
route whose path matches, but ``/feeds/{id}`` is served by several routes (GET, PATCH,
DELETE), so that header lists one method only. This ASGI middleware collects the methods
of every route matching the path: a method outside them gets 405 with the full ``Allow``
header (JSON body, the API's error shape), and ``OPTIONS`` gets 204 with it.
"""

from __future__ import annotations

import json

from starlette.routing import Match
from starlette.types import ASGIApp, Receive, Scope, Send

METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


class AllowedMethodsMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    @staticmethod
    def _matches(scope: Scope, method: str) -> bool:
        probe = {**scope, "method": method}
        return any(route.matches(probe)[0] is Match.FULL for route in scope["app"].router.routes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self._matches(scope, scope["method"]):
            await self.app(scope, receive, send)
            return
        allowed = {m for m in METHODS if self._matches(scope, m)}
        if not allowed:  # no such path: the router answers 404
            await self.app(scope, receive, send)
            return
        method = scope["method"]
        allow = ", ".join(sorted(allowed | {"OPTIONS"}))
        if method == "OPTIONS":
            status, body = 204, b""
        else:
            status = 405
            body = json.dumps({"detail": f"method {method} not allowed; allowed: {allow}"}).encode()
        headers = [(b"allow", allow.encode()), (b"content-length", str(len(body)).encode())]
        if body:
            headers.append((b"content-type", b"application/json"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
