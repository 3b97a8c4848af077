"""``/health``: liveness and readiness for the compose healthcheck.

200 with ``status: ok`` when the zenoh session is open (in client mode: connected to at
least one router) and no feed has failed; 503 with the same body, ``status: degraded``
and the ``reasons`` otherwise (so ``curl -f`` and the compose healthcheck fail). A
stalled feed (no input) is reported but does not degrade: the service is fine, the
camera is not.
Worker liveness comes from the manager's ``workers_alive()`` when it offers one
(:class:`~service.api.protocols.WorkerHealthSource`); otherwise ``alive`` is null and
only zenoh decides.
"""

from __future__ import annotations

from fastapi import APIRouter, Response

from service import __version__
from service.api.deps import ApiContext, ContextDep
from service.api.models import CapacityOut, FeedWorkerHealth, Health, ZenohHealth
from service.api.protocols import CapacitySource, ProblemSource, WorkerHealthSource
from service.api.readcache import Answer
from service.feeds.models import FeedNotFoundError, FeedState

router = APIRouter(tags=["health"])


def _zenoh(ctx: ApiContext) -> ZenohHealth:
    transport = ctx.transport
    if transport is None or not transport.is_open:
        return ZenohHealth(open=False)
    try:
        session = transport.session
        if session.is_closed():
            return ZenohHealth(open=False)
        info = session.info
        return ZenohHealth(
            open=True,
            zid=str(info.zid()),
            routers=len(list(info.routers_zid())),
            peers=len(list(info.peers_zid())),
        )
    except Exception:  # a closing session may raise from any accessor
        return ZenohHealth(open=False)


def _workers(ctx: ApiContext) -> list[FeedWorkerHealth]:
    manager = ctx.manager
    alive = manager.workers_alive() if isinstance(manager, WorkerHealthSource) else {}
    out: list[FeedWorkerHealth] = []
    for spec in manager.list():
        try:
            s = manager.stats(spec.id)
        except FeedNotFoundError:  # deleted meanwhile
            continue
        out.append(
            FeedWorkerHealth(
                id=spec.id,
                alive=alive.get(spec.id),
                state=s.state,
                seconds_since_last_frame=s.seconds_since_last_frame,
                frames_processed=s.frames_processed,
                last_error=s.failure or s.last_error,
            )
        )
    return out


def _reasons(ctx: ApiContext, zenoh: ZenohHealth, feeds: list[FeedWorkerHealth]) -> list[str]:
    reasons: list[str] = []
    if not zenoh.open:
        reasons.append("the zenoh session is closed")
    elif ctx.settings.zenoh_mode == "client" and zenoh.routers == 0:
        reasons.append("client mode and no zenoh router is reachable")
    for f in feeds:
        if f.state is FeedState.WAITING and f.alive is not True:  # no worker runs it yet
            reasons.append(f"feed {f.id!r} is waiting: {f.last_error or 'no worker runs it yet'}")
        elif f.alive is False or f.state is FeedState.FAILED:
            reasons.append(f"feed {f.id!r} has failed: {f.last_error or 'worker threads dead'}")
    if isinstance(ctx.manager, ProblemSource):
        reasons.extend(ctx.manager.problems())
    return reasons


@router.get(
    "/health",
    response_model=Health,
    responses={
        503: {
            "model": Health,
            "description": "degraded: zenoh closed, no router in client mode, a feed failed",
        }
    },
    summary="Service health (zenoh session, feed workers, capacity)",
)
async def health(ctx: ContextDep) -> Response:
    # answered from the read cache (service.api.readcache): at most 1 s old
    answer = await ctx.reads.get("health", lambda: _health(ctx))
    return Response(answer.body, status_code=answer.status, media_type="application/json")


def _health(ctx: ApiContext) -> Answer:
    zenoh = _zenoh(ctx)
    feeds = _workers(ctx)
    reasons = _reasons(ctx, zenoh, feeds)
    ok = not reasons
    capacity = None
    if isinstance(ctx.manager, CapacitySource):
        capacity = CapacityOut.model_validate(ctx.manager.capacity(), from_attributes=True)
    body = Health(
        status="ok" if ok else "degraded",
        version=__version__,
        reasons=reasons,
        zenoh=zenoh,
        feeds=feeds,
        capacity=capacity,
    )
    return Answer(200 if ok else 503, body.model_dump_json().encode())
