"""The command lines' value types (service/argtypes.py) and the demo's flags: a bad value is
a usage error naming the flag and the rule, never a traceback later (``--fps 0`` divided
by zero in the publisher; ``--width 10`` ran a demo the simulator cannot render)."""

from __future__ import annotations

import argparse

import pytest

from service.argtypes import at_least, between, endpoint, positive
from service.cli import main


def test_numbers() -> None:
    assert positive(float)("2.5") == 2.5 and positive(int)("3") == 3
    assert at_least(int, 16)("16") == 16 and between(int, 10, 100)("100") == 100
    for parse, text, says in [
        (positive(float), "0", "must be positive"),
        (positive(float), "-1", "must be positive"),
        (positive(float), "nan", "must be positive"),
        (positive(int), "2.5", "expected a whole number"),
        (positive(float), "abc", "expected a number"),
        (at_least(int, 16), "15", "must be at least 16"),
        (between(int, 10, 100), "101", "must be 10 to 100"),
        (between(int, 10, 100), "9", "must be 10 to 100"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=says):
            parse(text)


def test_endpoints() -> None:
    assert endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    with pytest.raises(argparse.ArgumentTypeError, match="not a zenoh endpoint"):
        endpoint("127.0.0.1:7447")


@pytest.mark.parametrize(
    ("flag", "says"),
    [
        ("--fps=0", "argument --fps: must be positive"),
        ("--width=10", "argument --width: must be at least 16"),
        ("--duration=-1", "argument --duration: must be positive"),
        ("--stats-every=0", "argument --stats-every: must be positive"),
        ("--zenoh-port=0", "argument --zenoh-port: must be at least 1"),
    ],
)
def test_the_demo_refuses_bad_flags_before_it_starts(
    capsys: pytest.CaptureFixture[str], flag: str, says: str
) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["demo", flag])
    assert exited.value.code == 2 and says in capsys.readouterr().err
