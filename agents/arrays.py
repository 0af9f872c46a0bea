"""Array types shared by every module."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: float64 arrays of any shape: positions [m], inputs [m/s], plans, cells' vertices
FloatArray = NDArray[np.float64]
