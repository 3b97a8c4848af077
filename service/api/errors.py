"""Map domain and validation errors to JSON answers ``{"detail": "<message>"}``
(:class:`~service.api.models.ErrorOut`, the one error schema of the API).

FeedNotFoundError -> 404, FeedExistsError -> 409, request or value validation -> 422
(with the field errors under ``errors``), FeedUnavailableError (a failed feed) and
TransportError (zenoh unavailable) -> 503, anything unexpected -> 500 (logged, no trace
leaked). A failing request never touches a feed: the manager validates before it changes.

:func:`responses` documents these answers on a route, so that every status a route can
return is in the OpenAPI schema with this body.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from service.api.models import ErrorOut
from service.api.readcache import Answer
from service.feeds.models import FeedExistsError, FeedNotFoundError, FeedUnavailableError
from service.transport import TransportError

log = logging.getLogger(__name__)

MAX_REPORTED_ERRORS = 10


def _location(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc if p not in ("body",)]
    return ".".join(parts) or "body"


def _summarise(errors: Iterable[Mapping[str, Any]]) -> tuple[str, list[dict[str, object]]]:
    """One readable line per field error, plus a JSON-safe copy of the errors."""
    lines: list[str] = []
    clean: list[dict[str, object]] = []
    for err in list(errors)[:MAX_REPORTED_ERRORS]:
        loc = _location(err.get("loc", ()))
        msg = str(err.get("msg", "invalid value"))
        if err.get("type") == "json_invalid":
            reason = (err.get("ctx") or {}).get("error", "")
            msg = f"request body is not valid JSON ({reason})" if reason else "invalid JSON"
            loc = "body"
        lines.append(f"{loc}: {msg}")
        clean.append({"loc": loc, "msg": msg, "type": str(err.get("type", ""))})
    return "invalid request: " + "; ".join(lines), clean


def _error(status: int, detail: str, **extra: object) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": detail, **extra})


async def _not_found(_: Request, exc: Exception) -> JSONResponse:
    return _error(404, str(exc) or "feed not found")


async def _exists(_: Request, exc: Exception) -> JSONResponse:
    return _error(409, str(exc) or "feed exists already")


async def _request_invalid(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    detail, errors = _summarise(exc.errors())
    return _error(422, detail, errors=errors)


async def _value_invalid(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ValidationError)
    detail, errors = _summarise(exc.errors(include_url=False))
    return _error(422, detail, errors=errors)


UNAVAILABLE_RETRY_AFTER_S = 5
"""``Retry-After`` of a 503 (a failed feed, zenoh unavailable)."""


def error_answer(status: int, detail: str, retry_after_s: int) -> Answer:
    """The body and ``Retry-After`` these handlers write, as a read-cache answer: for a
    cached read (``service.api.readcache``) whose errors are states that last (a feed
    without frames yet, a failed feed), so they are cached like its successes."""
    body = ErrorOut(detail=detail).model_dump_json(exclude_none=True).encode()
    return Answer(status, body, (("Retry-After", str(retry_after_s)),))


async def _unavailable(_: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(
        status_code=503,
        content={"detail": str(exc)},
        headers={"Retry-After": str(UNAVAILABLE_RETRY_AFTER_S)},
    )


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return _error(500, f"internal error: {type(exc).__name__}")


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers above on ``app``."""
    app.add_exception_handler(FeedNotFoundError, _not_found)
    app.add_exception_handler(FeedExistsError, _exists)
    app.add_exception_handler(RequestValidationError, _request_invalid)
    app.add_exception_handler(ValidationError, _value_invalid)
    app.add_exception_handler(FeedUnavailableError, _unavailable)
    app.add_exception_handler(TransportError, _unavailable)
    app.add_exception_handler(Exception, _unexpected)


STATUS_DESCRIPTIONS: dict[int, str] = {
    400: "the body could not be parsed at all (not UTF-8 JSON)",
    401: "missing or wrong API key (X-API-Key or Authorization: Bearer)",
    403: "the viewer key cannot do this: use the operator key",
    404: "no feed with this id",
    409: "conflict with the current state (see detail)",
    413: "request body over 64 KiB",
    422: "invalid body, parameter or value; `errors` lists each field",
    429: "too many failed API key attempts from this client: see Retry-After",
    501: "this feed manager offers no frame versions or history",
    503: "unavailable: the feed has failed, or zenoh is not reachable (see detail)",
}


def responses(*codes: int, **described: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for a route: each code with the ErrorOut body and its standard
    description (``described`` overrides one, as ``_409="..."``)."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        text = described.get(f"_{code}", STATUS_DESCRIPTIONS[code])
        out[code] = {"model": ErrorOut, "description": text}
    return out
