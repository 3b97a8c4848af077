"""``/feeds``: create, list, read, update, delete feeds; reset the reference; stats; snapshots.

Routes are plain ``def`` functions: FastAPI runs them in its thread pool, so a manager call
that waits on a feed's lock or on the state file never blocks the event loop. Every status
a route can answer is documented on it (:func:`service.api.errors.responses`).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Response, status

from service.api.deps import (
    ApiContext,
    ContextDep,
    ManagerDep,
    RawBody,
    RequireApiKey,
    RequireViewer,
    validate_body,
)
from service.api.errors import UNAVAILABLE_RETRY_AFTER_S, error_answer, responses
from service.api.models import FeedOut, ReferenceReset
from service.api.protocols import RevisionSource
from service.api.readcache import Answer
from service.feeds.meta import adopted_camera
from service.feeds.models import (
    FEED_ID_PATTERN,
    FeedPatch,
    FeedSpec,
    FeedStats,
    FeedUnavailableError,
    Which,
)

router = APIRouter(prefix="/feeds", tags=["feeds"])

FeedId = Annotated[
    str, Path(min_length=1, max_length=63, pattern=FEED_ID_PATTERN, description="feed id")
]

# who may call: reads need the viewer key (or none on loopback), changes the operator key
_READ = (401, 422, 429)
_WRITE = (401, 403, 413, 422, 429)
_BODY = (400,)  # a body that is not UTF-8 JSON at all
_UNAVAILABLE = "the feed has failed (detail says why), or zenoh is not reachable"


@router.get(
    "",
    response_model=list[FeedOut],
    dependencies=[RequireViewer],
    responses=responses(*_READ),
    summary="List feeds",
)
def list_feeds(manager: ManagerDep) -> list[FeedOut]:
    return [FeedOut.from_spec(s) for s in manager.list()]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=FeedOut,
    dependencies=[RequireApiKey],
    responses=responses(
        *_BODY,
        *_WRITE,
        409,
        503,
        _409="the id or the output prefix is taken, the input key overlaps a feed's "
        "outputs, or the feed limit is reached",
        _503="zenoh is not reachable: the feed could not subscribe",
    ),
    summary="Create a feed",
)
def create_feed(spec: FeedSpec, raw: RawBody, manager: ManagerDep, response: Response) -> FeedOut:
    spec = validate_body(FeedSpec, raw)  # exactly what the schema allows
    created = manager.create(spec)
    response.headers["Location"] = f"/feeds/{created.id}"
    return FeedOut.from_spec(created)


@router.get(
    "/{feed_id}",
    response_model=FeedOut,
    dependencies=[RequireViewer],
    responses=responses(*_READ, 404),
    summary="Read a feed",
)
def get_feed(feed_id: FeedId, manager: ManagerDep) -> FeedOut:
    return FeedOut.from_spec(manager.get(feed_id))


@router.patch(
    "/{feed_id}",
    response_model=FeedOut,
    dependencies=[RequireApiKey],
    responses=responses(
        *_BODY,
        *_WRITE,
        404,
        409,
        503,
        _409="the new output prefix is taken or the input key overlaps a feed's outputs",
        _503=_UNAVAILABLE,
    ),
    summary="Update a feed at runtime (engine, output and input are deep-merged)",
)
def update_feed(
    feed_id: FeedId, patch: FeedPatch, raw: RawBody, manager: ManagerDep, ctx: ContextDep
) -> FeedOut:
    patch = validate_body(FeedPatch, raw)  # exactly what the schema allows
    updated = manager.update(feed_id, patch)
    ctx.reads.invalidate()
    return FeedOut.from_spec(updated)


@router.delete(
    "/{feed_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[RequireApiKey],
    responses=responses(*_WRITE, 404),
    summary="Delete a feed (also a failed one)",
)
def delete_feed(feed_id: FeedId, manager: ManagerDep, ctx: ContextDep) -> Response:
    manager.delete(feed_id)
    ctx.reads.invalidate()  # a change is visible at once in stats and health
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post(
    "/{feed_id}/reference",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=ReferenceReset,
    dependencies=[RequireApiKey],
    responses=responses(*_WRITE, 404, 503, _503="the feed has failed (detail says why)"),
    summary="Reset the reference view to the current frame",
)
def reset_reference(feed_id: FeedId, manager: ManagerDep) -> ReferenceReset:
    manager.reset_reference(feed_id)
    return ReferenceReset(id=feed_id)


@router.post(
    "/{feed_id}/calibration",
    response_model=FeedOut,
    dependencies=[RequireApiKey],
    responses=responses(
        *_WRITE,
        404,
        409,
        503,
        _409="the feed has no calibration estimate yet (no IMU, engine.gyro.calibrate off, "
        "or no update so far), or an estimate lies outside the camera model's bounds",
        _503=_UNAVAILABLE,
    ),
    summary="Adopt the online calibration into the feed's camera model (persisted)",
)
def adopt_calibration(
    feed_id: FeedId,
    manager: ManagerDep,
    ctx: ContextDep,
    freeze: Annotated[
        bool, Query(description="also freeze the online calibration (engine.gyro.freeze)")
    ] = False,
) -> FeedOut:
    """The online calibration's current estimate (``stats.imu.calibration``: focal,
    principal point, t_r, t_d, b_g, q_c) becomes the feed's ``engine.camera``, persisted
    like a PATCH: a restarted or moved feed starts from it instead of the rough start."""
    spec = manager.get(feed_id)
    stats = manager.stats(feed_id)
    imu = stats.imu
    cal = None if imu is None else imu.calibration
    if cal is None or cal.updates == 0:
        why = "no IMU received" if imu is None else "no update so far" if cal else "calibrate off"
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"feed {feed_id!r} has no calibration estimate yet ({why})"
        )
    try:
        size = None if stats.width is None or stats.height is None else (stats.width, stats.height)
        camera = adopted_camera(spec.engine.camera, cal, size)
    except ValueError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot adopt the estimate: {exc}") from exc
    engine: dict[str, object] = {"camera": camera.model_dump(mode="json")}
    if freeze:
        engine["gyro"] = {"freeze": True}
    updated = manager.update(feed_id, FeedPatch.model_validate({"engine": engine}))
    ctx.reads.invalidate()
    return FeedOut.from_spec(updated)


def _revision(ctx: ApiContext, feed_id: str) -> object:
    """The feed definition's version where it can change outside this API (a cluster's other
    control planes), else None: writes through this API invalidate the cache themselves."""
    manager = ctx.manager
    return manager.revision(feed_id) if isinstance(manager, RevisionSource) else None


@router.get(
    "/{feed_id}/stats",
    response_model=FeedStats,
    dependencies=[RequireViewer],
    responses=responses(*_READ, 404),
    summary="Feed stats (state, lock, rates, counters)",
)
async def feed_stats(feed_id: FeedId, ctx: ContextDep) -> Response:
    # answered from the read cache (service.api.readcache): at most 1 s old
    def compute() -> Answer:
        return Answer(200, ctx.manager.stats(feed_id).model_dump_json().encode())

    answer = await ctx.reads.get(("stats", feed_id), compute, _revision(ctx, feed_id))
    return Response(answer.body, status_code=answer.status, media_type="application/json")


@router.get(
    "/{feed_id}/snapshot.jpg",
    response_class=Response,
    dependencies=[RequireViewer],
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "the latest frame as JPEG"},
        **responses(*_READ, 404, 409, _409="the feed has no frame yet (see Retry-After)"),
    },
    summary="Latest stabilized (or raw) frame as JPEG",
)
async def snapshot(
    feed_id: FeedId,
    ctx: ContextDep,
    which: Annotated[Which, Query(description="stabilized output or raw input")] = "stabilized",
) -> Response:
    # answered from the read cache (service.api.readcache): at most 1 s old, the "no frame
    # yet" and "failed" answers too (dashboards keep polling a feed whose camera is not up:
    # a raised error is not cached, and every such request would wait for its own look)
    def compute() -> Answer:
        try:
            jpeg = ctx.manager.snapshot_jpeg(feed_id, which)
        except FeedUnavailableError as exc:
            return error_answer(503, str(exc), UNAVAILABLE_RETRY_AFTER_S)
        if jpeg is None:
            detail = f"feed {feed_id!r} has no {which} frame yet: is a publisher sending to it?"
            return error_answer(409, detail, retry_after_s=1)
        return Answer(200, jpeg, (("Cache-Control", "no-store"),))

    answer = await ctx.reads.get(("snapshot", feed_id, which), compute, _revision(ctx, feed_id))
    media = "image/jpeg" if answer.status == 200 else "application/json"
    return Response(answer.body, answer.status, dict(answer.headers), media_type=media)
