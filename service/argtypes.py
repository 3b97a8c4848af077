"""argparse value types shared by the command lines (``stillpoint ...`` and ``clients``):
a bad value is a usage error (exit 2) that names the flag and the rule."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeVar

from service.transport.config import check_endpoint

N = TypeVar("N", int, float)


def at_least(
    kind: type[N], low: N, *, strict: bool = False, rule: str | None = None
) -> Callable[[str], N]:
    """A number of ``kind`` at least ``low`` (above it with ``strict``); ``rule`` words the
    error."""
    said = rule or (f"above {low}" if strict else f"at least {low}")

    def parse(text: str) -> N:
        try:
            value = kind(text)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < low or (strict and value == low) or value != value:  # NaN too
            raise argparse.ArgumentTypeError(f"must be {said}, got {text}")
        return value

    return parse


def between(kind: type[N], low: N, high: N) -> Callable[[str], N]:
    """A number of ``kind`` from ``low`` to ``high``."""
    floor = at_least(kind, low, rule=f"{low} to {high}")

    def parse(text: str) -> N:
        value = floor(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be {low} to {high}, got {text}")
        return value

    return parse


def positive(kind: type[N]) -> Callable[[str], N]:
    """A number of ``kind`` above 0."""
    return at_least(kind, kind(0), strict=True, rule="positive")


def endpoint(text: str) -> str:
    """A zenoh endpoint (``<protocol>/<address>``)."""
    try:
        return check_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
