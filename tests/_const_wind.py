"""A constant wind ``(1, 2) m/s^2`` at every altitude: a user truth (``"file.py:wind"``) for
tests whose point is the station steps, not the wind's shape."""

import numpy as np


def wind(z):
    """``z (..., 1) -> (..., 2)``."""
    z = np.asarray(z, float)
    out = np.empty(z.shape[:-1] + (2,))
    out[..., 0] = 1.0
    out[..., 1] = 2.0
    return out
