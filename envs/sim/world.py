"""A private PyBullet world with a table, and a registry of its bodies by name.

Use :class:`World` to open one client per environment (never a global
``p.connect``), add bodies under names, and look them up by name. The table's top is
the plane ``z = 0`` and z points up; where the robot stands in x and y is each env's
own description (pouring: x to its right, y away from it; scooping: it stands at
``+x`` facing ``-x``, so y points to its right).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet
from pybullet_utils import bullet_client

from envs.errors import SceneError

#: Gravity, m/s^2.
GRAVITY = 9.81


@dataclass(frozen=True)
class PhysicsSettings:
    """Physics engine settings, fixed once for physical plausibility.

    Attributes:
        time_step: Physics time step, s (PyBullet's default, 240 Hz).
        solver_iterations: Constraint-solver iterations per step (Bullet's usual 10-50
            range; 20 keeps a 40-bead pile stable).
        contact_breaking_threshold: Distance beyond which contact points are dropped,
            m (PyBullet's 2 cm default is sized for metre-scale bodies; these bodies
            are centimetre-scale).
        cone_friction: Use the exact friction cone (``True``) or Bullet's pyramid
            approximation (``False``, faster).
        table_half_extents: Half sizes of the table's box, m; its top is at ``z = 0``.
        table_friction: Lateral friction coefficient of the table (wood).
    """

    time_step: float = 1.0 / 240.0
    solver_iterations: int = 20
    contact_breaking_threshold: float = 0.005
    cone_friction: bool = False
    table_half_extents: tuple[float, float, float] = (0.6, 0.6, 0.025)
    table_friction: float = 0.5


class World:
    """One PyBullet client with a table and bodies registered by name.

    Args:
        gui: Open the GUI (``render_mode="human"``) instead of a DIRECT client.
        settings: Engine settings.
    """

    def __init__(self, *, gui: bool = False, settings: PhysicsSettings | None = None) -> None:
        self.settings = settings if settings is not None else PhysicsSettings()
        self.gui = gui
        self.client = bullet_client.BulletClient(
            connection_mode=pybullet.GUI if gui else pybullet.DIRECT
        )
        self._bodies: dict[str, int] = {}
        self._shape_cache: dict[tuple, tuple[int, int]] = {}
        self.reset()

    def reset(self) -> None:
        """Empty the world (clearing every solver cache) and rebuild the table."""
        c = self.client
        c.resetSimulation()
        self._bodies.clear()
        self._shape_cache.clear()
        if self.gui:
            c.configureDebugVisualizer(pybullet.COV_ENABLE_GUI, 0)
        c.setGravity(0.0, 0.0, -GRAVITY)
        c.setPhysicsEngineParameter(
            fixedTimeStep=self.settings.time_step,
            numSolverIterations=self.settings.solver_iterations,
            deterministicOverlappingPairs=1,
            contactBreakingThreshold=self.settings.contact_breaking_threshold,
            enableConeFriction=int(self.settings.cone_friction),
        )
        he = self.settings.table_half_extents
        col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=he)
        vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=he, rgbaColor=[0.62, 0.48, 0.33, 1])
        table = c.createMultiBody(0.0, col, vis, basePosition=[0.0, 0.0, -he[2]])
        c.changeDynamics(table, -1, lateralFriction=self.settings.table_friction)
        self.add("table", table)

    def add(self, name: str, body: int) -> int:
        """Register ``body`` under ``name`` and return it."""
        if name in self._bodies:
            raise SceneError(f"a body called {name!r} is already in the world; pick another name")
        self._bodies[name] = body
        return body

    def body(self, name: str) -> int:
        """The id of the body called ``name``."""
        try:
            return self._bodies[name]
        except KeyError:
            raise KeyError(f"no body called {name!r}; the world holds {sorted(self._bodies)}") from None

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the bodies in the world."""
        return tuple(self._bodies)

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` time steps."""
        for _ in range(n):
            self.client.stepSimulation()

    def positions(self, bodies: list[int]) -> np.ndarray:
        """Base positions `n x 3` of ``bodies``."""
        c = self.client
        return np.array([c.getBasePositionAndOrientation(b)[0] for b in bodies], dtype=float)

    def add_box(
        self,
        name: str,
        half_extents: tuple[float, float, float],
        position: tuple[float, float, float],
        *,
        mass: float = 0.0,
        friction: float = 0.5,
        rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0),
    ) -> int:
        """Add a box body (static when ``mass == 0``)."""
        c = self.client
        col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half_extents)
        vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=half_extents, rgbaColor=list(rgba))
        body = c.createMultiBody(mass, col, vis, basePosition=list(position))
        c.changeDynamics(body, -1, lateralFriction=friction)
        return self.add(name, body)

    def close(self) -> None:
        """Disconnect the client; safe to call twice."""
        client, self.client = getattr(self, "client", None), None
        if client is not None:
            try:
                client.disconnect()
            except pybullet.error:  # already disconnected
                pass
        self._bodies = {}
