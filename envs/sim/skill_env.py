"""The Gymnasium base class shared by the pouring and scooping environments.

Subclass :class:`SkillEnv` for a one-step skill on an object from a family: it owns
the world (one private PyBullet client), the object catalogue, the observation (the
object's point cloud in its own frame, full or partial), the normalised-action <->
metric-``psi`` mapping, input validation, rendering, closing and pickling. A subclass
sets ``family`` and ``task`` and implements :meth:`SkillEnv._build_scene` and
:meth:`SkillEnv._execute`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from envs.errors import (
    InvalidActionError,
    InvalidArgumentError,
    InvalidArgumentTypeError,
    ResetNeededError,
    UnknownObjectError,
)
from envs.sim.camera import DepthCamera
from envs.sim.psi import DEFAULT_MARGIN, action_to_psi, psi_bounds, psi_to_action

#: Speed (m/s) above which a body's motion at the end of an episode is physically
#: implausible for these tasks: the step's info flags it as an anomaly.
PLAUSIBLE_SPEED = 5.0
from envs.sim.render import View, rgb_frame
from envs.sim.world import World

OBSERVATION_MODES = ("full", "partial")


class SkillEnv(gym.Env, EzPickle):
    """A one-step skill: observe an object's cloud, choose ``psi``, get ``-cost``.

    See the subclasses for the full documentation.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30}
    #: Object family handled by the subclass ("cup" or "spatula").
    family: str = ""
    #: Task name, also the name of the demonstrations file ``envs/data/<task>_demos.json``.
    task: str = ""
    #: Viewpoint of ``render()``.
    view: View = View(eye=(0.0, -0.6, 0.4), target=(0.0, 0.0, 0.1))

    def __init__(
        self,
        *,
        observation_mode: str = "full",
        num_points: int = 512,
        objects: Sequence[Any] | None = None,
        psi_margin: float = DEFAULT_MARGIN,
        camera: DepthCamera | None = None,
        render_mode: str | None = None,
    ) -> None:
        if objects is not None and not isinstance(objects, (str, list, tuple, Mapping)):
            try:  # a generator or iterator: recorded for pickling, it would come back used up
                objects = list(objects)
            except TypeError:
                pass  # (refused with its type below)
        EzPickle.__init__(
            self,
            observation_mode=observation_mode,
            num_points=num_points,
            objects=objects,
            psi_margin=psi_margin,
            camera=camera,
            render_mode=render_mode,
        )
        if observation_mode not in OBSERVATION_MODES:
            raise InvalidArgumentError(
                f"observation_mode={observation_mode!r} is not one of {OBSERVATION_MODES}"
            )
        if isinstance(num_points, bool) or not isinstance(num_points, (int, np.integer)) or num_points < 1:
            raise InvalidArgumentError(f"num_points must be a positive integer; got {num_points!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidArgumentError(
                f"render_mode={render_mode!r} is not one of {self.metadata['render_modes']} or None"
            )
        if isinstance(psi_margin, bool) or not isinstance(psi_margin, (int, float, np.integer, np.floating)):
            raise InvalidArgumentError(f"psi_margin must be a length in m (a number); got {psi_margin!r}")
        if not np.isfinite(psi_margin) or psi_margin < 0:
            raise InvalidArgumentError(f"psi_margin must be a finite, non-negative length in m; got {psi_margin!r}")
        if camera is not None and not isinstance(camera, DepthCamera):
            raise InvalidArgumentTypeError(
                f"camera must be an envs.sim.camera.DepthCamera or None (the default camera); got {camera!r} "
                f"(type {type(camera).__name__}), e.g. camera=DepthCamera(azimuth_deg=30.0)"
            )
        if camera is not None and observation_mode == "full":
            warnings.warn(
                "camera is used only with observation_mode='partial'; with 'full' the cloud is sampled from the "
                "object's volume and the camera is ignored",
                UserWarning,
                stacklevel=3,
            )
        self.observation_mode = observation_mode
        self.num_points = int(num_points)
        self.psi_margin = float(psi_margin)
        self.camera = camera if camera is not None else DepthCamera()
        self.render_mode = render_mode
        self._objects = self._resolve_objects(objects)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(self.num_points, 3), dtype=np.float32)
        self._world: World | None = None
        self._object = None
        self._ready = False
        self._last_obs: np.ndarray | None = None

    # ------------------------------------------------------------------ catalogue
    def _resolve_objects(self, objects):
        from envs.objects import CUPS, SPATULAS, get_object, load_mesh_spec

        if objects is None:
            objects = CUPS if self.family == "cup" else SPATULAS
        if isinstance(objects, str):
            raise InvalidArgumentError(f"objects must be a list of names or objects; got the string {objects!r} (use [{objects!r}])")
        if isinstance(objects, Mapping):
            raise InvalidArgumentError(f"objects must be a list of names, objects or mesh specs; got one mesh spec "
                                       f"{dict(objects)!r} (use [spec])")
        try:
            objects = list(objects)
        except TypeError:
            raise InvalidArgumentTypeError(
                f"objects must be a list of catalogue names or objects; got {objects!r} ({type(objects).__name__})"
            ) from None
        out = {}
        for item in objects:
            if isinstance(item, str):
                obj = get_object(item)
            elif isinstance(item, Mapping):
                obj = load_mesh_spec(item)  # (a mesh as JSON values, as a runner job carries it)
            else:
                obj = item
            if not (hasattr(obj, "family") and hasattr(obj, "name") and hasattr(obj, "bounds")):
                raise InvalidArgumentError(
                    f"objects must hold catalogue names, objects (envs.get_object, envs.objects.load_mesh_object) "
                    f"or mesh specs (envs.objects.mesh_spec); got {item!r}"
                )
            if obj.family not in (self.family, "mesh"):
                raise InvalidArgumentError(
                    f"object {obj.name!r} is a {obj.family}; {type(self).__name__} needs a {self.family}"
                )
            if obj.name in out:
                raise InvalidArgumentError(f"two objects are named {obj.name!r}; give each object a distinct name")
            extent = float(np.abs(obj.bounds).max())
            if extent > 1.0:
                raise InvalidArgumentError(
                    f"object {obj.name!r} reaches {extent:.2f} m from its frame's origin, outside the "
                    "observation space's [-1, 1] m; centre the mesh on its origin or scale it to metres"
                )
            out[obj.name] = obj
        if not out:
            raise InvalidArgumentError("objects must name at least one object")
        return out

    @property
    def object_names(self) -> tuple[str, ...]:
        """Names of the objects this env can hold, in catalogue order."""
        return tuple(self._objects)

    def get_object(self, name_or_index: str | int):
        """The object called ``name_or_index``, or at that index of :attr:`object_names`.

        Raises:
            UnknownObjectError: If there is no such object; the message lists the names.
        """
        names = self.object_names
        if isinstance(name_or_index, np.ndarray) and name_or_index.size == 1 and name_or_index.dtype.kind in "iu":
            name_or_index = int(name_or_index.reshape(()))  # e.g. np_random.integers(n, size=1)
        if isinstance(name_or_index, (int, np.integer)) and not isinstance(name_or_index, bool):
            if not 0 <= int(name_or_index) < len(names):
                raise UnknownObjectError(
                    f"object index {int(name_or_index)} is out of range; use 0..{len(names) - 1} "
                    f"or a name: {list(names)}"
                )
            return self._objects[names[int(name_or_index)]]
        if not isinstance(name_or_index, str):
            raise InvalidArgumentTypeError(
                f"an object is chosen by its name (str) or its index (int); got {name_or_index!r} "
                f"({type(name_or_index).__name__}). Valid names are {list(names)}"
            )
        if name_or_index not in self._objects:
            raise UnknownObjectError(
                f"unknown object {name_or_index!r}; valid names are {list(names)}"
            )
        return self._objects[name_or_index]

    @property
    def objects(self) -> tuple[str, ...]:
        """The catalogue: the same as :attr:`object_names`."""
        return self.object_names

    def demonstration_records(self, name: str | None = None) -> list[dict[str, Any]]:
        """Expert demonstrations of an object (the current one by default), with labels.

        Returns:
            A list of ``{"label": str, "psi": np.ndarray (6,), "cost": float, ...}``;
            ``psi`` is metric, in the object frame. ``cost`` is the verified simulated
            cost: for pouring the worst over its verification seeds; for scooping the
            lower median over 20 held-out reset seeds (a scoop is sensitive to the
            patty's reset), with ``worst_cost``, ``mean_cost`` and ``success_rate``
            beside it.
            The list is empty for an object without a verified demonstration (a user
            mesh, or a catalogue object the expert could not solve; see
            ``envs/data/<task>_demos.json``, key ``"failed"``).

        Raises:
            UnknownObjectError: If ``name`` is not one of :attr:`object_names`.
        """
        from envs.demos import load_demos

        obj = self.get_object(self._name_or_current(name))  # a name or an index
        if not _is_catalogue_object(obj):
            return []  # a user mesh or shape has none, even if it shares a catalogue object's name
        records = load_demos(self.task).get(obj.name, [])
        return [dict(d, psi=np.asarray(d["psi"], dtype=np.float64)) for d in records]

    def demonstrations(self, name: str | None = None) -> np.ndarray:
        """Expert demonstrations of an object as metric ``psi``, `d x 6` (object frame).

        Rows follow :meth:`demonstration_records` (pouring: left, then right); an object
        without demonstrations gives a `0 x 6` array.
        """
        records = self.demonstration_records(name)
        return np.stack([d["psi"] for d in records]) if records else np.zeros((0, 6))

    # ------------------------------------------------------------------ psi mapping
    def _name_or_current(self, name: str | None) -> str:
        if name is not None:
            return name
        if self._object is None:
            raise ResetNeededError("no current object; call reset() or pass a name")
        return self._object.name

    def psi_bounds(self, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``lo``, ``hi`` (`6` each) of metric ``psi`` for an object (see :mod:`envs.sim.psi`)."""
        obj = self.get_object(self._name_or_current(name))
        return psi_bounds(obj.bounds, self.psi_margin)

    @property
    def psi_low(self) -> np.ndarray:
        """Lower corner `6` of the current object's metric ``psi`` box."""
        return self.psi_bounds()[0]

    @property
    def psi_high(self) -> np.ndarray:
        """Upper corner `6` of the current object's metric ``psi`` box."""
        return self.psi_bounds()[1]

    def action_to_psi(self, action: np.ndarray, name: str | None = None) -> np.ndarray:
        """Metric ``psi`` `... x 6` of a normalised action for an object (the current one)."""
        return action_to_psi(action, *self.psi_bounds(name))

    def psi_to_action(self, psi: np.ndarray, name: str | None = None) -> np.ndarray:
        """Normalised action `... x 6` of metric ``psi`` for an object (the current one)."""
        return psi_to_action(psi, *self.psi_bounds(name))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        super().reset(seed=seed)
        self._ready, self._last_obs = False, None  # until this reset has built its scene
        if options is not None and not isinstance(options, Mapping):
            example = options if isinstance(options, (str, int, np.integer)) else self.object_names[0]
            raise InvalidArgumentTypeError(
                f"reset options must be a dict or None; got {options!r} (type {type(options).__name__}). "
                f"Pick an object by name or index with options={{\"object\": {example!r}}}"
            )
        options = dict(options or {})
        unknown = set(options) - {"object"}
        if unknown:
            raise InvalidArgumentError(
                f"unknown reset options {sorted(unknown, key=repr)}; the only option is 'object'")
        if options.get("object") is None:
            obj = self.get_object(int(self.np_random.integers(len(self._objects))))
        else:
            obj = self.get_object(options["object"])
        self._object = obj
        if self._world is None:
            if self.render_mode == "human":
                _check_display()
            self._world = World(gui=self.render_mode == "human")
        else:
            self._world.reset()
        self._build_scene(self._world, obj)
        obs = self._observe(obj)
        self._ready = True
        self._last_obs = obs
        return obs.copy(), self._info(obj)

    def _info(self, obj) -> dict[str, Any]:
        return {"object": obj.name, "features": dict(obj.features)}

    def _observe(self, obj) -> np.ndarray:
        if self.observation_mode == "full":
            pts = obj.sample_volume(self.num_points, seed=self.np_random)
        else:
            body = self._world.body(self.carried_name)
            pose = self._world.client.getBasePositionAndOrientation(body)
            pts = self.camera.capture(
                self._world, body, (np.asarray(pose[0]), np.asarray(pose[1])), obj.bounds,
                self.num_points, self.np_random,
            )
        return np.clip(np.asarray(pts, dtype=np.float32), -1.0, 1.0)

    def step(self, action):
        a = np.asarray(action)
        if a.shape != (6,):
            raise InvalidActionError(f"the action must have shape (6,); got shape {a.shape}")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise InvalidActionError(f"the action must be real numbers; got dtype {a.dtype}")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise InvalidActionError(f"the action has NaN or inf entries: {a.tolist()}")
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise InvalidActionError(
                f"the action {a.tolist()} is outside the action space [-1, 1]^6; clip it, or "
                "map metric psi with psi_to_action (or call execute_psi). If psi_to_action gave it, the "
                f"control lies outside this object's psi box (psi_margin={self.psi_margin}): execute it with "
                "execute_psi, or make the env with a larger psi_margin"
            )
        if not self._ready:  # (before the action's mapping, which needs the episode's object)
            raise ResetNeededError("the episode has ended (or never started); call reset() before step()")
        psi = self.action_to_psi(np.clip(a, -1.0, 1.0))
        info = self.execute_psi(psi)
        return self._last_obs.copy(), -float(info["cost"]), True, False, info

    def execute_psi(self, psi: np.ndarray, *, frame_every: int = 0) -> dict[str, Any]:
        """Execute metric ``psi`` (`6`, object frame) once on the current episode.

        This bypasses the action space, so ``psi`` may lie outside the current object's
        bounds (for example, another object's demonstration). The episode then ends;
        call ``reset`` before the next execution.

        Args:
            psi: The oriented point `6`, in metres, in the object frame.
            frame_every: If positive, ``info["frames"]`` holds an RGB frame every this
                many control steps.

        Returns:
            The step's ``info`` (it holds ``"cost"``).
        """
        if not self._ready:
            raise ResetNeededError(
                "the episode has ended (or never started); call reset() before executing psi"
            )
        p = np.asarray(psi)
        if not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)):
            raise InvalidActionError(
                f"psi must be real numbers in metres; got dtype {p.dtype} ({np.asarray(psi).tolist()!r})"
            )
        p = p.astype(np.float64)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise InvalidActionError(f"psi must be 6 finite numbers in metres; got {p.tolist()}")
        if isinstance(frame_every, bool) or not isinstance(frame_every, (int, np.integer)) or frame_every < 0:
            raise InvalidArgumentError(
                f"frame_every must be a whole number of control steps >= 0 (0: no frames); got {frame_every!r}"
            )
        self._ready = False  # (only once the arguments are checked: a refused call keeps the episode)
        frames: list[np.ndarray] = []
        steps = 0

        def on_step() -> None:  # after every control step: a frame every frame_every of them
            nonlocal steps
            steps += 1
            if frame_every > 0 and steps % frame_every == 0:
                frames.append(rgb_frame(self._world, self.view))

        info = self._execute(self._world, self._object, p, on_step)
        info.update(self._info(self._object))
        info["psi"] = p.copy()
        if frame_every > 0:
            info["frames"] = frames
        return info

    def render(self):
        if self.render_mode == "rgb_array":
            if self._world is None:
                raise ResetNeededError("nothing to render: call reset() first (after close(), reset() again)")
            return rgb_frame(self._world, self.view)
        return None

    def close(self) -> None:
        world, self._world = self._world, None
        if world is not None:
            world.close()
        self._ready = False

    def __del__(self):  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ subclass hooks
    #: Registry name of the carried object's body.
    carried_name: str = "object"

    def _build_scene(self, world: World, obj) -> None:
        raise NotImplementedError

    def _execute(self, world: World, obj, psi: np.ndarray, on_step: Callable[[], None]) -> dict[str, Any]:
        """Run the controller for ``psi``, calling ``on_step`` after every control step,
        and return the step's ``info`` (with ``"cost"``)."""
        raise NotImplementedError


def _check_display() -> None:
    """Raise instead of letting PyBullet's GUI end the process where there is no display."""
    import os
    import sys

    # PyBullet's GUI is X11 only: under Wayland it needs XWayland, which sets DISPLAY
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        raise InvalidArgumentError(
            'render_mode="human" needs an X display (DISPLAY is not set; PyBullet\'s GUI is X11 only, so '
            "under Wayland it needs XWayland) and PyBullet's GUI would end the process; use "
            'render_mode="rgb_array" for frames on a headless machine'
        )


def _is_catalogue_object(obj) -> bool:
    """Whether ``obj`` is the catalogue object of its name (built from the same family and
    parameters), whose stored demonstrations then apply to it."""
    from envs.objects import get_object

    try:
        reference = get_object(obj.name)
    except UnknownObjectError:
        return False
    return obj is reference or (obj.family == reference.family and _same(obj.params, reference.params))


def _same(a, b) -> bool:
    """Equality of parameter values: nested dicts, lists, numbers and numpy arrays."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        return bool(np.shape(a) == np.shape(b) and np.array_equal(np.asarray(a), np.asarray(b)))
    return bool(a == b)
