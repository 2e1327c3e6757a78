"""The MuJoCo world of a run as rerun 3-D primitives (:class:`MujocoWorld`).

The model's geoms are read from the MJCF (``RunInfo.mjcf_path``) with
:class:`mujoco.MjModel` and logged once, in their bodies' frames: boxes and planes as
:class:`rerun.Boxes3D`, spheres and ellipsoids as :class:`rerun.Ellipsoids3D`, capsules as
:class:`rerun.Capsules3D`, cylinders as :class:`rerun.Cylinders3D`, meshes as
:class:`rerun.Mesh3D`. Each step the bodies are posed from the plant's state: every state
component whose name is a joint of the model (the car's ``X``, ``Y``, ``psi``, the
quadrotor's ``y``, ``z``, ``theta``) sets that joint, the other joints stay at their
reference position, and forward kinematics gives each body's pose
(:class:`rerun.Transform3D` on ``world/bodies/<body>``).

Entity tree::

    world/bodies/<body>/<kind>    geoms of the visible groups 0-2 (kind: boxes, planes,
                                  ellipsoids, capsules, cylinders, mesh_<geom id>)
    world/hidden/<body>/<kind>    geoms of groups 3-5 (collision shapes; hidden by default,
                                  as in MuJoCo's viewer)

Height fields and SDF geoms have no rerun primitive; they are left out with a warning.

A run without an MJCF (the ODE plants: ``quad_paper``, ``car_paper``, ``boat_ode``, every
user system) gets a :class:`PlaneWorld` instead: the main plane's two states as the
world's ``x`` and ``y`` (``z`` up), a ground slab under the plane's extent
(``world/bodies/ground/boxes``) and the vehicle as a marker (``world/bodies/vehicle/
ellipsoids``), with the same interface, so the logger draws the sets, the certified
boxes and the path on it as on a MuJoCo scene.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

__all__ = ["MujocoWorld", "PlaneWorld", "GEOM_KINDS", "HIDDEN_GROUP"]

HIDDEN_GROUP = 3
"""Geoms of this group and above are logged under ``world/hidden`` (MuJoCo's viewer
hides groups 3-5 by default)."""

GEOM_KINDS = {0: "planes", 2: "ellipsoids", 3: "capsules", 4: "ellipsoids", 5: "cylinders", 6: "boxes", 7: "mesh"}
"""Entity name of each drawable ``mjtGeom`` type (plane, sphere, capsule, ellipsoid,
cylinder, box, mesh)."""

PLANE_HALF_SIZE = 50.0
"""Half size (m) drawn for an infinite plane (MJCF size 0)."""


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo's ``(w, x, y, z)`` quaternions as rerun's ``(x, y, z, w)``, shape ``(..., 4)``."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _rotate(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``v`` (shape ``(3,)``) by the unit quaternion ``q`` ``(w, x, y, z)``."""
    w, u = float(q_wxyz[0]), np.asarray(q_wxyz[1:], dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


@dataclass(frozen=True)
class _Geom:
    body: int
    kind: str
    index: int
    hidden: bool


class MujocoWorld:
    """Geoms and body poses of an MJCF model, for a rerun 3-D view.

    Parameters
    ----------
    mjcf_path : str or Path
        The scene file.
    state_names : sequence of str
        Names of the plant's state components; those equal to a joint's name set it.

    Raises
    ------
    ValueError
        If the file does not exist or MuJoCo cannot load it (the message names it).
    """

    def __init__(self, mjcf_path: str | Path, state_names) -> None:
        import mujoco

        path = Path(mjcf_path)
        if not path.is_file():
            raise ValueError(f"no MJCF file at {path}")
        try:
            self.model = mujoco.MjModel.from_xml_path(str(path))
        except Exception as exc:
            raise ValueError(f"MuJoCo cannot load {path}: {exc}") from None
        self._mujoco = mujoco
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.state_names = tuple(state_names)
        self.body_names = [m.body(i).name or f"body_{i}" for i in range(m.nbody)]
        # state component -> qpos address of the joint of the same name (scalar joints only)
        self._qadr: dict[int, int] = {}
        self._slide_axis: dict[int, tuple[int, np.ndarray]] = {}  # state component -> (body, axis)
        slide, hinge = int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)
        for j in range(m.njnt):
            name = m.joint(j).name
            if name in self.state_names and int(m.jnt_type[j]) in (slide, hinge):
                i = self.state_names.index(name)
                self._qadr[i] = int(m.jnt_qposadr[j])
                b = int(m.jnt_bodyid[j])
                if int(m.jnt_type[j]) == slide and m.body_parentid[b] == 0 and np.allclose(m.body_quat[b], [1, 0, 0, 0]):
                    self._slide_axis[i] = (b, np.array(m.jnt_axis[j], float))
        moving = np.zeros(m.nbody, bool)
        for b in range(1, m.nbody):
            moving[b] = m.body_dofnum[b] > 0 or m.body_mocapid[b] >= 0 or moving[m.body_parentid[b]]
        self.moving = [b for b in range(1, m.nbody) if moving[b]]
        self.fixed = [b for b in range(1, m.nbody) if not moving[b]]
        self.geoms: list[_Geom] = []
        skipped = []
        for g in range(m.ngeom):
            kind = GEOM_KINDS.get(int(m.geom_type[g]))
            if kind is None:
                skipped.append(m.geom(g).name or str(g))
                continue
            self.geoms.append(_Geom(int(m.geom_bodyid[g]), kind, g, int(m.geom_group[g]) >= HIDDEN_GROUP))
        if skipped:
            warnings.warn(f"{path.name}: geoms {skipped} (height fields, SDFs) have no rerun primitive and are not drawn",
                          UserWarning, stacklevel=2)

    # -- geometry ------------------------------------------------------------------------
    def body_path(self, body: int, hidden: bool = False) -> str:
        """Entity path of ``body``'s frame (``world`` for the world body)."""
        if body == 0:
            return "world/hidden" if hidden else "world/bodies"
        return f"world/{'hidden' if hidden else 'bodies'}/{self.body_names[body]}"

    def geom_rgba(self, g: int) -> np.ndarray:
        """RGBA (uint8) of geom ``g``: its material's colour (times its texture's mean colour)
        when it has one, else its own ``rgba``."""
        m = self.model
        rgba = np.array(m.geom_rgba[g], float)
        mat = int(m.geom_matid[g])
        if mat >= 0:
            rgba = np.array(m.mat_rgba[mat], float)
            tex = [int(t) for t in np.atleast_1d(m.mat_texid[mat]) if t >= 0]
            if tex:
                t = tex[0]
                n = int(m.tex_width[t] * m.tex_height[t] * m.tex_nchannel[t])
                px = np.asarray(m.tex_data[m.tex_adr[t]:m.tex_adr[t] + n], float).reshape(-1, int(m.tex_nchannel[t]))
                rgba[:3] *= px[:, :3].mean(axis=0) / 255.0
        return np.clip(np.round(rgba * 255), 0, 255).astype(np.uint8)

    def geom_entities(self) -> dict[str, list[int]]:
        """Entity path of every drawn geom batch -> the geom ids it holds."""
        out: dict[str, list[int]] = {}
        for geom in self.geoms:
            root = self.body_path(geom.body, geom.hidden)
            key = f"{root}/{geom.kind}_{geom.index}" if geom.kind == "mesh" else f"{root}/{geom.kind}"
            out.setdefault(key, []).append(geom.index)
        return out

    def _archetype(self, kind: str, ids: list[int]):
        m = self.model
        pos = np.array(m.geom_pos[ids], float)
        quat = np.array(m.geom_quat[ids], float)
        size = np.array(m.geom_size[ids], float)
        colors = np.array([self.geom_rgba(g) for g in ids])
        q = [rr.Quaternion(xyzw=v) for v in _xyzw(quat)]
        if kind == "boxes":
            return rr.Boxes3D(centers=pos, half_sizes=size, quaternions=q, colors=colors, fill_mode="solid")
        if kind == "planes":
            half = np.where(size[:, :2] > 0, size[:, :2], PLANE_HALF_SIZE)
            thin = np.full((len(ids), 1), 1e-3)
            # the top face at the plane, so that geoms resting on it do not flicker
            centers = pos - np.array([_rotate(qq, np.array([0.0, 0.0, 1e-3])) for qq in quat])
            return rr.Boxes3D(centers=centers, half_sizes=np.hstack([half, thin]), quaternions=q, colors=colors, fill_mode="solid")
        if kind == "ellipsoids":
            types = np.asarray(m.geom_type[ids])
            half = np.where((types == 2)[:, None], size[:, :1].repeat(3, axis=1), size)
            return rr.Ellipsoids3D(centers=pos, half_sizes=half, quaternions=q, colors=colors, fill_mode="solid")
        if kind == "capsules":
            # rerun's capsule starts at its origin and runs along +z; MuJoCo's is centred
            starts = pos - np.array([_rotate(qq, np.array([0.0, 0.0, s[1]])) for qq, s in zip(quat, size)])
            return rr.Capsules3D(lengths=2 * size[:, 1], radii=size[:, 0], translations=starts, quaternions=q,
                                 colors=colors, fill_mode="solid")
        if kind == "cylinders":
            return rr.Cylinders3D(lengths=2 * size[:, 1], radii=size[:, 0], centers=pos, quaternions=q,
                                  colors=colors, fill_mode="solid")
        if kind == "mesh":
            (g,) = ids
            mid = int(m.geom_dataid[g])
            v0, nv = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
            f0, nf = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
            verts = np.array(m.mesh_vert[v0:v0 + nv], float)
            verts = np.array([_rotate(quat[0], v) for v in verts]) + pos[0]
            return rr.Mesh3D(vertex_positions=verts, triangle_indices=np.array(m.mesh_face[f0:f0 + nf]),
                             albedo_factor=colors[0])
        raise ValueError(f"unknown geom kind {kind!r}")

    def log_geoms(self, rec: rr.RecordingStream) -> None:
        """Log every drawable geom once (static), in its body's frame, and the poses of the
        bodies that cannot move."""
        for key, ids in self.geom_entities().items():
            kind = key.rsplit("/", 1)[1].split("_")[0]
            rec.log(key, self._archetype(kind, ids), static=True)
        self._kinematics(None)
        for b in self.fixed:
            for hidden in (False, True):
                rec.log(self.body_path(b, hidden), self._transform(b), static=True)

    # -- poses ---------------------------------------------------------------------------
    def _kinematics(self, x: np.ndarray | None) -> None:
        d = self.data
        d.qpos[:] = self.model.qpos0
        if x is not None:
            for i, adr in self._qadr.items():
                d.qpos[adr] = float(x[i])
        self._mujoco.mj_kinematics(self.model, d)

    def _transform(self, b: int) -> rr.Transform3D:
        return rr.Transform3D(translation=np.array(self.data.xpos[b], float),
                              quaternion=rr.Quaternion(xyzw=_xyzw(self.data.xquat[b])))

    def body_poses(self, x: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World pose ``(position (3,), quaternion (w, x, y, z))`` of every moving body
        for the state ``x``."""
        self._kinematics(np.asarray(x, float))
        return {self.body_names[b]: (np.array(self.data.xpos[b], float), np.array(self.data.xquat[b], float)) for b in self.moving}

    def log_poses(self, rec: rr.RecordingStream, x: np.ndarray) -> None:
        """Pose the moving bodies for the state ``x`` at the recording's current time."""
        self._kinematics(np.asarray(x, float))
        for b in self.moving:
            tf = self._transform(b)
            rec.log(self.body_path(b), tf)
            rec.log(self.body_path(b, True), tf)

    def plane_axes(self, plane: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(origin (3,), axis_a (3,), axis_b (3,))`` such that the state values ``(a, b)``
        on ``plane`` are the world point ``origin + a axis_a + b axis_b``; None unless both
        components are slide joints of the same body, attached to the world unrotated."""
        if not all(i in self._slide_axis for i in plane):
            return None
        (ba, aa), (bb, ab) = (self._slide_axis[i] for i in plane)
        if ba != bb:
            return None
        return np.array(self.model.body_pos[ba], float), aa, ab


class PlaneWorld:
    """The 3-D view of a run without an MJCF (module docstring): the main plane ``plane``
    (two state indices) laid on the ground, the vehicle a sphere on it.

    Parameters
    ----------
    state_names : sequence of str
    plane : (int, int)
        The state components drawn as the world's ``x`` and ``y`` (state units as m).
    extent : Box
        The plane's drawn extent (two components): the ground slab's size and the
        marker's (2 % of the diagonal).
    """

    def __init__(self, state_names, plane, extent) -> None:
        self.state_names = tuple(state_names)
        self.plane = (int(plane[0]), int(plane[1]))
        lo, hi = np.asarray(extent.lo, float), np.asarray(extent.hi, float)
        self.lo, self.hi = lo, hi
        self.radius = 0.02 * float(np.hypot(*(hi - lo)))

    def geom_entities(self) -> dict:
        """The entities :meth:`log_geoms` and :meth:`log_poses` log."""
        return {"world/bodies/ground/boxes": (), "world/bodies/vehicle/ellipsoids": ()}

    def log_geoms(self, rec: rr.RecordingStream) -> None:
        """The ground slab under the plane's extent, once (static)."""
        c = np.append(0.5 * (self.lo + self.hi), -0.05 * self.radius)
        half = np.append(0.5 * (self.hi - self.lo), 0.05 * self.radius)
        rec.log("world/bodies/ground/boxes", rr.Boxes3D(centers=[c], half_sizes=[half],
                                                        colors=[(235, 235, 235, 255)],
                                                        fill_mode="solid"), static=True)

    def log_poses(self, rec: rr.RecordingStream, x: np.ndarray) -> None:
        """The vehicle's marker at the state ``x`` at the recording's current time."""
        x = np.asarray(x, float)
        p = [float(x[self.plane[0]]), float(x[self.plane[1]]), self.radius]
        rec.log("world/bodies/vehicle/ellipsoids",
                rr.Ellipsoids3D(centers=[p], half_sizes=[[self.radius] * 3],
                                colors=[(40, 40, 40, 255)], fill_mode="solid"))

    def plane_axes(self, plane) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(origin, axis_a, axis_b)`` of the main plane on the ground; None for another."""
        if tuple(int(i) for i in plane) != self.plane:
            return None
        return np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
