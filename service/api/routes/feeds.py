"""``/feeds``: create, list, read, update, delete feeds; reset the reference; stats; snapshots.

Routes are plain ``def`` functions: FastAPI runs them in its thread pool, so a manager call
that waits on a feed's lock or on the state file never blocks the event loop.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, Response, status

from service.api.deps import ManagerDep, RequireApiKey
from service.api.models import ErrorOut, FeedOut, ReferenceReset
from service.feeds.models import FeedPatch, FeedSpec, FeedStats, Which

router = APIRouter(prefix="/feeds", tags=["feeds"])

FeedId = Annotated[str, Path(min_length=1, max_length=63, description="feed id")]

Responses = dict[int | str, dict[str, Any]]
_NOT_FOUND: Responses = {404: {"model": ErrorOut, "description": "no such feed"}}
_AUTH: Responses = {401: {"model": ErrorOut, "description": "missing or wrong X-API-Key"}}
_INVALID: Responses = {422: {"model": ErrorOut, "description": "invalid body or parameter values"}}


@router.get("", response_model=list[FeedOut], summary="List feeds")
def list_feeds(manager: ManagerDep) -> list[FeedOut]:
    return [FeedOut.from_spec(s) for s in manager.list()]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=FeedOut,
    dependencies=[RequireApiKey],
    responses={**_AUTH, **_INVALID, 409: {"model": ErrorOut, "description": "id taken"}},
    summary="Create a feed",
)
def create_feed(spec: FeedSpec, manager: ManagerDep, response: Response) -> FeedOut:
    created = manager.create(spec)
    response.headers["Location"] = f"/feeds/{created.id}"
    return FeedOut.from_spec(created)


@router.get("/{feed_id}", response_model=FeedOut, responses=_NOT_FOUND, summary="Read a feed")
def get_feed(feed_id: FeedId, manager: ManagerDep) -> FeedOut:
    return FeedOut.from_spec(manager.get(feed_id))


@router.patch(
    "/{feed_id}",
    response_model=FeedOut,
    dependencies=[RequireApiKey],
    responses={**_AUTH, **_NOT_FOUND, **_INVALID},
    summary="Update a feed at runtime (engine and output are deep-merged)",
)
def update_feed(feed_id: FeedId, patch: FeedPatch, manager: ManagerDep) -> FeedOut:
    return FeedOut.from_spec(manager.update(feed_id, patch))


@router.delete(
    "/{feed_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[RequireApiKey],
    responses={**_AUTH, **_NOT_FOUND},
    summary="Delete a feed",
)
def delete_feed(feed_id: FeedId, manager: ManagerDep) -> Response:
    manager.delete(feed_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post(
    "/{feed_id}/reference",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=ReferenceReset,
    dependencies=[RequireApiKey],
    responses={**_AUTH, **_NOT_FOUND},
    summary="Reset the reference view to the current frame",
)
def reset_reference(feed_id: FeedId, manager: ManagerDep) -> ReferenceReset:
    manager.reset_reference(feed_id)
    return ReferenceReset(id=feed_id)


@router.get(
    "/{feed_id}/stats", response_model=FeedStats, responses=_NOT_FOUND, summary="Feed stats"
)
def feed_stats(feed_id: FeedId, manager: ManagerDep) -> FeedStats:
    return manager.stats(feed_id)


@router.get(
    "/{feed_id}/snapshot.jpg",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "the latest frame as JPEG"},
        **_NOT_FOUND,
        503: {"model": ErrorOut, "description": "no frame received yet"},
    },
    summary="Latest stabilized (or raw) frame as JPEG",
)
def snapshot(
    feed_id: FeedId,
    manager: ManagerDep,
    which: Annotated[Which, Query(description="stabilized output or raw input")] = "stabilized",
) -> Response:
    jpeg = manager.snapshot_jpeg(feed_id, which)
    if jpeg is None:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"feed {feed_id!r} has no {which} frame yet: is a publisher sending to it?",
            headers={"Retry-After": "1"},
        )
    return Response(content=jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})
