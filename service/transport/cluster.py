"""zenoh's distributed primitives as the cluster uses them (still the only place that
talks to zenoh): liveliness tokens and their watchers, queryables served by a Python
thread, and queries (``get``) that return plain bytes.

A queryable's handler runs on its own thread (never on zenoh's), so it may be slow or
call the transport; what it raises becomes an error reply (:class:`QueryFailed` on the
querying side, with the text).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from service.transport.config import zenoh_reason
from service.transport.session import Transport, TransportError

log = logging.getLogger(__name__)

JSON = "application/json"


class QueryFailed(RuntimeError):
    """A queryable answered with an error (its message is the error text)."""


@dataclass(frozen=True, slots=True)
class Reply:
    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Request:
    """A query as a handler sees it: the concrete key asked for, its payload (or b"")."""

    key: str
    payload: bytes

    def json(self) -> Any:
        return json.loads(self.payload) if self.payload else None


Handler = Callable[[Request], "list[tuple[str, bytes]] | bytes | None"]
"""A queryable handler: the reply payload (on the query's key), a list of (key, payload)
replies, or None (no reply). An exception becomes an error reply."""


class Token:
    """A declared liveliness token; it disappears with :meth:`close` or with the session."""

    def __init__(self, token: zenoh.LivelinessToken, key: str) -> None:
        self._token: zenoh.LivelinessToken | None = token
        self.key = key

    def close(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError:
                log.debug("undeclaring token %s failed", self.key, exc_info=True)


class Watcher:
    """A liveliness subscriber: ``on_change(key, alive)`` for every token that appears or
    disappears under its key expression (the existing ones first, as appearing). The
    callback runs on a zenoh thread: it must be quick and not call zenoh."""

    def __init__(self, sub: zenoh.Subscriber[Any], key: str) -> None:
        self._sub: zenoh.Subscriber[Any] | None = sub
        self.key = key

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError:
                log.debug("undeclaring watcher %s failed", self.key, exc_info=True)


class Queryable:
    """A queryable whose queries a Python thread serves with ``handler`` (zenoh's callback
    only queues them)."""

    def __init__(self, transport: Transport, key: str, handler: Handler) -> None:
        self.key = key
        self._handler = handler
        self._queries: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=256)
        try:
            self._q: zenoh.Queryable[Any] | None = transport.session.declare_queryable(
                key, self._on_query
            )
        except zenoh.ZError as exc:
            raise TransportError(
                f"cannot declare queryable on {key!r}: {zenoh_reason(exc)}"
            ) from exc
        self._thread = threading.Thread(target=self._serve, name=f"queryable-{key}", daemon=True)
        self._thread.start()

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:  # unanswered: the querier times out
            log.warning("queryable %s: too many queries waiting, one dropped", self.key)

    def _serve(self) -> None:
        while True:
            query = self._queries.get()
            if query is None:
                return
            try:
                self._answer(query)
            except Exception:  # a failed reply (session closing) never kills the thread
                log.debug("replying on %s failed", self.key, exc_info=True)
            finally:
                del query  # dropping the query finalises it (the querier sees the end)

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        payload = query.payload
        request = Request(key, b"" if payload is None else payload.to_bytes())
        try:
            result = self._handler(request)
        except Exception as exc:
            query.reply_err(f"{type(exc).__name__}: {exc}")
            return
        if result is None:
            return
        replies = [(key, result)] if isinstance(result, bytes) else result
        for reply_key, body in replies:
            query.reply(reply_key, body)

    def close(self) -> None:
        q, self._q = self._q, None
        if q is not None:
            try:
                q.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError:
                log.debug("undeclaring queryable %s failed", self.key, exc_info=True)
            while True:  # unblock the thread even when the queue is full
                try:
                    self._queries.put(None, timeout=0.1)
                    break
                except queue.Full:
                    with contextlib.suppress(queue.Empty):
                        self._queries.get_nowait()
        if self._thread is not threading.current_thread():
            self._thread.join(2.0)


def declare_token(transport: Transport, key: str) -> Token:
    try:
        return Token(transport.session.liveliness().declare_token(key), key)
    except zenoh.ZError as exc:
        raise TransportError(
            f"cannot declare liveliness token {key!r}: {zenoh_reason(exc)}"
        ) from exc


def watch_liveliness(
    transport: Transport, key: str, on_change: Callable[[str, bool], None]
) -> Watcher:
    def on_sample(sample: zenoh.Sample) -> None:
        try:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            log.exception("liveliness callback on %s failed", key)

    try:
        sub = transport.session.liveliness().declare_subscriber(key, on_sample, history=True)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot watch liveliness of {key!r}: {exc}") from exc
    return Watcher(sub, key)


def get(
    transport: Transport,
    selector: str,
    payload: bytes | None = None,
    *,
    timeout: float = 2.0,
    all_replies: bool = False,
    remote_only: bool = False,
) -> list[Reply]:
    """Query ``selector``; the OK replies (raises QueryFailed when only errors came).
    ``all_replies``: every matching queryable answers (else zenoh's best match);
    ``remote_only``: not this session's own queryables (what the others know)."""
    target = zenoh.QueryTarget.ALL if all_replies else zenoh.QueryTarget.BEST_MATCHING
    where = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
    try:
        replies = transport.session.get(
            selector,
            target=target,
            payload=payload,
            timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=where,
        )
    except zenoh.ZError as exc:
        raise TransportError(f"cannot query {selector!r}: {zenoh_reason(exc)}") from exc
    ok: list[Reply] = []
    errors: list[str] = []
    for reply in replies:
        sample = reply.ok
        if sample is not None:
            ok.append(Reply(str(sample.key_expr), sample.payload.to_bytes()))
        elif reply.err is not None:
            errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
    if not ok and errors:
        raise QueryFailed(errors[0])
    return ok


def served(transport: Transport, key: str) -> bool:
    """Whether any queryable (this session's or another's) answers ``key`` now: zenoh's
    matching status of a querier on it, from the routing declarations, with no query."""
    try:
        querier = transport.session.declare_querier(key)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot declare a querier on {key!r}: {zenoh_reason(exc)}") from exc
    with querier:  # undeclared on exit
        status = querier.matching_status
        return bool(getattr(status, "matching", status))


def put(transport: Transport, key: str, payload: bytes) -> None:
    """One put on ``key`` from the session (no declared publisher)."""
    try:
        transport.session.put(key, payload, encoding=JSON)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot put on {key!r}: {zenoh_reason(exc)}") from exc


def live_tokens(transport: Transport, key: str, timeout: float = 1.0) -> list[str]:
    """The keys of the liveliness tokens alive now under ``key`` (a blocking query)."""
    try:
        replies = transport.session.liveliness().get(key, timeout=timeout)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot query liveliness of {key!r}: {zenoh_reason(exc)}") from exc
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]
