"""Rigid poses as ``(position (3,), quaternion (4,) xyzw)`` and their interpolation.

Use :func:`lerp_positions` and :func:`slerp` to build the linearly interpolated
waypoints of the two-phase controllers, and :func:`psi_frame` to turn an oriented point
``psi`` into a full frame. Quaternions follow PyBullet's ``(x, y, z, w)`` order.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

#: Below this length the direction of ``psi`` (``p2 - p1``) is taken as undefined.
MIN_DIRECTION_NORM = 1e-6


def lerp_positions(start: np.ndarray, end: np.ndarray, steps: int) -> np.ndarray:
    """``steps`` positions linearly from ``start`` (excluded) to ``end`` (included).

    Returns:
        A `steps x 3` array.
    """
    t = np.arange(1, steps + 1, dtype=float)[:, None] / steps
    return (1.0 - t) * np.asarray(start, float) + t * np.asarray(end, float)


def slerp(q_start: np.ndarray, q_end: np.ndarray, steps: int) -> np.ndarray:
    """``steps`` quaternions at constant angular rate from ``q_start`` (excluded) to ``q_end``.

    Returns:
        A `steps x 4` array, ``(x, y, z, w)``.
    """
    rots = Rotation.from_quat(np.stack([q_start, q_end]))
    t = np.arange(1, steps + 1, dtype=float) / steps
    return Slerp([0.0, 1.0], rots)(t).as_quat()


def shortest_arc(u: np.ndarray, v: np.ndarray, fallback_axis: np.ndarray) -> Rotation:
    """The smallest rotation that takes direction ``u`` to direction ``v``.

    When ``u`` and ``v`` are opposite the rotation is by pi about ``fallback_axis``
    (made perpendicular to ``u``); when they are equal it is the identity.
    """
    u = np.asarray(u, float) / np.linalg.norm(u)
    v = np.asarray(v, float) / np.linalg.norm(v)
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(np.dot(u, v))
    if s < 1e-9:
        if c > 0:
            return Rotation.identity()
        a = np.asarray(fallback_axis, float)
        a = a - np.dot(a, u) * u
        if np.linalg.norm(a) < 1e-9:  # fallback parallel to u: any perpendicular will do
            a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * a / np.linalg.norm(a))
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))


def psi_direction(psi: np.ndarray) -> np.ndarray | None:
    """The unit direction ``p2 - p1`` of ``psi`` (`6`), or ``None`` if ``p1 == p2``."""
    d = np.asarray(psi[3:6], float) - np.asarray(psi[0:3], float)
    n = float(np.linalg.norm(d))
    return None if n < MIN_DIRECTION_NORM else d / n


def psi_frame(psi: np.ndarray) -> tuple[np.ndarray, Rotation]:
    """The frame of an oriented point, in the object frame.

    Its origin is ``p1``; its z axis is ``p2 - p1``; its x axis is the object's x axis
    made perpendicular to z, or the object's y axis made perpendicular to z when z is
    within about 8 degrees of the object's x axis (``|z_x| >= 0.99``). When ``p1 == p2``
    the frame has the object's axes.

    The switch is a discontinuity of the commanded orientation about ``p2 - p1``: across
    ``|z_x| = 0.99`` the frame turns by up to about 130 degrees, so the cost can jump
    there. It is kept, as fixed with the environments' physics, so that recorded
    demonstrations and results keep their meaning.

    Returns:
        The origin `3` and the rotation from the psi frame to the object frame.
    """
    p1 = np.asarray(psi[0:3], float)
    z = psi_direction(psi)
    if z is None:
        return p1, Rotation.identity()
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = ref - np.dot(ref, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return p1, Rotation.from_matrix(np.stack([x, y, z], axis=1))


def compose(pos_a, rot_a: Rotation, pos_b, rot_b: Rotation) -> tuple[np.ndarray, Rotation]:
    """The pose ``a * b`` (``b`` expressed in frame ``a``)."""
    return np.asarray(pos_a, float) + rot_a.apply(pos_b), rot_a * rot_b


def to_local(points: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """World points `n x 3` expressed in the frame with pose ``(pos, quat)``."""
    return Rotation.from_quat(quat).inv().apply(np.asarray(points, float) - np.asarray(pos, float))


def to_world(points: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Frame-local points `n x 3` expressed in the world."""
    return Rotation.from_quat(quat).apply(np.asarray(points, float)) + np.asarray(pos, float)
