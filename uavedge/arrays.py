"""Array type aliases shared by every side (numpy float64 vectors and matrices)."""

from __future__ import annotations

from typing import Any, TypeAlias

import numpy as np
import numpy.typing as npt

Vec: TypeAlias = npt.NDArray[np.float64]
"""A float64 array: a state x (NX), an input u (NU), a position (3) or a stack of them."""

ArrayLike: TypeAlias = npt.ArrayLike
Addr: TypeAlias = Any
"""A socket address as the transport gives it (``(host, port)`` or ``(host, port, flow, scope)``)."""
