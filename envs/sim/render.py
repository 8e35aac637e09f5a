"""RGB frames of a world from a fixed viewpoint (TinyRenderer, no display needed).

Use :func:`rgb_frame` for ``render_mode="rgb_array"`` and for the mid-skill frames
that ``scripts/render_frame.py`` saves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet

from envs.sim.world import World


@dataclass(frozen=True)
class View:
    """A viewpoint in the world frame.

    Attributes:
        eye: Camera position, m.
        target: Point looked at, m.
        width: Frame width, pixels.
        height: Frame height, pixels.
        fov_deg: Vertical field of view, degrees.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    width: int = 320
    height: int = 240
    fov_deg: float = 50.0


def rgb_frame(world: World, view: View) -> np.ndarray:
    """An `H x W x 3` uint8 RGB frame of ``world`` seen from ``view``."""
    c = world.client
    vm = c.computeViewMatrix(list(view.eye), list(view.target), [0.0, 0.0, 1.0])
    pm = c.computeProjectionMatrixFOV(view.fov_deg, view.width / view.height, 0.01, 5.0)
    _, _, rgba, _, _ = c.getCameraImage(
        view.width, view.height, vm, pm, renderer=pybullet.ER_TINY_RENDERER,
        flags=pybullet.ER_NO_SEGMENTATION_MASK,
    )
    return np.asarray(rgba, dtype=np.uint8).reshape(view.height, view.width, 4)[:, :, :3].copy()
