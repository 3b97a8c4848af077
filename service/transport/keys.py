"""zenoh key expressions as the feeds use them: the exact patterns the API accepts, and
checks by zenoh's own ``KeyExpr`` (canonical form, intersection).

The patterns are the contract of ``docs/API.md`` and of the OpenAPI schema: a string
matches ``KEY_EXPR_PATTERN`` exactly when zenoh accepts it as a canonical key expression
over the characters we allow (``tests/transport/test_keys.py`` checks this property), so
the schema and the validation agree. ``@`` (zenoh's verbatim chunks and admin space),
``$``, ``#``, ``?`` and whitespace are refused.
"""

from __future__ import annotations

import zenoh

_LITERAL = r"[A-Za-z0-9_.\-]+"
# a unit is a literal chunk, `*`, or `**` followed by a literal chunk (canonical form never
# has `**/**` or `**/*`); a trailing `**` may close the expression
_UNIT = rf"(?:{_LITERAL}|\*|\*\*/{_LITERAL})"
KEY_EXPR_PATTERN = rf"^(?:{_UNIT}(?:/{_UNIT})*(?:/\*\*)?|\*\*)$"
"""A canonical zenoh key expression with wildcards (``*``, ``**``), e.g. ``cams/*/jpeg``."""
KEY_PATTERN = rf"^{_LITERAL}(?:/{_LITERAL})*$"
"""A key expression without wildcards, e.g. an output prefix ``stillpoint/cam1``."""


def check_key_expr(key: str) -> str:
    """``key`` when zenoh accepts it as a canonical key expression; else ValueError."""
    try:
        zenoh.KeyExpr(key)
    except (zenoh.ZError, ValueError, TypeError) as exc:
        raise ValueError(f"not a zenoh key expression: {exc}".split(" at /")[0]) from None
    return key


def intersects(a: str, b: str) -> bool:
    """Whether some key matches both expressions (both must be valid)."""
    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))
