"""MuJoCo helpers shared by the plants: loading a scene, resolving names, rendering."""

from __future__ import annotations

import os
from pathlib import Path

# offscreen rendering: the GL backend is chosen when mujoco is first imported
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from safemm.plants.paths import model_path

__all__ = [
    "load_model",
    "joint_address",
    "body_id",
    "actuator_id",
    "warning_count",
    "FrameRenderer",
    "MujocoPlant",
]


def _mujoco():
    """The mujoco module, imported after ``MUJOCO_GL`` is set."""
    return mujoco


def load_model(scene: str | Path):
    """Compile an MJCF scene.

    Raises
    ------
    FileNotFoundError
        Naming the path when the file does not exist.
    ValueError
        Naming the path and MuJoCo's message when the file does not compile.
    """
    mujoco = _mujoco()
    path = model_path(scene)
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:
        raise ValueError(f"MJCF scene {path} failed to load: {err}") from err


def _object_id(model, objtype, name: str, what: str, scene) -> int:
    mujoco = _mujoco()
    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        raise ValueError(f"scene {scene} has no {what} named {name!r}")
    return int(i)


def joint_address(model, name: str, scene="") -> tuple[int, int]:
    """``(qpos address, dof address)`` of the named joint; ValueError naming it if absent."""
    mujoco = _mujoco()
    j = _object_id(model, mujoco.mjtObj.mjOBJ_JOINT, name, "joint", scene)
    return int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])


def body_id(model, name: str, scene="") -> int:
    """Id of the named body; ValueError naming it if absent."""
    mujoco = _mujoco()
    return _object_id(model, mujoco.mjtObj.mjOBJ_BODY, name, "body", scene)


def actuator_id(model, name: str, scene="") -> int:
    """Id of the named actuator; ValueError naming it if absent."""
    mujoco = _mujoco()
    return _object_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name, "actuator", scene)


def warning_count(data) -> int:
    """Total of MuJoCo's warning counters (``data.warning[i].number``)."""
    return int(sum(w.number for w in data.warning))


class FrameRenderer:
    """Offscreen RGB frames of a named camera (EGL by default, see ``MUJOCO_GL``).

    Parameters
    ----------
    model : mujoco.MjModel
    camera : str
        Camera name.
    size : tuple of int
        ``(width, height)`` in pixels.
    """

    def __init__(self, model, camera: str, size: tuple[int, int]) -> None:
        width, height = (int(s) for s in size)
        if width < 1 or height < 1:
            raise ValueError(f"render_size must be two positive ints, got {size!r}")
        self.model, self.camera, self.size = model, camera, (width, height)
        self._renderer = None

    def render(self, data) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 of the current ``data``."""
        if self._renderer is None:
            mujoco = _mujoco()
            width, height = self.size
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        """Free the GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class MujocoPlant:
    """What both MuJoCo plants share: the scene loaded once, the control step ``h`` kept
    apart from the physics step, the data, the tracking camera.

    Subclasses resolve their joint, actuator and body names once (with
    :func:`joint_address`, :func:`actuator_id`, :func:`body_id`, which name a missing one)
    and implement ``reset``, ``step``, ``truth`` and ``observe_at``.

    Parameters
    ----------
    scene : str or Path
        MJCF scene (a name inside ``models/`` or a path); a missing or invalid file raises
        an error naming it.
    h : float
        Control step (s); a whole number of physics steps, else ``ValueError``.
    physics_dt : float or None
        Physics step (s); the scene's ``timestep`` when None.
    render_size : tuple of int
        ``(width, height)`` of :meth:`render` frames.
    """

    def __init__(self, scene, h: float, physics_dt: float | None, render_size) -> None:
        from safemm.plants.base import steps_per_control

        self.scene = scene
        self.model = load_model(scene)
        if physics_dt is not None:
            self.model.opt.timestep = float(physics_dt)
        self.dt = float(self.model.opt.timestep)
        self.h = float(h)
        self.substeps = steps_per_control(self.h, self.dt)
        self._renderer = FrameRenderer(self.model, "track", render_size)

    def _make_data(self) -> None:
        """Create ``self.data`` once the subclass has finished editing the model."""
        self.data = mujoco.MjData(self.model)

    @property
    def warnings(self) -> int:
        """Total of MuJoCo's warning counters since the last reset."""
        return warning_count(self.data)

    def render(self) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 of the tracking camera."""
        return self._renderer.render(self.data)

    def close(self) -> None:
        """Release the renderer."""
        self._renderer.close()
