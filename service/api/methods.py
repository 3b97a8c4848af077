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


class AllowedMethodsMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    def _allowed(self, scope: Scope) -> set[str]:
        methods: set[str] = set()
        for route in scope["app"].router.routes:
            route_methods = getattr(route, "methods", None)
            if not route_methods:
                continue
            match, _ = route.matches({**scope, "method": next(iter(route_methods))})
            if match is Match.FULL:
                methods |= set(route_methods)
        return methods

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        allowed = self._allowed(scope)
        method = scope["method"]
        if not allowed or method in allowed:
            await self.app(scope, receive, send)
            return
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
