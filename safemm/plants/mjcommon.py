"""MuJoCo helpers shared by the plants: loading a scene, resolving names, rendering."""

from __future__ import annotations

import os
from pathlib import Path

# offscreen rendering: the GL backend is chosen when mujoco is first imported
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from safemm.plants.paths import model_path  # noqa: E402

__all__ = [
    "load_model",
    "joint_address",
    "body_id",
    "actuator_id",
    "warning_count",
    "FrameRenderer",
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
