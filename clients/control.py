"""Control CLI over the REST API: ``python -m clients.control feeds <action> ...``.

Actions: list, create, get, update, delete, reset, stats, snapshot. Answers are printed
as JSON on stdout; errors as one line on stderr with exit status 1 (2 for usage errors).
The server URL and API key come from ``--url`` / ``--api-key`` or the environment
(``STILLPOINT_URL``, ``STILLPOINT_API_KEY``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from clients.sdk import DEFAULT_URL, ApiError, ApiUnavailableError, StillpointClient
from service.engine.config import BorderMode, Method
from service.feeds.models import FeedPatch, FeedSpec, deep_merge
from service.feeds.store import one_line


class UsageError(Exception):
    """Bad command-line values (exit status 2)."""


def parse_assignments(items: Sequence[str]) -> dict[str, Any]:
    """``["engine.tracker.max_corners=300", "output.encoding=gray8"]`` -> nested dict.

    Values are read as JSON when they parse (numbers, booleans, null, objects), else kept
    as strings.
    """
    tree: dict[str, Any] = {}
    for item in items:
        path, sep, raw = item.partition("=")
        if not sep or not path:
            raise UsageError(f"--set expects KEY.PATH=VALUE, got {item!r}")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = tree
        *parents, leaf = path.split(".")
        for part in parents:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise UsageError(f"--set {item!r} conflicts with an earlier value")
            node = child
        node[leaf] = value
    return tree


def _read_json(source: str) -> dict[str, Any]:
    text = sys.stdin.read() if source == "-" else Path(source).read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{source}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise UsageError(f"{source}: expected a JSON object")
    return data


def _body(args: argparse.Namespace, with_id: bool) -> dict[str, Any]:
    """The request body from --file, the shortcut flags and --set (later wins)."""
    body: dict[str, Any] = _read_json(args.file) if args.file else {}
    if with_id:
        body["id"] = args.feed_id
    flags: dict[str, Any] = {}
    if args.input_key is not None:
        flags["input_key"] = args.input_key
    if args.output_prefix is not None:
        flags["output_prefix"] = args.output_prefix
    engine = {k: v for k, v in (("method", args.method), ("border", args.border)) if v}
    if engine:
        flags["engine"] = engine
    return deep_merge(deep_merge(body, flags), parse_assignments(args.set or []))


def _print(value: BaseModel | list[BaseModel] | dict[str, Any]) -> None:
    if isinstance(value, list):
        data: Any = [v.model_dump(mode="json") for v in value]
    elif isinstance(value, BaseModel):
        data = value.model_dump(mode="json")
    else:
        data = value
    print(json.dumps(data, indent=2))


def _cmd_list(api: StillpointClient, _: argparse.Namespace) -> None:
    _print(list(api.list_feeds()))


def _cmd_create(api: StillpointClient, args: argparse.Namespace) -> None:
    _print(api.create_feed(FeedSpec.model_validate(_body(args, with_id=True))))


def _cmd_get(api: StillpointClient, args: argparse.Namespace) -> None:
    _print(api.get_feed(args.feed_id))


def _cmd_update(api: StillpointClient, args: argparse.Namespace) -> None:
    body = _body(args, with_id=False)
    if not body:
        raise UsageError("nothing to update: give --method, --border, --set or --file")
    _print(api.update_feed(args.feed_id, FeedPatch.model_validate(body)))


def _cmd_delete(api: StillpointClient, args: argparse.Namespace) -> None:
    api.delete_feed(args.feed_id)
    _print({"id": args.feed_id, "deleted": True})


def _cmd_reset(api: StillpointClient, args: argparse.Namespace) -> None:
    api.reset_reference(args.feed_id)
    _print({"id": args.feed_id, "reference": "reset requested"})


def _cmd_calibrate(api: StillpointClient, args: argparse.Namespace) -> None:
    _print(api.adopt_calibration(args.feed_id, freeze=args.freeze))


def _cmd_stats(api: StillpointClient, args: argparse.Namespace) -> None:
    _print(api.stats(args.feed_id))


def _cmd_snapshot(api: StillpointClient, args: argparse.Namespace) -> None:
    jpeg = api.snapshot(args.feed_id, "raw" if args.raw else "stabilized")
    out = Path(args.output or f"{args.feed_id}.jpg")
    out.write_bytes(jpeg)
    _print({"id": args.feed_id, "file": str(out), "bytes": len(jpeg)})


Handler = Callable[[StillpointClient, argparse.Namespace], None]


def _add_spec_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input-key", help="raw frames key expression")
    p.add_argument("--output-prefix", help="publish under <prefix>/stabilized and /meta")
    p.add_argument("--method", choices=[m.value for m in Method], help="engine method")
    p.add_argument("--border", choices=[b.value for b in BorderMode], help="border policy")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY.PATH=VALUE",
        help="any field, e.g. engine.tracker.max_corners=300 (repeatable)",
    )
    p.add_argument("--file", metavar="JSON", help="read the body from a JSON file ('-': stdin)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.control", description=__doc__)
    parser.add_argument("--url", default=os.environ.get("STILLPOINT_URL", DEFAULT_URL))
    parser.add_argument(
        "--api-key",
        default=os.environ.get("STILLPOINT_API_KEY"),
        help="X-API-Key for mutating calls (default: $STILLPOINT_API_KEY)",
    )
    parser.add_argument("--timeout", type=float, default=10.0, help="per request, seconds")
    resource = parser.add_subparsers(dest="resource", required=True, metavar="RESOURCE")
    feeds = resource.add_parser("feeds", help="manage feeds")
    action = feeds.add_subparsers(dest="action", required=True, metavar="ACTION")

    def add(name: str, handler: Handler, help_text: str, with_id: bool = True) -> Any:
        p = action.add_parser(name, help=help_text)
        if with_id:
            p.add_argument("feed_id", metavar="ID")
        p.set_defaults(handler=handler)
        return p

    add("list", _cmd_list, "list feeds", with_id=False)
    _add_spec_flags(add("create", _cmd_create, "create a feed"))
    add("get", _cmd_get, "show a feed")
    _add_spec_flags(add("update", _cmd_update, "change a feed at runtime"))
    add("delete", _cmd_delete, "delete a feed")
    add("reset", _cmd_reset, "reset the reference to the current frame")
    cal = add("calibrate", _cmd_calibrate, "adopt the online calibration as the camera model")
    cal.add_argument("--freeze", action="store_true", help="and freeze the calibration")
    add("stats", _cmd_stats, "rolling statistics")
    snap = add("snapshot", _cmd_snapshot, "save the latest frame as JPEG")
    snap.add_argument("-o", "--output", help="file to write (default: <ID>.jpg)")
    snap.add_argument("--raw", action="store_true", help="the raw input instead")
    return parser


def main(argv: Sequence[str] | None = None, *, client: StillpointClient | None = None) -> int:
    """Run one control command; returns the exit status (0 ok, 1 API error, 2 usage).

    client: an already configured client (tests); by default one is built from the flags.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    api = client or StillpointClient(args.url, args.api_key, timeout=args.timeout)
    try:
        args.handler(api, args)
    except ValidationError as exc:  # refused locally, by the same models the API uses
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    except (UsageError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ApiError as exc:
        print(f"error: {exc.status}: {exc.detail}", file=sys.stderr)
        return 1
    except ApiUnavailableError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if client is None:
            api.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
