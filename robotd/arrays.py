"""The numpy array aliases, one spelling each: what a signature says of an array's dtype.

numpy alone, so that the codecs and the kernels can use them without importing anything
else. Shapes and units are documented where the arrays are used.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
Int8Array = npt.NDArray[np.int8]
UInt8Array = npt.NDArray[np.uint8]
Int32Array = npt.NDArray[np.int32]
Int64Array = npt.NDArray[np.int64]
IndexArray = npt.NDArray[np.intp]
"""Indices into another array (numpy's ``intp``)."""
BoolArray = npt.NDArray[np.bool_]
Points = npt.NDArray[np.floating[Any]]
"""(n, 2) points, metres (float32 or float64: the kernels take either)."""
