"""The array type aliases every module annotates with (shapes go in the docstrings: ``(V, 3)``, ``(T, J, 3)``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: float64 array: coordinates in metres, rotation vectors in radians, weights.
Array = NDArray[np.float64]
#: int64 array: indices, counts, timestamps in nanoseconds.
IntArray = NDArray[np.int64]
#: bool array: masks.
BoolArray = NDArray[np.bool_]

__all__ = ["Array", "BoolArray", "IntArray"]
