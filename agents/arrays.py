"""Array types shared by every module."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

#: float64 arrays of any shape: positions [m], inputs [m/s], plans, cells' vertices
FloatArray = NDArray[np.float64]
#: a point [m]: an (2,) array or a pair of floats (a decoded message's [x, y])
Point = FloatArray | Sequence[float]
