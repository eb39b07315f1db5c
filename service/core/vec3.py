"""Fixed-size 3x3 linear algebra on components.

Matrices are tuples of three row tuples of floats; vectors are three separate components, floats
for one vessel or arrays of shape (n,) for a batch. Writing the products out keeps one
controller step in the microseconds that NumPy's per-call overhead would otherwise dominate.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol.types import Mat3


def matvec(a: Mat3, x0: Any, x1: Any, x2: Any) -> tuple[Any, Any, Any]:
    """``a @ [x0, x1, x2]``."""
    r0, r1, r2 = a
    return (
        r0[0] * x0 + r0[1] * x1 + r0[2] * x2,
        r1[0] * x0 + r1[1] * x1 + r1[2] * x2,
        r2[0] * x0 + r2[1] * x1 + r2[2] * x2,
    )


def as_mat3(a: Any) -> Mat3:
    """Convert a 3x3 array-like into a tuple of row tuples of floats."""
    m = np.asarray(a, dtype=float)
    r0, r1, r2 = (tuple(float(x) for x in m[i]) for i in range(3))
    return ((r0[0], r0[1], r0[2]), (r1[0], r1[1], r1[2]), (r2[0], r2[1], r2[2]))
