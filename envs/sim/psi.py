"""The public mapping between normalised actions and metric ``psi``.

``psi = (x1, y1, z1, x2, y2, z2)`` is an oriented point in the object frame, in metres:
the point ``p1`` and the direction ``p2 - p1``. An action ``a`` in ``[-1, 1]^6`` maps
to ``psi`` affinely, coordinate by coordinate, onto the box that is the object's
axis-aligned bounding box grown by ``margin`` metres on every side (the same box for
``p1`` and ``p2``):

``psi = lo + (a + 1) / 2 * (hi - lo)``, with ``lo = (bmin - margin, bmin - margin)``,
``hi = (bmax + margin, bmax + margin)``.

So ``a = -1`` is the box's minimum corner and ``a = 1`` its maximum, and every point of
the object's cloud is a valid ``p1`` or ``p2``.
"""

from __future__ import annotations

import numpy as np

from envs.errors import InvalidActionError

#: Default margin around the bounding box, m.
DEFAULT_MARGIN = 0.05


def psi_bounds(bounds: np.ndarray, margin: float = DEFAULT_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """The `6`-vectors ``lo`` and ``hi`` of ``psi`` for an object with `2 x 3` ``bounds``."""
    b = np.asarray(bounds, dtype=np.float64)
    lo3, hi3 = b[0] - margin, b[1] + margin
    return np.concatenate([lo3, lo3]), np.concatenate([hi3, hi3])


def _six(values: np.ndarray, name: str) -> np.ndarray:
    """``values`` as float64, refused unless its last axis holds the 6 entries of ``psi``
    (numpy broadcasting turned a `1` into a `6` and a `6 x 1` into a `6 x 6`)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 0 or v.shape[-1] != 6:
        raise InvalidActionError(
            f"{name} must have 6 entries along its last axis (x1, y1, z1, x2, y2, z2); got shape {v.shape}"
        )
    return v


def action_to_psi(action: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Metric ``psi`` (`... x 6`, float64) of normalised ``action`` (`... x 6`)."""
    a = _six(action, "the action")
    return lo + (a + 1.0) * 0.5 * (hi - lo)


def psi_to_action(psi: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Normalised action (`... x 6`, float64) of metric ``psi``; outside ``[-1, 1]`` when
    ``psi`` leaves the box (clip it yourself if you need a valid action)."""
    p = _six(psi, "psi")
    return 2.0 * (p - lo) / (hi - lo) - 1.0
