"""The per-frame meta message of a feed, as a pure function of what the worker knows."""

from __future__ import annotations

import numpy as np

from service.engine.result import FrameResult
from service.transport import FrameMeta, Message
from service.transport.wire import DecodedFrame


def correction_px(result: FrameResult) -> float:
    """Mean displacement (px) of the frame corners under the applied warp."""
    return float(np.mean(np.linalg.norm(result.corners, axis=1)))


def build_meta(
    *,
    feed: str,
    index: int,
    result: FrameResult,
    frame: DecodedFrame,
    message: Message,
    reference_index: int | None,
    engine_ms: float,
    latency_ms: float,
    mpvd: float | None,
    worker: str | None = None,
) -> FrameMeta:
    """The meta of docs/WIRE.md for processed frame number ``index`` of ``feed``.

    result: the engine's result; frame: the decoded input (its attachment gives the source
    index and timestamp); message: the received sample (reception time); reference_index:
    the engine's reference frame (None before it has one); engine_ms: engine time of this
    frame; latency_ms: receive -> publish; mpvd: the feed's running mpvd, or None; worker:
    the cluster worker that processed it (None in a single process).
    """
    fields: dict[str, object] = {
        **result.scalars(),
        # the meta's index counts the feed's processed frames, not the engine's
        "feed": feed,
        "index": index,
        "source_index": frame.header.index,
        "source_ts": frame.header.ts,
        "received_ts": message.received,
        "width": frame.width,
        "height": frame.height,
        "warp": result.warp.tolist(),
        "corners": result.corners.tolist(),
        "correction_px": correction_px(result),
        "reference_index": reference_index,
        "engine_ms": engine_ms,
        "latency_ms": latency_ms,
        "mpvd": mpvd,
    }
    if worker is not None:
        fields["worker"] = worker
    return FrameMeta.model_validate(fields)
