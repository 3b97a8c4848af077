"""``/metrics``: Prometheus text exposition (scrape target)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

from service.api.deps import RequireViewer
from service.api.errors import responses

router = APIRouter(tags=["metrics"])


@router.get(
    "/metrics",
    response_class=Response,
    dependencies=[RequireViewer],
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}, **responses(401, 429)},
    summary="Prometheus metrics of every feed and of the process",
)
def metrics(request: Request) -> Response:
    registry = request.app.state.metrics_registry
    assert isinstance(registry, CollectorRegistry)
    return Response(content=generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
