"""FastAPI dependencies, as ``Annotated`` aliases the route modules import.

The application keeps one :class:`ApiContext` on ``app.state.ctx`` (set by
``create_app``); nothing here is global.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Annotated, TypeVar

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader
from pydantic import BaseModel

from service.api.auth import API_KEY_HEADER, FailureThrottle, KeyRing, Role, authorize
from service.api.protocols import FeedService
from service.api.readcache import ReadCache
from service.settings import Settings
from service.transport import Transport

__all__ = [
    "API_KEY_HEADER",
    "ApiContext",
    "ContextDep",
    "ManagerDep",
    "RawBody",
    "RequireApiKey",
    "RequireViewer",
    "validate_body",
]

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
    reads: ReadCache = field(default_factory=lambda: ReadCache(0.25))


async def get_context(request: Request) -> ApiContext:
    ctx = request.app.state.ctx
    assert isinstance(ctx, ApiContext)
    return ctx


async def get_manager(ctx: Annotated[ApiContext, Depends(get_context)]) -> FeedService:
    return ctx.manager


async def require_operator(
    request: Request,
    ctx: Annotated[ApiContext, Depends(get_context)],
    _key: Annotated[str | None, Security(_api_key_header)],
) -> Role:
    """401 without the operator key, 403 with the viewer key, 429 while throttled."""
    return authorize(request, ctx.keys, ctx.throttle, Role.OPERATOR)


async def require_viewer(
    request: Request,
    ctx: Annotated[ApiContext, Depends(get_context)],
    _key: Annotated[str | None, Security(_api_key_header)],
) -> Role:
    """Reads: open when the API is bound to loopback, else the viewer or operator key."""
    return authorize(request, ctx.keys, ctx.throttle, Role.VIEWER)


async def raw_body(request: Request) -> bytes:
    """The request body as sent (routes re-validate it strictly, see :data:`RawBody`)."""
    return await request.body()


_M = TypeVar("_M", bound=BaseModel)


def _integral_as_int(literal: str) -> float | int:
    value = float(literal)
    return int(value) if math.isfinite(value) and value.is_integer() else value


def validate_body(model: type[_M], raw: bytes) -> _M:
    """``raw`` validated as strictly as its JSON schema says: no ``0`` for a boolean, no
    ``"5"`` for a number (pydantic's strict JSON mode), but ``2.0`` is an integer, as in
    JSON Schema. Raises pydantic.ValidationError (422)."""
    try:
        data = json.loads(raw, parse_float=_integral_as_int)
    except (ValueError, RecursionError):
        return model.model_validate_json(raw, strict=True)  # raises the usual json_invalid
    return model.model_validate_json(json.dumps(data), strict=True)


ContextDep = Annotated[ApiContext, Depends(get_context)]
RawBody = Annotated[bytes, Depends(raw_body)]
"""The raw JSON body. FastAPI validates bodies in pydantic's lax mode (``0`` for a
boolean, ``"5"`` for an integer); routes validate ``RawBody`` again with
``model_validate_json(..., strict=True)``, so exactly what the schema allows is accepted."""
ManagerDep = Annotated[FeedService, Depends(get_manager)]
RoleDep = Annotated[Role, Depends(require_viewer)]
# Use as a route dependency: ``dependencies=[RequireApiKey]`` (operator) or
# ``dependencies=[RequireViewer]`` (reads).
RequireApiKey = Depends(require_operator)
RequireViewer = Depends(require_viewer)
