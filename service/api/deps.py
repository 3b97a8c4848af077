"""FastAPI dependencies, as ``Annotated`` aliases the route modules import.

The application keeps one :class:`ApiContext` on ``app.state.ctx`` (set by
``create_app``); nothing here is global.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from service.api.auth import API_KEY_HEADER, FailureThrottle, KeyRing, Role, authorize
from service.api.protocols import FeedService
from service.settings import Settings
from service.transport import Transport

__all__ = ["API_KEY_HEADER", "ApiContext", "ContextDep", "ManagerDep", "RequireApiKey"]

_api_key_header = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="the operator key (STILLPOINT_API_KEY) for calls that change state; the "
    "viewer key (STILLPOINT_VIEWER_KEY) or the operator key for reads, unless the API is "
    "bound to loopback. Also accepted as `Authorization: Bearer <key>`.",
)


@dataclass(frozen=True, slots=True)
class ApiContext:
    """Everything the routes share.

    keys: the configured operator and viewer keys and whether reads are open.
    throttle: failed key attempts per client (429 past the limit).
    transport: the service's zenoh transport (for /health), or None.
    """

    manager: FeedService
    settings: Settings
    keys: KeyRing
    throttle: FailureThrottle = field(default_factory=FailureThrottle)
    transport: Transport | None = None


def get_context(request: Request) -> ApiContext:
    ctx = request.app.state.ctx
    assert isinstance(ctx, ApiContext)
    return ctx


def get_manager(ctx: Annotated[ApiContext, Depends(get_context)]) -> FeedService:
    return ctx.manager


def require_operator(
    request: Request,
    ctx: Annotated[ApiContext, Depends(get_context)],
    _key: Annotated[str | None, Security(_api_key_header)],
) -> Role:
    """401 without the operator key, 403 with the viewer key, 429 while throttled."""
    return authorize(request, ctx.keys, ctx.throttle, Role.OPERATOR)


def require_viewer(
    request: Request,
    ctx: Annotated[ApiContext, Depends(get_context)],
    _key: Annotated[str | None, Security(_api_key_header)],
) -> Role:
    """Reads: open when the API is bound to loopback, else the viewer or operator key."""
    return authorize(request, ctx.keys, ctx.throttle, Role.VIEWER)


ContextDep = Annotated[ApiContext, Depends(get_context)]
ManagerDep = Annotated[FeedService, Depends(get_manager)]
RoleDep = Annotated[Role, Depends(require_viewer)]
# Use as a route dependency: ``dependencies=[RequireApiKey]`` (operator) or
# ``dependencies=[RequireViewer]`` (reads).
RequireApiKey = Depends(require_operator)
RequireViewer = Depends(require_viewer)
