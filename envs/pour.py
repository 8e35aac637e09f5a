"""``sst/Pour-v1``: pour 40 particles from a held cup into a receptacle.

Use :class:`PourEnv` through ``gym.make("sst/Pour-v1")``. The physical constants are
in :data:`POUR_PHYSICS`; they were fixed once, for physical plausibility, before any
method was evaluated, and are not tuned to favour any method.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from envs.sim.carrier import Carrier
from envs.sim.loading import Material, load_object
from envs.sim.particles import add_spheres, cavity_points
from envs.sim.poses import lerp_positions, psi_direction, shortest_arc, slerp, to_local
from envs.sim.render import View
from envs.sim.skill_env import PLAUSIBLE_SPEED, SkillEnv
from envs.sim.world import World


@dataclass(frozen=True)
class PourPhysics:
    """The pouring world's fixed constants (SI units).

    Attributes:
        num_particles: Particles in the cup (the paper's 40).
        particle_radius: Radius, m: 8 mm beads, like dried peas.
        particle_mass: Mass, kg (0.4 g: density about 1.5 g/cm^3).
        particle_material: Friction 0.4, rolling/spinning friction 0.4 mm (a tenth of
            the radius, so beads stop rolling on the table), restitution 0.1.
        cup_mass: Mass of the cup, kg.
        cup_material: Friction 0.5 (glazed ceramic or plastic).
        start_position: The cup's initial base position, m; it starts upright, held by
            the carrier 20 cm above the table and 25 cm in front of the receptacle.
        carrier_force: Largest force of the carrier's constraint, N.
        receptacle_inner: Inner half-width of the square receptacle, m (10 cm wide).
        receptacle_wall_height: Height of its walls above the table, m.
        receptacle_wall: Thickness of its walls and floor, m.
        target_height: Height of the target frame ``f`` above the receptacle's top, m.
        target_axis: Direction, in the world, that ``psi``'s direction ``p2 - p1`` is
            turned to in phase 2: straight down (``-z``), the direction of the pour.
        settle_steps: Physics steps that let the particles settle in the cup before the
            pour (0.2 s).
        control_substeps: Physics steps per control step (30 Hz control at 240 Hz).
        translate_steps: Control steps of phase 1 (translation, 0.5 s).
        rotate_steps: Control steps of phase 2 (rotation, 1 s).
        final_steps: Control steps, at most, of the final settling (0.67 s); it stops
            early once every particle is at rest (slower than ``rest_speed``) or has
            fallen on the table outside the receptacle.
        rest_speed: Speed below which a particle counts as at rest, m/s.
    """

    num_particles: int = 40
    particle_radius: float = 0.004
    particle_mass: float = 0.0004
    particle_material: Material = Material(0.4, 0.0004, 0.0004, 0.1)
    cup_mass: float = 0.15
    cup_material: Material = Material(0.5, 0.0, 0.0, 0.1)
    start_position: tuple[float, float, float] = (0.0, -0.25, 0.20)
    carrier_force: float = 50.0
    receptacle_inner: float = 0.05
    receptacle_wall_height: float = 0.05
    receptacle_wall: float = 0.01
    target_height: float = 0.10
    target_axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    settle_steps: int = 48
    control_substeps: int = 8
    translate_steps: int = 15
    rotate_steps: int = 30
    final_steps: int = 20
    rest_speed: float = 0.01

    @property
    def target_position(self) -> np.ndarray:
        """Origin of ``f``: over the receptacle's centre, ``target_height`` above its top."""
        return np.array([0.0, 0.0, self.receptacle_wall_height + self.target_height])


#: The constants every :class:`PourEnv` uses.
POUR_PHYSICS = PourPhysics()


class PourEnv(SkillEnv):
    r"""Pour particles from a cup into a receptacle, choosing an oriented point ``psi``.

    ## Description

    A cup from the catalogue (or a user mesh) holds 40 particles that have settled
    before the pour. A fixed-constraint carrier, never teleporting the cup, executes the
    paper's two-phase controller ``T(psi)`` (Sec. V.A of *Shape-based transfer of
    generic skills*). ``psi = (x1, y1, z1, x2, y2, z2)`` is an oriented point in the cup
    frame: the point ``p1`` and the direction ``p2 - p1``. The target frame ``f`` is
    centred on the receptacle in x and y, 10 cm above its top.

    1. Phase 1 translates the upright cup until ``p1`` reaches ``f``'s origin, linearly
       over ``translate_steps`` control steps.
    2. Phase 2 rotates the cup about ``p1`` (which stays at ``f``), by the shortest arc
       that turns ``p2 - p1`` onto ``f``'s axis, **straight down** (world ``-z``),
       linearly in angle over ``rotate_steps`` control steps. If ``p1 == p2`` there is no
       rotation; if ``p2 - p1`` points straight up the cup turns about the world y axis.
    3. The cup is then held still while the particles settle (at most ``final_steps``).

    World: the table top is ``z = 0``; x points right, y forwards, z up. The square
    receptacle (10 cm inside, 5 cm walls) is centred at the origin and the cup starts
    upright 25 cm in front of it (``-y``), 20 cm above the table. A pour "to the left"
    tips the cup towards ``-x``, "to the right" towards ``+x``.

    ## Action Space

    ``Box(-1, 1, (6,), float32)``: normalised ``psi``. ``env.unwrapped.action_to_psi``
    and ``psi_to_action`` give the public affine map to metric ``psi`` in the cup
    frame: each coordinate spans the cup's bounding box grown by ``psi_margin`` (5 cm
    by default) on every side (see :mod:`envs.sim.psi`). ``env.unwrapped.execute_psi``
    runs metric ``psi`` directly, even outside those bounds.

    ## Observation Space

    ``Box(-1, 1, (num_points, 3), float32)``: the cup's point cloud, in metres, in the
    cup frame (origin at the centre of the base, z up the axis). ``"full"``: uniform
    volume samples; ``"partial"``: a TinyRenderer depth + segmentation image from the
    viewpoint of :class:`envs.sim.camera.DepthCamera`, back-projected to the cup frame
    and resampled to ``num_points``.

    ## Rewards

    ``reward = -cost``; the cost is the fraction of the 40 particles that are not in the
    receptacle at the end, in ``[0, 1]``. A particle still inside the cup (its bounding
    box, in the cup frame) is not in the receptacle, even where the cup was lowered into
    the receptacle.

    ## Version History

    - v1: particles still in the cup no longer count as landed. In v0, a cup set upright
      into the receptacle, without pouring, cost 0 (5 of 40 uniformly random controls
      on `cup_tumbler` did this).
    - v0: the first version.

    ## Starting State

    ``reset(seed=..., options={"object": name_or_index})`` picks the cup (uniformly from
    the catalogue when not given, with ``self.np_random``), fills it with 40 particles on
    a lattice jittered by up to 0.5 mm (``self.np_random``) and lets them settle for
    0.2 s. ``info`` holds ``"object"`` and ``"features"``.

    ## Episode End

    Every episode is one step: ``terminated=True``. ``info`` holds ``"cost"``,
    ``"landed"``, ``"spilled"``, ``"in_cup"`` (particle counts), ``"trajectory"`` (the
    cup's executed poses, `T x 7`: position, quaternion xyzw, one per control step),
    ``"anomaly"`` (bool) with ``"anomaly_reason"`` (particles lost before the pour,
    below the table, non-finite or faster than 5 m/s), ``"psi"``, ``"object"`` and
    ``"features"``.

    ## Arguments

    - ``observation_mode``: ``"full"`` (default) or ``"partial"``.
    - ``num_points``: ``M``, points in the cloud (default 512).
    - ``objects``: cups the env may hold: catalogue names, ``SSTObject`` instances or
      mesh specs (:func:`envs.objects.mesh_spec`, JSON values; default: the 12
      catalogue cups).
    - ``psi_margin``: margin of the ``psi`` box around the bounding box, m (0.05).
    - ``camera``: a :class:`~envs.sim.camera.DepthCamera` for ``"partial"``.
    - ``render_mode``: ``None``, ``"rgb_array"`` (`H x W x 3` uint8) or ``"human"``
      (the PyBullet GUI).
    """

    family = "cup"
    task = "pour"
    carried_name = "cup"
    view = View(eye=(0.35, -0.55, 0.45), target=(0.0, -0.08, 0.10))

    physics: PourPhysics = POUR_PHYSICS

    def _build_scene(self, world: World, obj) -> None:
        ph = self.physics
        inner, h, t = ph.receptacle_inner, ph.receptacle_wall_height, ph.receptacle_wall
        grey = (0.55, 0.55, 0.6, 1.0)
        world.add_box("receptacle_floor", (inner + t, inner + t, t / 2), (0, 0, t / 2), rgba=grey)
        walls = [
            (t / 2, inner + t, inner + t / 2, 0.0),
            (t / 2, inner + t, -inner - t / 2, 0.0),
            (inner, t / 2, 0.0, inner + t / 2),
            (inner, t / 2, 0.0, -inner - t / 2),
        ]
        for i, (hx, hy, x, y) in enumerate(walls):
            world.add_box(f"receptacle_wall_{i}", (hx, hy, h / 2), (x, y, h / 2), rgba=grey)
        start = np.asarray(ph.start_position, float)
        cup = load_object(
            world, self.carried_name, obj, mass=ph.cup_mass, position=start,
            orientation=np.array([0.0, 0.0, 0.0, 1.0]), material=ph.cup_material,
        )
        self._carrier = Carrier(world, cup, max_force=ph.carrier_force)
        lattice = cavity_points(obj, ph.particle_radius, ph.num_particles)
        jitter = self.np_random.uniform(-0.0005, 0.0005, size=lattice.shape)
        names = [f"particle_{i}" for i in range(ph.num_particles)]
        self._particles = add_spheres(
            world, names, lattice + jitter + start, radius=ph.particle_radius,
            mass=ph.particle_mass, material=ph.particle_material,
        )
        world.step(ph.settle_steps)
        self._settled_in_cup = int(self._in_cup(world, obj).sum())

    # ------------------------------------------------------------------ counting
    def _in_cup(self, world: World, obj) -> np.ndarray:
        pos, quat = self._carrier.pose()
        local = to_local(world.positions(self._particles), pos, quat)
        lo, hi = obj.bounds
        return np.all((local >= lo - 1e-3) & (local <= hi + 1e-3), axis=1)

    def _in_receptacle(self, world: World) -> np.ndarray:
        ph = self.physics
        p = world.positions(self._particles)
        inside = np.all(np.abs(p[:, :2]) < ph.receptacle_inner, axis=1)
        return inside & (p[:, 2] > ph.receptacle_wall) & (p[:, 2] < ph.receptacle_wall_height)

    def _speeds(self, world: World) -> np.ndarray:
        c = world.client
        return np.array([np.linalg.norm(c.getBaseVelocity(b)[0]) for b in self._particles])

    def _settled(self, world: World) -> bool:
        ph = self.physics
        p = world.positions(self._particles)
        on_table = (p[:, 2] < ph.receptacle_wall_height) & np.any(
            np.abs(p[:, :2]) > ph.receptacle_inner + ph.receptacle_wall, axis=1
        )
        return bool(np.all(on_table | (self._speeds(world) < ph.rest_speed)))

    # ------------------------------------------------------------------ controller
    def controller_waypoints(self, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cup's commanded poses for ``psi``: positions `T x 3`, quaternions `T x 4`.

        Phase 1 (``translate_steps``) then phase 2 (``rotate_steps``); see the class
        docstring.
        """
        ph = self.physics
        p1 = np.asarray(psi[:3], float)
        f = ph.target_position
        start = np.asarray(ph.start_position, float)
        identity = np.array([0.0, 0.0, 0.0, 1.0])
        pos1 = lerp_positions(start, f - p1, ph.translate_steps)
        quat1 = np.tile(identity, (ph.translate_steps, 1))
        d = psi_direction(psi)
        if d is None:
            quat2 = np.tile(identity, (ph.rotate_steps, 1))
        else:
            rot = shortest_arc(d, np.asarray(ph.target_axis, float), fallback_axis=np.array([0.0, 1.0, 0.0]))
            quat2 = slerp(identity, rot.as_quat(), ph.rotate_steps)
        pos2 = f - Rotation.from_quat(quat2).apply(p1)
        return np.concatenate([pos1, pos2]), np.concatenate([quat1, quat2])

    def _execute(self, world: World, obj, psi: np.ndarray, on_step) -> dict[str, Any]:
        ph = self.physics
        positions, quats = self.controller_waypoints(psi)
        traj = [self._carrier.follow(positions, quats, ph.control_substeps, on_step=on_step)]
        hold_p, hold_q = positions[-1:], quats[-1:]
        for _ in range(ph.final_steps):
            traj.append(self._carrier.follow(hold_p, hold_q, ph.control_substeps, on_step=on_step))
            if self._settled(world):
                break
        p = world.positions(self._particles)
        # A particle still inside the cup is not poured, even where the cup itself was
        # lowered into the receptacle (until v1, such particles counted as landed, so an
        # upright cup set into the receptacle cost 0)
        in_cup = self._in_cup(world, obj)
        landed = self._in_receptacle(world) & ~in_cup
        n = ph.num_particles
        reasons = []
        if self._settled_in_cup < n:
            reasons.append(f"{n - self._settled_in_cup} particles left the cup before the pour")
        if not np.all(np.isfinite(p)):
            reasons.append("non-finite particle positions")
        elif np.any(p[:, 2] < -ph.particle_radius):
            reasons.append("particles below the table top")
        if np.any(self._speeds(world) > PLAUSIBLE_SPEED):
            reasons.append(f"particles faster than {PLAUSIBLE_SPEED:g} m/s")
        n_landed, n_cup = int(landed.sum()), int(in_cup.sum())
        return {
            "cost": float(1.0 - n_landed / n),
            "landed": n_landed,
            "in_cup": n_cup,
            "spilled": n - n_landed - n_cup,
            "trajectory": np.concatenate(traj),
            "anomaly": bool(reasons),
            "anomaly_reason": "; ".join(reasons),
        }
