"""Per-frame tables: the applied warp as columns, and CSV / JSON report files.

One owner for the flattened warp of ``stillpoint stabilize``'s report and the recorder's
CSV: ``h00`` .. ``h22`` row-major (input px -> output px, docs/CONVENTIONS.md), then the
displacement of the corners TL, TR, BR, BL under it, named by ``corner_keys``.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

WARP_KEYS = tuple(f"h{r}{c}" for r in range(3) for c in range(3))
CORNER_KEYS = ("c{k}x", "c{k}y")
"""Default corner column names (``stillpoint stabilize``'s report)."""


def warp_columns(
    warp: Any, corners: Any, corner_keys: tuple[str, str] = CORNER_KEYS
) -> dict[str, float]:
    """``{h00: .., h22: .., <corner x of TL>: .., ...}`` from a (3, 3) warp and (4, 2) corner
    displacements (numpy arrays or nested lists); ``corner_keys`` format with ``k``."""
    row = {key: float(warp[int(key[1])][int(key[2])]) for key in WARP_KEYS}
    for k in range(4):
        row[corner_keys[0].format(k=k)] = float(corners[k][0])
        row[corner_keys[1].format(k=k)] = float(corners[k][1])
    return row


def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_table(path: Path, rows: Sequence[dict[str, Any]], header: dict[str, Any]) -> None:
    """``rows`` as CSV (a header row of keys; ``header`` not written) or, for a ``.json``
    path, as one JSON document ``{**header, "frames": rows}`` with non-finite floats as null.
    """
    if path.suffix.lower() == ".json":
        doc = {**header, "frames": [{k: _clean(v) for k, v in r.items()} for r in rows]}
        path.write_text(json.dumps(doc, indent=1, allow_nan=False))
        return
    with path.open("w", newline="") as fh:
        if not rows:
            return
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
