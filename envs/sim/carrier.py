"""Carry a body along a path with a fixed constraint, never teleporting it.

Use :class:`Carrier` for the robot's grasp: a fixed constraint between the body and
the world whose world-side frame is moved with ``changeConstraint``; the physics then
drags the body there with a bounded force, so contacts (particles, a patty, the
table) act on it as they would on a held tool.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pybullet

from envs.sim.world import World


class Carrier:
    """A fixed constraint that holds ``body``'s frame at a commanded world pose.

    Args:
        world: The world.
        body: The carried body (its base frame is the object frame).
        max_force: Largest force the constraint applies, N.
    """

    def __init__(self, world: World, body: int, *, max_force: float) -> None:
        self.world, self.body, self.max_force = world, body, float(max_force)
        pos, orn = world.client.getBasePositionAndOrientation(body)
        self.constraint = world.client.createConstraint(
            body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
            childFrameOrientation=orn,
        )
        self.command(np.asarray(pos), np.asarray(orn))

    def command(self, position: np.ndarray, orientation: np.ndarray) -> None:
        """Move the constraint's target to ``position`` `3`, ``orientation`` `4`."""
        self.world.client.changeConstraint(
            self.constraint,
            jointChildPivot=[float(x) for x in position],
            jointChildFrameOrientation=[float(x) for x in orientation],
            maxForce=self.max_force,
        )

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The body's actual pose: position `3`, quaternion `4`."""
        pos, orn = self.world.client.getBasePositionAndOrientation(self.body)
        return np.asarray(pos, float), np.asarray(orn, float)

    def follow(
        self,
        positions: np.ndarray,
        orientations: np.ndarray,
        substeps: int,
        *,
        on_step: Callable[[], None] | None = None,
    ) -> np.ndarray:
        """Command each waypoint in turn and simulate ``substeps`` steps after each.

        Args:
            positions: `T x 3` waypoints.
            orientations: `T x 4` quaternions.
            substeps: Physics steps per waypoint.
            on_step: Called after each waypoint's physics steps (e.g. to record frames).

        Returns:
            The body's actual poses after each waypoint, `T x 7` (position, quaternion).
        """
        out = np.empty((len(positions), 7))
        for i, (pos, orn) in enumerate(zip(positions, orientations)):
            self.command(pos, orn)
            self.world.step(substeps)
            p, q = self.pose()
            out[i, :3], out[i, 3:] = p, q
            if on_step is not None:
                on_step()
        return out
