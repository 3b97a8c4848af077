"""The key patterns of the API agree exactly with zenoh's own KeyExpr."""

from __future__ import annotations

import re

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from service.transport.keys import KEY_EXPR_PATTERN, KEY_PATTERN, check_key_expr, intersects


def _zenoh_accepts(key: str) -> bool:
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError:
        return False
    return True


@settings(max_examples=300, deadline=None)
@given(st.from_regex(KEY_EXPR_PATTERN, fullmatch=True))
def test_every_string_the_pattern_allows_is_a_zenoh_key_expr(key: str) -> None:
    assert check_key_expr(key) == key


_chunks = st.sampled_from(["a", "b1", "*", "**", "x.y", "-", "a*", "$*", "@a", ""])


@settings(max_examples=400, deadline=None)
@given(st.lists(_chunks, min_size=1, max_size=5).map("/".join))
def test_the_pattern_refuses_what_zenoh_refuses(key: str) -> None:
    if re.fullmatch(KEY_EXPR_PATTERN, key):
        assert _zenoh_accepts(key)
    elif "@" not in key and "$" not in key:
        assert not _zenoh_accepts(key), key  # only '@' and '$' are refused beyond zenoh


@pytest.mark.parametrize("key", ["a/**/**", "**/*", "a*", "a//b", "/a", "@a", "a/@b", "a b"])
def test_refused_keys(key: str) -> None:
    assert not re.fullmatch(KEY_EXPR_PATTERN, key)


def test_output_keys_have_no_wildcards() -> None:
    assert re.fullmatch(KEY_PATTERN, "stillpoint/cam1")
    assert not re.fullmatch(KEY_PATTERN, "stillpoint/*")
    assert not re.fullmatch(KEY_PATTERN, "@a")


def test_check_key_expr_gives_one_line() -> None:
    with pytest.raises(ValueError, match="canon") as info:
        check_key_expr("a/**/**")
    assert "\n" not in str(info.value) and ".rs" not in str(info.value)


def test_intersects() -> None:
    assert intersects("stillpoint/**", "stillpoint/x/meta")
    assert not intersects("stillpoint/*/raw", "stillpoint/x/meta")
