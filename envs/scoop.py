"""``sst/Scoop-v1``: scoop a patty off the table with a held spatula.

Use :class:`ScoopEnv` through ``gym.make("sst/Scoop-v1")``. The physical constants are
in :data:`SCOOP_PHYSICS`; they were fixed once, for physical plausibility, before any
method was evaluated, and are not tuned to favour any method.

Version 1 builds the spatulas of catalogue 0.3, whose neck meets the handle's whole
start face; in version 0 (catalogue 0.2) it met only that face's lower edge, a
construction error in :func:`envs.objects.spatulas.spatula_pieces`. The constants are
unchanged.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet
import trimesh
from scipy.spatial.transform import Rotation

from envs.errors import InvalidArgumentError
from envs.sim.carrier import Carrier
from envs.sim.loading import Material, apply_material, load_object, mesh_file
from envs.sim.poses import lerp_positions, psi_frame, slerp, to_world
from envs.sim.render import View
from envs.sim.skill_env import PLAUSIBLE_SPEED, SkillEnv
from envs.sim.world import World


def head_top(mesh: trimesh.Trimesh) -> float | None:
    """The height of a spatula mesh's top surface straight above its frame's origin, m:
    the lowest point where a vertical ray from the origin leaves the solid (a face whose
    normal points up), so a head whose bottom face lies above the origin still gives its
    top; None where the ray leaves the mesh nowhere (nothing of it above the origin)."""
    start = np.array([[0.0, 0.0, 1e-6]])
    hits, _, faces = mesh.ray.intersects_location(start, np.array([[0.0, 0.0, 1.0]]))
    if not len(hits):
        return None
    leaving = (mesh.face_normals[faces][:, 2] > 0) & (hits[:, 2] > start[0, 2])
    return float(hits[leaving, 2].min()) if leaving.any() else None


@dataclass(frozen=True)
class ScoopPhysics:
    """The scooping world's fixed constants (SI units).

    Attributes:
        patty_radius: Radius of the patty (a flat cylinder), m: 8 cm across.
        patty_height: Its thickness, m.
        patty_chamfer: The rounded lower edge of a real patty, modelled as a 45-degree
            chamfer this deep, m (a sharp right-angled edge touching the table would
            stop any tool from sliding under it).
        patty_mass: Its mass, kg (a 100 g burger patty).
        patty_material: Friction 0.5 (raw meat on steel or wood), no bounce.
        spatula_mass: Mass of the spatula, kg.
        spatula_material: Friction 0.4 (steel), no bounce.
        start_position: The spatula frame's initial position, m: the head lies flat on
            the table (1 mm above it) 25 cm to the patty's left (``-y``), its tip
            pointing right (``+y``, towards the patty).
        start_yaw_deg: The spatula's initial heading: its x axis along world ``+y``.
        carrier_force: Largest force of the carrier's constraint, N.
        target_offset: ``f``'s origin in the world frame, whose origin is the patty's
            nominal start (reset shifts the patty by up to 2 mm; ``f`` does not move
            with it): 0 in x, 25 cm along ``+y``, 40 cm up.
        target_tilt_deg: ``f``'s z axis is the world's ``+z`` tilted back by this angle
            about world ``x`` (a psi frame whose x axis points ``+y`` ends with that
            axis rising, the tip up, so a lifted patty rests against the head).
        stage_steps: Control steps of each stage (the paper's 25).
        control_substeps: Physics steps per control step (20 Hz control at 240 Hz:
            each stage lasts 1.25 s).
        settle_steps: Physics steps of holding still at ``f`` before the cost (0.5 s).
    """

    patty_radius: float = 0.04
    patty_height: float = 0.015
    patty_chamfer: float = 0.004
    patty_mass: float = 0.1
    patty_material: Material = Material(0.5, 0.0, 0.0, 0.0)
    spatula_mass: float = 0.1
    spatula_material: Material = Material(0.4, 0.0, 0.0, 0.0)
    start_position: tuple[float, float, float] = (0.0, -0.25, 0.001)
    start_yaw_deg: float = 90.0
    carrier_force: float = 50.0
    target_offset: tuple[float, float, float] = (0.0, 0.25, 0.40)
    target_tilt_deg: float = 15.0
    stage_steps: int = 25
    control_substeps: int = 12
    settle_steps: int = 120

    @property
    def start_quat(self) -> np.ndarray:
        """The spatula's initial orientation (x, y, z, w)."""
        return Rotation.from_euler("z", self.start_yaw_deg, degrees=True).as_quat()

    @property
    def target_rotation(self) -> Rotation:
        """``f``'s orientation: x along world ``+y`` tilted up, z tilted back."""
        heading = Rotation.from_euler("z", self.start_yaw_deg, degrees=True)
        return Rotation.from_euler("x", self.target_tilt_deg, degrees=True) * heading


def patty_vertices(ph: ScoopPhysics, sections: int = 32) -> np.ndarray:
    """Vertices `n x 3` of the patty's convex solid, centred on its middle."""
    phi = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi)], 1)
    h, r, ch = ph.patty_height, ph.patty_radius, ph.patty_chamfer
    layers = [(r - ch, -h / 2), (r, -h / 2 + ch), (r, h / 2)]
    return np.concatenate([np.column_stack([rad * ring, np.full(sections, z)]) for rad, z in layers])


@functools.lru_cache(maxsize=8)
def _patty_vertex_list(ph: ScoopPhysics) -> list[list[float]]:
    """:func:`patty_vertices` as the nested list ``createCollisionShape`` takes, made once
    per physics (never modify it)."""
    return patty_vertices(ph).tolist()


#: The constants every :class:`ScoopEnv` uses.
SCOOP_PHYSICS = ScoopPhysics()


class ScoopEnv(SkillEnv):
    r"""Scoop a patty with a spatula, choosing an oriented point ``psi`` on the spatula.

    ## Description

    A spatula from the catalogue (or a user mesh) is held by a fixed-constraint
    carrier (never teleported) with its head flat on the table, 25 cm to the left
    (``-y``) of a patty, its tip pointing at it. ``psi = (x1, y1, z1, x2, y2, z2)`` is
    an oriented point in the spatula frame; its frame has origin ``p1``, z axis
    ``p2 - p1`` and x axis the spatula's x made perpendicular to it (see
    :func:`envs.sim.poses.psi_frame`). The target frame ``f`` is centred on the patty
    in x, 25 cm forwards (``+y``) and 40 cm above it; its z axis is tilted back by 15
    degrees about world x (its x axis, along ``+y``, rises). The paper's two stages
    (Sec. V.A of *Shape-based transfer of generic skills*):

    1. Over 25 control steps the psi frame moves, linearly in position and angle, to an
       intermediate pose at ``f``'s x-y position on the table top (``z = 0``) with its z
       axis perpendicular to the table and its x axis along ``+y``: the head sweeps
       right along the table, under the patty and 25 cm past where it lay.
    2. Over 25 control steps it moves, interpolating all six axes linearly, from there
       to ``f``.

    Each control step is 12 physics steps at 240 Hz (each stage lasts 1.25 s); the
    spatula is then held at ``f`` for 0.5 s.

    World: the table top is ``z = 0``; x points towards the robot (which stands at
    ``+x``, facing ``-x``, so its left is ``-y``), y to the robot's right, z up. The patty
    starts at rest at the origin.

    ## Action Space

    ``Box(-1, 1, (6,), float32)``: normalised ``psi``, mapped affinely to metric
    ``psi`` on the spatula's bounding box grown by ``psi_margin`` (see
    :mod:`envs.sim.psi`; ``env.unwrapped.action_to_psi`` / ``psi_to_action``);
    ``env.unwrapped.execute_psi`` runs metric ``psi`` directly.

    ## Observation Space

    ``Box(-1, 1, (num_points, 3), float32)``: the spatula's cloud in the spatula frame
    (origin at the centre of the head's bottom face, x towards the tip, z the head's
    normal); ``"full"`` volume samples or a ``"partial"`` depth-camera cloud.

    ## Rewards

    ``reward = -cost``; the cost is the distance, m, of the patty's centre from its goal
    on the raised head: the point above the head's centre (spatula frame
    ``(0, 0, head_thickness + patty_height / 2)``) at the final pose. Leaving the patty
    on the table costs about 0.46 m.

    ## Starting State

    ``reset(seed=..., options={"object": name_or_index})`` picks the spatula (uniformly
    from the catalogue with ``self.np_random`` when not given) and places the patty at
    the origin, shifted by up to 2 mm in x and y and turned about z by a random angle
    (``self.np_random``). ``info`` holds ``"object"`` and ``"features"``.

    ## Episode End

    Every episode is one step: ``terminated=True``. ``info`` holds ``"cost"``,
    ``"on_head"`` (the patty ends in contact with the spatula and above the table),
    ``"cost_if_left"`` (the cost the patty would have had, had it stayed where it lay),
    ``"patty_position"``, ``"goal_position"``, ``"trajectory"`` (the spatula's executed
    poses, `T x 7`, one per control step), ``"anomaly"`` and ``"anomaly_reason"``
    (non-finite state, patty below the table or faster than 5 m/s), ``"psi"``,
    ``"object"`` and ``"features"``.

    ## Arguments

    - ``observation_mode``: ``"full"`` (default) or ``"partial"``.
    - ``num_points``: ``M`` (default 512).
    - ``objects``: spatulas: catalogue names, ``SSTObject`` instances or mesh specs
      (:func:`envs.objects.mesh_spec`; default: the 12 catalogue spatulas).
    - ``psi_margin``: margin of the ``psi`` box, m (0.05).
    - ``camera``: a :class:`~envs.sim.camera.DepthCamera` for ``"partial"``.
    - ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.

    ## Version History

    - v1: the spatulas of catalogue 0.3, whose neck meets the handle's whole start face
      (in v0, catalogue 0.2, it met only that face's lower edge, a construction error
      in :func:`envs.objects.spatulas.spatula_pieces`); the constants are unchanged.
    - v0: the first version.
    """

    # one rendered frame per control step: 20 Hz here (pouring's 30 Hz is the base's)
    metadata = {**SkillEnv.metadata, "render_fps": 20}
    family = "spatula"
    task = "scoop"
    carried_name = "spatula"
    view = View(eye=(0.55, 0.0, 0.35), target=(0.0, 0.05, 0.12))

    physics: ScoopPhysics = SCOOP_PHYSICS

    def _resolve_objects(self, objects):
        out = super()._resolve_objects(objects)
        lift = self.physics.start_position[2]
        for obj in out.values():
            low = float(obj.bounds[0, 2])
            if low + lift < 0.0:
                # the spatula would start inside the table, and the carrier would drag it through
                raise InvalidArgumentError(
                    f"spatula {obj.name!r} reaches {-low * 1000:.1f} mm below its frame's origin, so it would start "
                    f"inside the table (the frame's z = 0 starts {lift * 1000:.0f} mm above it); a spatula's frame "
                    "has its origin at the centre of the head's bottom face, x towards the tip and z the head's "
                    "normal: move the mesh so that its head's bottom face lies at z = 0"
                )
            if "head_thickness" not in (obj.features or {}) and head_top(obj.mesh) is None:
                raise InvalidArgumentError(
                    f"spatula {obj.name!r} has nothing straight above its frame's origin, so the patty's goal (on the "
                    "head's top face, above its centre) is undefined; a spatula's frame has its origin at the centre "
                    "of the head's bottom face, x towards the tip and z the head's normal: move the mesh so that its head lies "
                    "over the origin"
                )
        return out

    def _build_scene(self, world: World, obj) -> None:
        ph = self.physics
        c = world.client
        spatula = load_object(
            world, self.carried_name, obj, mass=ph.spatula_mass,
            position=np.asarray(ph.start_position, float), orientation=ph.start_quat,
            material=ph.spatula_material, rgba=(0.75, 0.75, 0.78, 1.0),
        )
        self._carrier = Carrier(world, spatula, max_force=ph.carrier_force)
        verts = patty_vertices(ph)
        # (one list per physics for every reset: PyBullet keeps references to the items of
        # the list it is given and never releases them, so a fresh list per reset leaked)
        col = c.createCollisionShape(pybullet.GEOM_MESH, vertices=_patty_vertex_list(ph))
        vis = c.createVisualShape(
            pybullet.GEOM_MESH, fileName=mesh_file(trimesh.convex.convex_hull(verts)),
            rgbaColor=[0.45, 0.25, 0.15, 1.0],
        )
        shift = self.np_random.uniform(-0.002, 0.002, size=2)
        yaw = float(self.np_random.uniform(0.0, 2 * np.pi))
        patty = c.createMultiBody(
            ph.patty_mass, col, vis,
            basePosition=[float(shift[0]), float(shift[1]), ph.patty_height / 2],
            baseOrientation=Rotation.from_euler("z", yaw).as_quat().tolist(),
        )
        apply_material(world, patty, ph.patty_material)
        world.add("patty", patty)
        self._patty_start = np.array([shift[0], shift[1], ph.patty_height / 2])

    def head_goal(self, obj) -> np.ndarray:
        """The patty's goal in the spatula frame: resting on the head's top face, above its
        centre (the frame's origin). A catalogue spatula gives its ``head_thickness``; for
        another object (a user mesh) the top face is found on the mesh, straight above the
        origin (:func:`head_top`)."""
        features = obj.features or {}
        t = float(features["head_thickness"]) if "head_thickness" in features else head_top(obj.mesh)
        if t is None:  # (such an object is refused when the env is made)
            raise InvalidArgumentError(f"spatula {obj.name!r} has no head above its frame's origin")
        return np.array([0.0, 0.0, t + self.physics.patty_height / 2])

    def controller_waypoints(self, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The spatula's commanded poses for ``psi``: positions `T x 3`, quaternions `T x 4`."""
        ph = self.physics
        p1, r_psi = psi_frame(psi)  # psi frame -> spatula frame
        r_inv = r_psi.inv()
        start_rot = Rotation.from_quat(ph.start_quat)
        start_pos = np.asarray(ph.start_position, float)
        # the psi frame's world pose at the start
        psi_pos0 = start_pos + start_rot.apply(p1)
        psi_rot0 = start_rot * r_psi
        target = np.asarray(ph.target_offset, float)
        mid_pos = np.array([target[0], target[1], 0.0])
        mid_rot = Rotation.from_euler("z", ph.start_yaw_deg, degrees=True)
        f_pos, f_rot = target, ph.target_rotation
        psi_pos1 = lerp_positions(psi_pos0, mid_pos, ph.stage_steps)
        psi_q1 = slerp(psi_rot0.as_quat(), mid_rot.as_quat(), ph.stage_steps)
        psi_pos2 = lerp_positions(mid_pos, f_pos, ph.stage_steps)
        psi_q2 = slerp(mid_rot.as_quat(), f_rot.as_quat(), ph.stage_steps)
        psi_pos = np.concatenate([psi_pos1, psi_pos2])
        psi_rot = Rotation.from_quat(np.concatenate([psi_q1, psi_q2]))
        # spatula pose = psi pose * (psi frame in spatula frame)^-1
        body_rot = psi_rot * r_inv
        body_pos = psi_pos - body_rot.apply(p1)
        return body_pos, body_rot.as_quat()

    def _execute(self, world: World, obj, psi: np.ndarray, on_step) -> dict[str, Any]:
        ph = self.physics
        c = world.client
        positions, quats = self.controller_waypoints(psi)
        traj = self._carrier.follow(positions, quats, ph.control_substeps, on_step=on_step)
        world.step(ph.settle_steps)
        patty = world.body("patty")
        spatula = world.body(self.carried_name)
        p_pos = np.asarray(c.getBasePositionAndOrientation(patty)[0], float)
        s_pos, s_quat = self._carrier.pose()
        goal = to_world(self.head_goal(obj)[None], s_pos, s_quat)[0]
        touching = len(c.getContactPoints(patty, spatula)) > 0
        on_head = bool(touching and p_pos[2] > ph.patty_height)
        reasons = []
        if not np.all(np.isfinite(p_pos)) or not np.all(np.isfinite(traj)):
            reasons.append("non-finite state")
        elif p_pos[2] < 0.0:
            reasons.append("patty below the table top")
        if np.linalg.norm(c.getBaseVelocity(patty)[0]) > PLAUSIBLE_SPEED:
            reasons.append(f"patty faster than {PLAUSIBLE_SPEED:g} m/s")
        cost = float(np.linalg.norm(p_pos - goal)) if np.all(np.isfinite(p_pos)) else 1.0
        return {
            "cost": cost,
            "cost_if_left": float(np.linalg.norm(self._patty_start - goal)),
            "on_head": on_head,
            "patty_position": p_pos,
            "goal_position": goal,
            "trajectory": traj,
            "anomaly": bool(reasons),
            "anomaly_reason": "; ".join(reasons),
        }
