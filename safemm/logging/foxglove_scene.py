"""The MuJoCo world as a Foxglove 3-D scene (:class:`MujocoScene`).

The MJCF is loaded with :class:`mujoco.MjModel`; every geom becomes Foxglove primitives in
the frame of its body (``mj/<body>``; the world body's geoms in ``world``):

========== ==============================================================================
MuJoCo     Foxglove
========== ==============================================================================
box        one ``CubePrimitive``, size ``2 * size``
sphere     one ``SpherePrimitive``, diameter ``2 * size[0]``
ellipsoid  one ``SpherePrimitive``, diameters ``2 * size``
cylinder   one ``CylinderPrimitive``, diameter ``2 * size[0]``, height ``2 * size[1]``
capsule    one ``CylinderPrimitive`` (as a cylinder) and two ``SpherePrimitive`` end caps
plane      one ``TriangleListPrimitive`` (two triangles; an infinite plane, size 0, is
           drawn :data:`INFINITE_PLANE_HALF` m wide)
mesh       one ``TriangleListPrimitive`` of the mesh's faces
========== ==============================================================================

Height fields and SDF geoms are left out with a warning naming them. Geoms of groups 0-2
(the ones MuJoCo's viewer shows) go to :meth:`MujocoScene.scene_update` ``(hidden=False)``,
the others (collision-only shapes) to ``hidden=True``, which the layouts keep switched off.
The entities are ``frame_locked``; :meth:`MujocoScene.transforms` poses the bodies from a
state vector, setting each slide or hinge joint named like a state to that state's value
(car ``X``, ``Y``, ``psi``; quadrotor ``y``, ``z``, ``theta``) and running
``mj_kinematics``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from foxglove import messages as fm

__all__ = ["MujocoScene", "GeomSpec", "mjcf_geoms", "body_frame", "INFINITE_PLANE_HALF", "VISIBLE_GROUPS"]

INFINITE_PLANE_HALF = 50.0
"""Half width (m) at which a plane of size 0 (infinite in MuJoCo) is drawn."""

VISIBLE_GROUPS = (0, 1, 2)
"""Geom groups MuJoCo's viewer shows by default; the rest are drawn hidden."""

_T = mujoco.mjtGeom
_NAMES = {
    int(_T.mjGEOM_PLANE): "plane", int(_T.mjGEOM_HFIELD): "hfield", int(_T.mjGEOM_SPHERE): "sphere",
    int(_T.mjGEOM_CAPSULE): "capsule", int(_T.mjGEOM_ELLIPSOID): "ellipsoid", int(_T.mjGEOM_CYLINDER): "cylinder",
    int(_T.mjGEOM_BOX): "box", int(_T.mjGEOM_MESH): "mesh", int(_T.mjGEOM_SDF): "sdf",
}
_DRAWN = ("plane", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh")


@dataclass(frozen=True)
class GeomSpec:
    """One MuJoCo geom as the scene draws it (in its body's frame)."""

    name: str
    """Geom name (``geom<i>`` if unnamed)."""
    type: str
    """``"box"``, ``"sphere"``, ``"capsule"``, ``"ellipsoid"``, ``"cylinder"``, ``"plane"``,
    ``"mesh"``, ``"hfield"`` or ``"sdf"``."""
    body: int
    """Body id (0: the world)."""
    group: int
    size: np.ndarray
    """MuJoCo's ``geom_size``, shape ``(3,)``."""
    pos: np.ndarray
    """Position in the body frame, shape ``(3,)``."""
    quat: np.ndarray
    """Orientation in the body frame, ``(w, x, y, z)``."""
    rgba: np.ndarray
    """Colour: the geom's, or its material's when it has one."""
    mesh: int = -1
    """Mesh id of a mesh geom."""


def _name(model: mujoco.MjModel, obj, i: int, prefix: str) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"{prefix}{i}"


def body_frame(model: mujoco.MjModel, body: int) -> str:
    """Foxglove frame id of a body: ``world`` for the world body, else ``mj/<name>``."""
    return "world" if body == 0 else f"mj/{_name(model, mujoco.mjtObj.mjOBJ_BODY, body, 'body')}"


def mjcf_geoms(model: mujoco.MjModel) -> list[GeomSpec]:
    """Every geom of ``model``, in MuJoCo's order."""
    out = []
    for i in range(model.ngeom):
        mat = int(model.geom_matid[i])
        rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[i]
        out.append(GeomSpec(
            name=_name(model, mujoco.mjtObj.mjOBJ_GEOM, i, "geom"),
            type=_NAMES.get(int(model.geom_type[i]), f"type{int(model.geom_type[i])}"),
            body=int(model.geom_bodyid[i]),
            group=int(model.geom_group[i]),
            size=np.array(model.geom_size[i], float),
            pos=np.array(model.geom_pos[i], float),
            quat=np.array(model.geom_quat[i], float),
            rgba=np.array(rgba, float),
            mesh=int(model.geom_dataid[i]) if int(model.geom_type[i]) == int(_T.mjGEOM_MESH) else -1,
        ))
    return out


def _quat(q_wxyz) -> fm.Quaternion:
    w, x, y, z = (float(v) for v in q_wxyz)
    return fm.Quaternion(x=x, y=y, z=z, w=w)


def _vec(v) -> fm.Vector3:
    return fm.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _color(rgba) -> fm.Color:
    return fm.Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def _rotate(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.asarray(q_wxyz, float))
    return out


class _Primitives:
    """Foxglove primitives of some geoms, by kind."""

    def __init__(self) -> None:
        self.cubes: list = []
        self.spheres: list = []
        self.cylinders: list = []
        self.triangles: list = []

    def add(self, model: mujoco.MjModel, g: GeomSpec) -> None:
        pose = fm.Pose(position=_vec(g.pos), orientation=_quat(g.quat))
        color, s = _color(g.rgba), g.size
        if g.type == "box":
            self.cubes.append(fm.CubePrimitive(pose=pose, size=_vec(2 * s), color=color))
        elif g.type == "sphere":
            self.spheres.append(fm.SpherePrimitive(pose=pose, size=_vec([2 * s[0]] * 3), color=color))
        elif g.type == "ellipsoid":
            self.spheres.append(fm.SpherePrimitive(pose=pose, size=_vec(2 * s), color=color))
        elif g.type in ("cylinder", "capsule"):
            self.cylinders.append(fm.CylinderPrimitive(pose=pose, size=_vec([2 * s[0], 2 * s[0], 2 * s[1]]),
                                                       bottom_scale=1.0, top_scale=1.0, color=color))
            if g.type == "capsule":
                axis = _rotate(g.quat, np.array([0.0, 0.0, s[1]]))
                for sign in (1.0, -1.0):
                    cap = fm.Pose(position=_vec(g.pos + sign * axis), orientation=_quat(g.quat))
                    self.spheres.append(fm.SpherePrimitive(pose=cap, size=_vec([2 * s[0]] * 3), color=color))
        elif g.type == "plane":
            hx = s[0] if s[0] > 0 else INFINITE_PLANE_HALF
            hy = s[1] if s[1] > 0 else INFINITE_PLANE_HALF
            corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
            pts = [fm.Point3(x=float(a), y=float(b), z=0.0) for a, b in corners]
            self.triangles.append(fm.TriangleListPrimitive(pose=pose, points=[pts[i] for i in (0, 1, 2, 0, 2, 3)],
                                                           color=color))
        elif g.type == "mesh":
            va, vn = int(model.mesh_vertadr[g.mesh]), int(model.mesh_vertnum[g.mesh])
            fa, fn = int(model.mesh_faceadr[g.mesh]), int(model.mesh_facenum[g.mesh])
            verts = model.mesh_vert[va:va + vn]
            faces = model.mesh_face[fa:fa + fn].reshape(-1)
            pts = [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in verts[faces]]
            self.triangles.append(fm.TriangleListPrimitive(pose=pose, points=pts, color=color))
        else:
            raise ValueError(f"geom {g.name!r} has type {g.type!r}, which the scene does not draw")

    def __bool__(self) -> bool:
        return bool(self.cubes or self.spheres or self.cylinders or self.triangles)


class MujocoScene:
    """The geoms of an MJCF scene as Foxglove entities, and its bodies posed from states.

    Parameters
    ----------
    mjcf_path : str or Path
        The scene file (its ``<include>``s are followed by MuJoCo).
    state_names : sequence of str
        The system's state names: a slide or hinge joint with one of these names is set
        to that state's value by :meth:`transforms`.

    Raises
    ------
    FileNotFoundError
        If ``mjcf_path`` does not exist.
    ValueError
        If MuJoCo cannot load it (the message names the file and MuJoCo's error).
    """

    def __init__(self, mjcf_path: str | Path, state_names) -> None:
        path = Path(mjcf_path)
        if not path.is_file():
            raise FileNotFoundError(f"MJCF file not found: {path}")
        try:
            self.model = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as exc:
            raise ValueError(f"MuJoCo cannot load {path}: {exc}") from None
        self.data = mujoco.MjData(self.model)
        self.state_names = tuple(state_names)
        self.geoms = mjcf_geoms(self.model)
        skipped = [g.name for g in self.geoms if g.type not in _DRAWN]
        if skipped:
            warnings.warn(f"{path.name}: geoms {skipped} (height fields or SDFs) are not drawn in Foxglove",
                          stacklevel=2)
        m = self.model
        self._joints: list[tuple[int, int]] = []  # (state index, qpos address)
        for j in range(m.njnt):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            kind = int(m.jnt_type[j])
            if name in self.state_names and kind in (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)):
                self._joints.append((self.state_names.index(name), int(m.jnt_qposadr[j])))
        self.bodies = sorted({g.body for g in self.geoms if g.body != 0 and g.type in _DRAWN})
        """Ids of the moving bodies that carry drawn geoms (one frame each)."""
        mujoco.mj_kinematics(m, self.data)

    def joint_axis(self, state_name: str) -> np.ndarray | None:
        """World direction of the slide joint named ``state_name`` at the model's rest
        pose, or None if there is none."""
        m = self.model
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, state_name)
        if j < 0 or int(m.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_SLIDE):
            return None
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        return np.array(d.xaxis[j], float)

    def frames(self) -> list[str]:
        """Frame ids of :attr:`bodies`."""
        return [body_frame(self.model, b) for b in self.bodies]

    def scene_update(self, stamp: fm.Timestamp, hidden: bool = False) -> fm.SceneUpdate:
        """One entity per body (id ``mujoco/<frame>``, ``mujoco/hidden/<frame>``) with the primitives of its drawn geoms
        of the visible groups (``hidden`` false) or of the other groups (true); each
        entity's metadata lists its geoms' names in order (key ``geoms``)."""
        ents = []
        by_body: dict[int, list[GeomSpec]] = {}
        for g in self.geoms:
            if g.type in _DRAWN and (g.group in VISIBLE_GROUPS) != hidden:
                by_body.setdefault(g.body, []).append(g)
        for body, geoms in sorted(by_body.items()):
            prim = _Primitives()
            for g in geoms:
                prim.add(self.model, g)
            frame = body_frame(self.model, body)
            ents.append(fm.SceneEntity(
                timestamp=stamp, frame_id=frame, id=f"mujoco/{'hidden/' if hidden else ''}{frame}", frame_locked=True,
                metadata=[fm.KeyValuePair(key="geoms", value=",".join(g.name for g in geoms))],
                cubes=prim.cubes, spheres=prim.spheres, cylinders=prim.cylinders, triangles=prim.triangles,
            ))
        return fm.SceneUpdate(entities=ents)

    def pose(self, x) -> tuple[np.ndarray, np.ndarray]:
        """World positions ``(B, 3)`` and orientations ``(B, 4)`` (w, x, y, z) of
        :attr:`bodies` at state ``x``."""
        x = np.asarray(x, float)
        if x.shape != (len(self.state_names),):
            raise ValueError(f"state must have shape ({len(self.state_names)},), got {x.shape}")
        m, d = self.model, self.data
        d.qpos[:] = m.qpos0
        for i, adr in self._joints:
            d.qpos[adr] = x[i]
        mujoco.mj_kinematics(m, d)
        return np.array(d.xpos[self.bodies]), np.array(d.xquat[self.bodies])

    def transforms(self, x, stamp: fm.Timestamp) -> fm.FrameTransforms:
        """``world`` -> ``mj/<body>`` for every body of :attr:`bodies` at state ``x``."""
        pos, quat = self.pose(x)
        return fm.FrameTransforms(transforms=[
            fm.FrameTransform(timestamp=stamp, parent_frame_id="world", child_frame_id=f,
                              translation=_vec(p), rotation=_quat(q))
            for f, p, q in zip(self.frames(), pos, quat)
        ])
