"""``make_plant``: build an ODE or MuJoCo plant by name."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from safemm.plants.base import Plant
from safemm.plants.car import CarPlant
from safemm.plants.ode import OdePlant
from safemm.plants.quadrotor import QuadrotorPlant
from safemm.plants.truths import ReferenceWind, reference_ice
from safemm.systems import make_system

__all__ = ["make_plant", "mujoco_plant_factory"]

KINDS = ("ode", "mujoco")


def mujoco_plant_factory(system) -> Callable:
    """The MuJoCo plant factory of a declared system: the ``mujoco_plant`` attribute of
    the module that defines its dynamics ``f`` (a user's file can ship its plant next to
    its system), else of ``safemm.plants.<system name>`` (the boat's,
    :mod:`safemm.plants.boat`). It is called as ``mujoco_plant(system, h=..., truth=...,
    scene=..., physics_dt=..., **kw)``.

    Raises
    ------
    ValueError
        When neither module has one, naming both.
    """
    name = str(getattr(system, "name", ""))
    owner = getattr(getattr(system, "dynamics", None), "__module__", None)
    places = [owner] if owner else []
    if name.isidentifier():
        places.append(f"safemm.plants.{name}")
    for where in places:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as exc:
            if exc.name != where:
                raise
            continue
        factory = getattr(module, "mujoco_plant", None)
        if callable(factory):
            return factory
    raise ValueError(
        f"the declared system {name!r} has no MuJoCo plant: define mujoco_plant(system, *, h, "
        f"truth, scene, physics_dt) in {' or '.join(places) or 'its module'}, or use the "
        "'ode' plant"
    )


def make_plant(
    kind: str,
    system_name: str,
    *,
    h: float,
    truth: Callable[[np.ndarray], np.ndarray] | None = None,
    scene: str | Path | None = None,
    physics_dt: float | None = None,
    **kw,
) -> Plant:
    """Build a plant.

    Parameters
    ----------
    kind : {"ode", "mujoco"}
        The paper's exact equations (:class:`OdePlant`) or the MuJoCo model.
    system_name : str
        ``"car"`` or ``"quadrotor"``; with ``system=`` a declared system
        (:mod:`safemm.declare`), its name: for ``"ode"`` a truth is then required, for
        ``"mujoco"`` the plant is the system's :func:`mujoco_plant_factory`.
    h : float
        Control step (s).
    truth : callable, optional
        Ground truth of the unknown function. ODE: defaults to :func:`reference_ice` or
        :class:`ReferenceWind`. MuJoCo quadrotor: the wind. MuJoCo car: not accepted (the
        ice lives in the scene's friction patches).
    scene : str or Path, optional
        MuJoCo scene; the model's default when None. Not accepted for ``"ode"``.
    physics_dt : float, optional
        MuJoCo physics step (s). Not accepted for ``"ode"``.
    **kw
        Passed to the plant's constructor. For ``"ode"``, ``system=`` overrides the system
        (default ``make_system(system_name)``, the paper's units) and ``path_points``,
        ``obs_noise``, ``seed`` are the :class:`OdePlant` options.

    Raises
    ------
    ValueError
        Unknown ``kind`` or ``system_name``, or an option the chosen plant does not take.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown plant kind {kind!r}; expected one of {KINDS}")
    declared = hasattr(kw.get("system"), "unknown_from_derivative")
    if system_name not in ("car", "quadrotor") and not declared:
        raise ValueError(
            f"unknown system {system_name!r}; expected 'car' or 'quadrotor' (or "
            "system= a declared system)"
        )
    if kind == "ode":
        for name, value in (("scene", scene), ("physics_dt", physics_dt)):
            if value is not None:
                raise ValueError(f"{name}={value!r} is a MuJoCo option; the ODE plant has none")
        system = kw.pop("system", None) or make_system(system_name)
        if truth is None and declared and system_name not in ("car", "quadrotor"):
            raise ValueError(f"the ODE plant of the declared system {system_name!r} needs a truth")
        if truth is None:
            truth = reference_ice() if system_name == "car" else ReferenceWind()
        return OdePlant(system, truth, h, **kw)
    if declared and system_name not in ("car", "quadrotor"):
        factory = mujoco_plant_factory(kw["system"])
        return factory(kw.pop("system"), h=h, truth=truth, scene=scene, physics_dt=physics_dt, **kw)
    extra = {} if scene is None else {"scene": scene}
    if system_name == "car":
        if truth is not None:
            raise ValueError(
                "the MuJoCo car's ground truth is the friction of its scene's road patches; "
                f"truth={truth!r} cannot be applied (generate another scene instead)"
            )
        return CarPlant(h, physics_dt=physics_dt, **extra, **kw)
    return QuadrotorPlant(h, wind=truth, physics_dt=physics_dt, **extra, **kw)
