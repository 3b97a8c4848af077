"""Array type aliases shared by every package.

The shape, units and coordinate space of each array are in the docstring of the function
that takes or returns it (docs/CONVENTIONS.md for the coordinates); these aliases only
name the dtype.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]
"""uint8 images: (H, W) gray, (H, W, 3) BGR, (H, W, 4) BGRA."""
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
BoolMask = NDArray[np.bool_]
"""(H, W) bool masks."""
Matrix = NDArray[np.float64]
"""(3, 3) float64 transforms, column-vector convention."""
Points = NDArray[np.float32]
"""(N, 2) float32 pixel coordinates, the layout OpenCV's KLT functions use."""

__all__ = ["F32", "F64", "U8", "BoolMask", "Matrix", "Points"]
