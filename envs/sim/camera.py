"""A simulated depth camera that gives an object's partial point cloud in its own frame.

Use :class:`DepthCamera` for the ``observation_mode="partial"`` clouds: it renders
TinyRenderer depth and segmentation images of the world, keeps the pixels that see
the object, back-projects them to 3-D, expresses them in the object frame and
resamples them to exactly ``M`` points.

Viewpoint (documented, fixed): the camera looks at the centre of the object's
bounding box from ``distance`` metres away, from the azimuth ``azimuth_deg`` (measured
in the object's x-y plane from its ``-y`` axis towards ``+x``) and ``elevation_deg``
above that plane, with the object's ``z`` axis up in the image.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import pybullet

from envs.errors import InvalidArgumentError, SceneError
from envs.sim.poses import to_local, to_world
from envs.sim.world import World


@dataclass(frozen=True)
class DepthCamera:
    """A pinhole depth camera with TinyRenderer.

    Attributes:
        width: Image width, pixels.
        height: Image height, pixels.
        fov_deg: Vertical field of view, degrees.
        distance: Distance from the bounding-box centre, m.
        azimuth_deg: Azimuth of the eye, degrees (0 is the object's ``-y`` side).
        elevation_deg: Elevation of the eye above the object's x-y plane, degrees.
        near: Near clipping plane, m.
        far: Far clipping plane, m.
    """

    width: int = 96
    height: int = 96
    fov_deg: float = 50.0
    distance: float = 0.5
    azimuth_deg: float = -30.0
    elevation_deg: float = 35.0
    near: float = 0.05
    far: float = 2.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= value <= 4096:
                raise InvalidArgumentError(f"DepthCamera.{name} must be a whole number of pixels in [1, 4096]; got {value!r}")
        for name in ("fov_deg", "distance", "azimuth_deg", "elevation_deg", "near", "far"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise InvalidArgumentError(f"DepthCamera.{name} must be a finite number; got {value!r}")
        if not -90 < self.elevation_deg < 90:
            raise InvalidArgumentError(
                f"DepthCamera.elevation_deg must lie in (-90, 90) degrees above the object's horizontal (at +-90 the "
                f"view is along the up axis and has no orientation); got {self.elevation_deg!r}"
            )
        if not 0 < self.fov_deg < 180:
            raise InvalidArgumentError(f"DepthCamera.fov_deg must lie in (0, 180) degrees; got {self.fov_deg!r}")
        if not 0 < self.near < self.distance < self.far:
            raise InvalidArgumentError(
                f"DepthCamera needs 0 < near < distance < far (m), so that the object lies between the clipping "
                f"planes; got near={self.near}, distance={self.distance}, far={self.far}"
            )

    def eye_in_object(self, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The eye and the target point in the object frame, from the `2 x 3` bounds."""
        centre = 0.5 * (bounds[0] + bounds[1])
        az, el = np.deg2rad(self.azimuth_deg), np.deg2rad(self.elevation_deg)
        direction = np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
        return centre + self.distance * direction, centre

    def capture(
        self,
        world: World,
        body: int,
        object_pose: tuple[np.ndarray, np.ndarray],
        bounds: np.ndarray,
        num_points: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """The object's visible surface, `num_points x 3`, in the object frame.

        Args:
            world: The world holding the object.
            body: The object's body id (its segmentation label).
            object_pose: The object frame's world position `3` and quaternion `4`.
            bounds: The object's `2 x 3` bounds in its frame (to aim the camera).
            num_points: ``M``.
            rng: Resampling generator (subsampling without replacement when the
                camera sees more than ``M`` pixels, else with replacement).

        Raises:
            ValueError: If the camera sees no pixel of the object.
        """
        pos, quat = object_pose
        eye_o, target_o = self.eye_in_object(bounds)
        eye, target = to_world(np.stack([eye_o, target_o]), pos, quat)
        up = to_world(np.array([[0.0, 0.0, 1.0]]), np.zeros(3), quat)[0]
        c = world.client
        view = c.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist())
        proj = c.computeProjectionMatrixFOV(self.fov_deg, self.width / self.height, self.near, self.far)
        _, _, _, depth, seg = c.getCameraImage(
            self.width, self.height, view, proj, renderer=pybullet.ER_TINY_RENDERER,
        )
        depth = np.asarray(depth, dtype=np.float64).reshape(self.height, self.width)
        seg = np.asarray(seg, dtype=np.int64).reshape(self.height, self.width)
        vs, us = np.nonzero(seg == body)
        if len(us) == 0:
            raise SceneError(
                f"the depth camera sees no pixel of the object (elevation_deg={self.elevation_deg}, "
                f"distance={self.distance}, fov_deg={self.fov_deg}); widen fov_deg or increase distance"
                + ("; from below the horizontal (elevation_deg <= 0) the table may hide it, so raise elevation_deg"
                   if self.elevation_deg <= 0 else "")
            )
        # TinyRenderer puts pixel (u, v) at NDC (2u / W - 1, 1 - 2 (v + 1) / H), not at the
        # pixel centre: with +0.5 on both, every point lay half a pixel off (at 96 x 96 a
        # median 1.3 mm from cup_jar's surface, 2.2 mm from spatula_fish's, before the fix of
        # 2026-12-25; a box's faces: now 0)
        x = 2.0 * us / self.width - 1.0
        y = 1.0 - 2.0 * (vs + 1.0) / self.height
        z = 2.0 * depth[vs, us] - 1.0
        ndc = np.stack([x, y, z, np.ones_like(x)], axis=0)
        v_m = np.asarray(view, dtype=np.float64).reshape(4, 4, order="F")
        p_m = np.asarray(proj, dtype=np.float64).reshape(4, 4, order="F")
        homo = np.linalg.inv(p_m @ v_m) @ ndc
        pts_world = (homo[:3] / homo[3]).T
        pts = to_local(pts_world, pos, quat)
        replace = len(pts) < num_points
        idx = rng.choice(len(pts), size=num_points, replace=replace)
        return pts[idx]
