"""A wind that changes linearly with altitude, ``(0.5 + 0.2 z, 1 - 0.1 z) m/s^2``: a user
truth (``"file.py:wind"``) none of the built-in scenarios was tuned for."""

import numpy as np


def wind(z):
    """``z (..., 1) -> (..., 2)``."""
    z = np.asarray(z, float)
    out = np.empty(z.shape[:-1] + (2,))
    out[..., 0] = 0.5 + 0.2 * z[..., 0]
    out[..., 1] = 1.0 - 0.1 * z[..., 0]
    return out
