"""Scenarios as data: frozen dataclasses loaded from TOML files and validated.

A :class:`Scenario` holds everything a closed-loop run of the paper's method needs: the
system and its parameter overrides, the plant, the control step ``h``, the MPC horizon
``D`` and the number of sub-intervals per step (section V), the start state, the input
box ``U``, the safe box ``X_s`` (the terminal set of the backup policy), the goal box and
the unsafe boxes ``X_u`` (eq. (19)), the GP's hyper-parameters and first observations,
the ground truth of the unknown function, the cost of eqs. (21)-(22) and the planner's
settings.

Scenario files are TOML (see ``docs/scenario_schema.md``); the key names are the field
names below. Four files are shipped with the package (:func:`builtin_scenarios`):
``car_paper`` and ``quad_paper`` reproduce ``case_studies.md`` A and B with the paper's
equations as the plant, ``car`` and ``quad`` run the same tasks on the MuJoCo plants.

>>> s = load_scenario("car_paper")
>>> s.h, s.horizon, s.substeps
(0.05, 4, 7)

Every check raises :class:`ScenarioError` (a ``ValueError``; wrong types raise
:class:`ScenarioTypeError`, also a ``TypeError``) whose message names the offending key
path (``gp.sigma_f``, ``unsafe[2].lo``, ``safe.hi[3] (v)``) and value; the loaders prefix
the file. Unknown keys are errors that suggest the closest known key.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.util
import math
import re
import sys
import tomllib
import warnings
from dataclasses import dataclass, field
from importlib import resources
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from safemm.box import Box
from safemm.systems import SYSTEMS, CarParams, QuadParams, System, make_system

__all__ = [
    "ScenarioError",
    "ScenarioTypeError",
    "GPConfig",
    "CostConfig",
    "PlannerConfig",
    "SafetyConfig",
    "Scenario",
    "load_scenario",
    "builtin_scenarios",
    "scenario_from_dict",
    "scenario_to_dict",
    "scenario_to_toml",
    "validate",
    "parse_number",
    "PLANTS",
    "TRUTHS",
    "GP_BOUNDS",
    "INTEGRATORS",
    "EXPLORE_COSTS",
    "DISTANCES",
    "is_user_spec",
    "load_user_object",
    "system_planes",
]

PLANTS = ("mujoco", "ode")
"""Plant kinds: the MuJoCo model or the paper's equations integrated by an ODE solver."""
TRUTHS = ("reference_ice", "reference_wind", "random_wind", "scene", "data")
"""Ground truths of the unknown function ``w = g(x)``."""
GP_BOUNDS = ("certified", "reference")
"""How the GP band is bounded over a box: sound tables, or the paper's grid sampling."""
INTEGRATORS = ("certified", "rk4")
"""Integrators of the embedding system."""
EXPLORE_COSTS = ("info", "altitude")
"""Explore costs: eq. (22) (car) or ``-sum_d C_d,z`` (quadrotor)."""
DISTANCES = ("euclidean", "geodesic")
"""The distance to the goal in eq. (22): straight, or around the unsafe boxes
(:class:`safemm.distance.GeodesicDistance`)."""

# Which (system, plant) pairs each truth serves. The MuJoCo car's ice is its scene's
# friction patches; the quadrotor's wind is a force the plant applies, on either plant.
_TRUTH_USE = {
    "reference_ice": {("car", "ode")},
    "reference_wind": {("quadrotor", "ode"), ("quadrotor", "mujoco")},
    "random_wind": {("quadrotor", "ode"), ("quadrotor", "mujoco")},
    "scene": {("car", "mujoco")},
    "data": {("car", "ode"), ("car", "mujoco"), ("quadrotor", "ode"), ("quadrotor", "mujoco")},
}
_PARAMS = {"car": CarParams, "quadrotor": QuadParams}
# The plane drawn by plots: (X, Y) for the car, (y, z) for the quadrotor.
_PLANES = {"car": (0, 1), "quadrotor": (0, 2)}
_DT_RTOL = 1e-9


class ScenarioError(ValueError):
    """An invalid scenario; the message names the key path and the offending value."""


class ScenarioTypeError(ScenarioError, TypeError):
    """A scenario value of the wrong type."""


# ---------------------------------------------------------------------------------------
# User objects: "path/to/file.py:attribute" or "module:attribute"
# ---------------------------------------------------------------------------------------

AUTO_CONTROLLERS = ("auto", "auto-brake")
"""``[safety] controller`` values that generate the law from the declared model instead
of naming a user object: a station-keeping law (:mod:`safemm.autolaw`) or a brake
(:mod:`safemm.autobrake`)."""

_USER_MODULES: dict = {}
"""Modules loaded from files, by (resolved path, modification time): a scenario's system,
truth and safety controller from one file share one module (and one traced system)."""
_USER_SYSTEMS: dict = {}
"""User systems built so far, by (spec, parameters): ``system_obj()`` returns the same
object on every call (declared systems compare by identity)."""


def is_user_spec(value: Any) -> bool:
    """Whether ``value`` names a user object (``"file.py:attr"`` or ``"module:attr"``)
    rather than a built-in name (built-in names never hold a colon)."""
    return isinstance(value, str) and ":" in value


def _is_file_spec(where: str) -> bool:
    return where.endswith(".py") or "/" in where or "\\" in where


def resolve_spec(spec: str, base: Path | None) -> str:
    """``spec`` with a relative file path taken from ``base`` (the scenario file's folder)
    instead of the working directory; module specs are returned unchanged."""
    where, _, attr = spec.rpartition(":")
    if base is None or not _is_file_spec(where) or Path(where).expanduser().is_absolute():
        return spec
    return f"{(base / where).resolve()}:{attr}"


def load_user_object(spec: Any, key: str) -> Any:
    """The attribute named by ``spec`` (``"path/to/file.py:attr"`` or
    ``"module:attr"``; a relative file path from the working directory).

    Parameters
    ----------
    spec : str
        The value of the scenario key.
    key : str
        The key path, for messages (``"system"``, ``"truth"``, ``"safety.controller"``).

    Raises
    ------
    ScenarioError
        For a malformed spec, a missing file or module, a module that fails to import, or
        a missing attribute; the message names the key and the spec.
    """
    if not is_user_spec(spec):
        raise ScenarioTypeError(
            f"{key} = {spec!r} must name 'path/to/file.py:attribute' or 'module:attribute'"
        )
    where, _, attr = spec.rpartition(":")
    if not where or not attr.isidentifier():
        raise ScenarioError(
            f"{key} = {spec!r} must name 'path/to/file.py:attribute' or 'module:attribute'"
        )
    if _is_file_spec(where):
        path = Path(where).expanduser().resolve()
        if not path.is_file():
            raise ScenarioError(f"{key} = {spec!r}: no file {str(path)!r}")
        cache = (str(path), path.stat().st_mtime_ns)
        module = _USER_MODULES.get(cache)
        if module is None:
            stem = re.sub(r"\W", "_", path.stem)
            name = f"safemm_user_{stem}_{abs(hash(cache)):x}"
            loader = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(loader)
            sys.modules[name] = module  # dataclasses and pickling look modules up there
            try:
                loader.loader.exec_module(module)
            except Exception as exc:
                del sys.modules[name]
                raise ScenarioError(
                    f"{key} = {spec!r}: {_user_line(exc, path)} failed to import: "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
            _USER_MODULES[cache] = module
    else:
        try:
            module = importlib.import_module(where)
        except ImportError as exc:
            raise ScenarioError(f"{key} = {spec!r}: cannot import {where!r} ({exc})") from exc
    if not hasattr(module, attr):
        public = sorted(k for k in vars(module) if not k.startswith("_"))
        hint = difflib.get_close_matches(attr, public, n=1)
        tip = f"did you mean {hint[0]!r}?" if hint else f"it has {public}"
        raise ScenarioError(f"{key} = {spec!r}: {where!r} has no attribute {attr!r}; {tip}")
    return getattr(module, attr)


def _user_line(exc: BaseException, path: Path) -> str:
    """``"file.py, line N"``: where in the user's file ``exc`` was raised (the deepest
    frame in that file; a syntax error's own line), or the file's name alone."""
    import traceback

    if isinstance(exc, SyntaxError) and exc.lineno is not None:
        return f"{path.name}, line {exc.lineno}"
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if Path(f.filename).resolve() == path]
    return f"{path.name}, line {frames[-1].lineno}" if frames else path.name


def _user_system(spec: str, params: dict) -> System:
    """The user system named by ``spec``: a system object, or a callable returning one,
    called with ``params`` as keywords."""
    cache = (spec, tuple(sorted(params.items())))
    if cache in _USER_SYSTEMS:
        return _USER_SYSTEMS[cache]
    obj = load_user_object(spec, "system")
    if not isinstance(obj, System):
        if not callable(obj):
            raise ScenarioTypeError(
                f"system = {spec!r} is a {type(obj).__name__}, not a system (declare one with "
                "safemm.declare.declare) or a function returning one"
            )
        try:
            obj = obj(**params)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(
                f"system = {spec!r} called with system_params {params!r} failed: {exc}"
            ) from exc
        if not isinstance(obj, System):
            raise ScenarioTypeError(
                f"system = {spec!r} returned a {type(obj).__name__}, not a system (declare "
                "one with safemm.declare.declare)"
            )
    elif params:
        raise ScenarioError(
            f"system_params = {params!r}: system = {spec!r} is a system object, which takes "
            "no parameters (name a function returning the system to pass some)"
        )
    _USER_SYSTEMS[cache] = obj
    return obj


def system_planes(system: System) -> tuple[tuple[int, int], tuple[tuple[int, int], ...]]:
    """The plane plots draw and the further state pairs, ``(plane, extra_planes)``.

    The car: (X, Y), then (psi, v); the quadrotor: (y, z), then (vy, vz), (theta,
    omega). Any other system: its ``planes`` attribute (pairs of state indices or names,
    the first drawn as the scene) when it has one, else the first two states and the rest
    paired in order.

    Raises
    ------
    ScenarioError
        For ``planes`` that are not pairs of distinct states of the system.
    """
    if system.name in _PLANES and isinstance(system, tuple(SYSTEMS.values())):
        plane = _PLANES[system.name]
        return plane, ((2, 3),) if system.name == "car" else ((1, 3), (4, 5))
    names, n = tuple(system.state_names), system.n
    given = getattr(system, "planes", None)
    if given is None or len(given) == 0:
        if n < 2:
            raise ScenarioError(f"{system.name}: plots need at least two states, it has {n}")
        rest = list(range(2, n))
        pairs = [tuple(rest[k : k + 2]) for k in range(0, len(rest) - 1, 2)]
        if len(rest) % 2:
            pairs.append((rest[-2], rest[-1]) if len(rest) > 1 else (0, rest[-1]))
        return (0, 1), tuple(pairs)
    out = []
    for pair in given:
        if isinstance(pair, str) or len(pair) != 2:
            raise ScenarioError(f"{system.name}: planes = {given!r}: {pair!r} is not a pair of states")
        idx = []
        for s in pair:
            if isinstance(s, str) and s in names:
                idx.append(names.index(s))
            elif isinstance(s, (int, np.integer)) and not isinstance(s, bool) and 0 <= s < n:
                idx.append(int(s))
            else:
                raise ScenarioError(
                    f"{system.name}: planes = {given!r}: {s!r} is not a state (states: {list(names)})"
                )
        if idx[0] == idx[1]:
            raise ScenarioError(f"{system.name}: planes = {given!r}: {pair!r} repeats a state")
        out.append((idx[0], idx[1]))
    return out[0], tuple(out[1:])


# ---------------------------------------------------------------------------------------
# Scalar parsing
# ---------------------------------------------------------------------------------------

_NUM = r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_EXPR = re.compile(
    rf"^\s*(?P<sign>[+-])?\s*(?:(?P<inf>inf)|(?P<num>{_NUM})?\s*(?P<star>\*)?\s*(?P<pi>pi)?)"
    rf"\s*(?:/\s*(?P<den>{_NUM}))?\s*$"
)


def parse_number(value: Any, path: str = "value") -> float:
    """A float from a number or from a tiny multiple-of-pi expression (no ``eval``).

    Accepted strings: an optional sign, then ``inf``, a number, ``pi``, ``<number>pi`` or
    ``<number>*pi``, optionally followed by ``/<number>``: ``"2pi"``, ``"-pi/3"``,
    ``"0.5*pi"``, ``"3pi/2"``, ``"-inf"``.

    >>> parse_number("-pi/3") == -math.pi / 3
    True

    Raises
    ------
    ScenarioTypeError
        If ``value`` is neither a number nor a string (booleans are rejected).
    ScenarioError
        If the string is not such an expression, divides by zero, or the value is NaN.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, str, np.integer, np.floating)):
        raise ScenarioTypeError(f"{path} must be a number, got {type(value).__name__} {value!r}")
    if isinstance(value, str):
        m = _EXPR.match(value.lower())
        if m is None or not (m["inf"] or m["num"] or m["pi"]) or (m["star"] and not m["pi"]):
            raise ScenarioError(
                f"{path} = {value!r} is not a number or an expression such as '2pi', "
                "'-pi/3', '0.5*pi', 'inf'"
            )
        if m["inf"]:
            if m["den"]:
                raise ScenarioError(f"{path} = {value!r}: 'inf' cannot be divided")
            out = math.inf
        else:
            out = float(m["num"]) if m["num"] else 1.0
            if m["pi"]:
                out *= math.pi
            if m["den"]:
                den = float(m["den"])
                if den == 0.0:
                    raise ScenarioError(f"{path} = {value!r} divides by zero")
                out /= den
        out = -out if m["sign"] == "-" else out
    else:
        out = float(value)
    if math.isnan(out):
        raise ScenarioError(f"{path} is NaN")
    return out


def _finite(value: Any, path: str) -> float:
    out = parse_number(value, path)
    if not math.isfinite(out):
        raise ScenarioError(f"{path} must be finite, got {out!r}")
    return out


def _positive(value: Any, path: str) -> float:
    out = _finite(value, path)
    if out <= 0.0:
        raise ScenarioError(f"{path} must be positive, got {out!r}")
    return out


INT_MAX = 2**63 - 1
"""Largest integer a scenario key takes (int64: counts and seeds reach numpy and numba)."""


def _int(value: Any, path: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ScenarioTypeError(f"{path} must be an integer, got {type(value).__name__} {value!r}")
    out = int(value)
    if minimum is not None and out < minimum:
        kind = "positive" if minimum == 1 else f">= {minimum}"
        raise ScenarioError(f"{path} must be {kind}, got {out}")
    if abs(out) > INT_MAX:
        raise ScenarioError(f"{path} = {out} is out of range: at most 2**63 - 1 = {INT_MAX} (int64)")
    return out


def _str(value: Any, path: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise ScenarioTypeError(f"{path} must be a string, got {type(value).__name__} {value!r}")
    if choices is not None and value not in choices:
        hint = difflib.get_close_matches(value, choices, n=1)
        tip = f"; did you mean {hint[0]!r}?" if hint else ""
        raise ScenarioError(f"unknown {path} {value!r}; known: {list(choices)}{tip}")
    return value


def _seq(value: Any, path: str) -> list:
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
        raise ScenarioTypeError(f"{path} must be a list, got {type(value).__name__} {value!r}")
    return list(value)


def _vector(value: Any, path: str, *, finite: bool = True) -> tuple[float, ...]:
    conv = _finite if finite else parse_number
    return tuple(conv(v, f"{path}[{i}]") for i, v in enumerate(_seq(value, path)))


def _indices(value: Any, path: str) -> tuple[int, ...]:
    out = tuple(_int(v, f"{path}[{i}]", 0) for i, v in enumerate(_seq(value, path)))
    if not out:
        raise ScenarioError(f"{path} must not be empty")
    if len(set(out)) != len(out):
        raise ScenarioError(f"{path} repeats an index: {list(out)}")
    return out


def _check_indices(dims: tuple[int, ...] | None, n: int, path: str) -> None:
    if dims is None:
        return
    bad = [i for i in dims if i >= n]
    if bad:
        raise ScenarioError(
            f"{path} = {list(dims)} has index(es) {bad} outside the state (n = {n})"
        )


# ---------------------------------------------------------------------------------------
# Configuration dataclasses
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class GPConfig:
    """Gaussian-process learner of the unknown function (paper section IV-B).

    Kernel ``k(a, b) = sigma_f exp(-|a - b|^2 / (2 l^2))``, noise ``sigma_n^2`` on the
    diagonal (the reference code's convention, ``case_studies.md``).
    """

    sigma_f: float
    """Signal *variance* ``s2`` of the RBF kernel (unit of ``w`` squared)."""
    length_scale: float
    """Length scale ``l`` (unit of the GP inputs: m for both case studies)."""
    sigma_n: float
    """Observation-noise standard deviation (unit of ``w``)."""
    beta: float = 3.0
    """Band half-width in posterior standard deviations (1): the box bound encloses
    ``mean +- beta sd``; 3 is a pointwise 99.7 % interval, not a uniform band."""
    bound: str = "certified"
    """Box bound of the band: ``"certified"`` (sound tables) or ``"reference"`` (the
    paper's grid sampling, not sound)."""
    domain_lo: tuple[float, ...]
    """Lower corner of the tabulated domain of the GP inputs, shape (q,) (unit of the
    inputs); ``q = len(system.gp_inputs)``."""
    domain_hi: tuple[float, ...]
    """Upper corner of the tabulated domain, shape (q,), ``domain_lo < domain_hi``."""
    cells: tuple[int, ...] | None = None
    """Grid cells per axis of the certified tables, shape (q,) (1); None: the learner's
    default."""
    novelty: float | None = 1.0
    """The data rule's skip threshold in units of ``sigma_n`` (1, :class:`~safemm.gp.
    GPLearner`): an observation is skipped where the posterior sd is at most this and the
    observation lies in the band. The band floor near data is about ``beta novelty
    sigma_n``; None (``"none"`` in TOML): keep every observation up to the learner's
    ``max_obs``."""

    def __post_init__(self) -> None:
        if self.novelty is not None:
            object.__setattr__(self, "novelty", _positive(self.novelty, "gp.novelty"))
        for name in ("sigma_f", "length_scale", "sigma_n", "beta"):
            object.__setattr__(self, name, _positive(getattr(self, name), f"gp.{name}"))
        object.__setattr__(self, "bound", _str(self.bound, "gp.bound", GP_BOUNDS))
        lo = _vector(self.domain_lo, "gp.domain_lo")
        hi = _vector(self.domain_hi, "gp.domain_hi")
        if len(lo) != len(hi):
            raise ScenarioError(
                f"gp.domain_lo has {len(lo)} components and gp.domain_hi {len(hi)}"
            )
        if not lo:
            raise ScenarioError("gp.domain_lo must not be empty")
        bad = [f"[{i}]: {a!r} >= {b!r}" for i, (a, b) in enumerate(zip(lo, hi)) if a >= b]
        if bad:
            raise ScenarioError(
                f"gp.domain_lo must be below gp.domain_hi; not so in {', '.join(bad)}"
            )
        object.__setattr__(self, "domain_lo", lo)
        object.__setattr__(self, "domain_hi", hi)
        if self.cells is not None:
            raw = _seq(self.cells, "gp.cells")
            cells = tuple(_int(c, f"gp.cells[{i}]", 1) for i, c in enumerate(raw))
            if len(cells) != len(lo):
                raise ScenarioError(
                    f"gp.cells = {list(cells)} has {len(cells)} entries, the domain {len(lo)}"
                )
            object.__setattr__(self, "cells", cells)

    @property
    def q(self) -> int:
        """Number of GP inputs."""
        return len(self.domain_lo)

    @property
    def domain(self) -> Box:
        """The tabulated domain as a box of GP inputs."""
        return Box(self.domain_lo, self.domain_hi)


@dataclass(frozen=True, kw_only=True)
class CostConfig:
    """The MPC cost: goal term of eq. (21) and explore term of eq. (22)."""

    goal_dims: tuple[int, ...] | None = None
    """State indices of the distance between box centre and goal centre in eq. (21);
    None: all."""
    explore: str
    """Explore cost: ``"info"`` (eq. (22), the car) or ``"altitude"`` (``-sum_d C_d,z``,
    the quadrotor)."""
    explore_dims: tuple[int, ...] | None = None
    """State indices of the distance ``|C_d - C_goal|`` in eq. (22) (car: (0, 1));
    None: those of ``goal_dims``. Only for ``explore = "info"``."""
    alpha: float = 5.0
    """``alpha`` of eq. (22) (inverse unit of the GP standard deviation)."""
    altitude_index: int = 2
    """State index climbed by the ``"altitude"`` explore cost (quadrotor: 2, z)."""
    distance: str = "euclidean"
    """The distance ``|C_d - C_goal|`` of eq. (22): ``"euclidean"`` (the paper's) or
    ``"geodesic"``, the length of the shortest path to the goal around the unsafe boxes
    on the plane of ``explore_dims`` (one or two indices;
    :class:`safemm.distance.GeodesicDistance`), which has no local minimum in front of a
    wall. Only for ``explore = "info"``."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "explore", _str(self.explore, "cost.explore", EXPLORE_COSTS))
        object.__setattr__(self, "distance", _str(self.distance, "cost.distance", DISTANCES))
        if self.distance != "euclidean" and self.explore != "info":
            raise ScenarioError(
                f"cost.distance = {self.distance!r} is only used by explore = 'info', not "
                f"{self.explore!r}; remove it"
            )
        for name in ("goal_dims", "explore_dims"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _indices(value, f"cost.{name}"))
        object.__setattr__(self, "alpha", _positive(self.alpha, "cost.alpha"))
        index = _int(self.altitude_index, "cost.altitude_index", 0)
        object.__setattr__(self, "altitude_index", index)
        if self.explore != "info" and self.explore_dims is not None:
            raise ScenarioError(
                f"cost.explore_dims = {list(self.explore_dims)} is only used by "
                f"explore = 'info', not {self.explore!r}; remove it"
            )


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Settings of the sampling-based (cross-entropy) MPC planner."""

    candidates: int = 256
    """Input sequences sampled per iteration (1)."""
    iterations: int = 4
    """Cross-entropy iterations per plan (1)."""
    elite: int = 24
    """Best candidates refitting the sampling distribution (1), at most ``candidates``."""
    polish_candidates: int = 512
    """Sequences per iteration of the polishing round run when a search ends close to
    feasible (1)."""
    polish_iterations: int = 3
    """Iterations of the polishing round (1)."""
    integrator: str = "certified"
    """Integrator of the embedding system: ``"certified"`` (sound) or ``"rk4"``."""
    residual: tuple[float, ...] | None = None
    """Known bound on the unmodelled error ``|f_plant - f_model|`` per state, shape (n,)
    (state unit per second); None: 0."""

    def __post_init__(self) -> None:
        for name in ("candidates", "iterations", "elite", "polish_candidates", "polish_iterations"):
            object.__setattr__(self, name, _int(getattr(self, name), f"planner.{name}", 1))
        if self.elite > self.candidates:
            raise ScenarioError(
                f"planner.elite = {self.elite} exceeds planner.candidates = {self.candidates}"
            )
        object.__setattr__(
            self, "integrator", _str(self.integrator, "planner.integrator", INTEGRATORS)
        )
        if self.residual is not None:
            res = _vector(self.residual, "planner.residual")
            neg = [i for i, r in enumerate(res) if r < 0]
            if neg:
                raise ScenarioError(
                    f"planner.residual must be non-negative; component(s) {neg} are: {list(res)}"
                )
            object.__setattr__(self, "residual", res)


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """The safety controller ``pi_safe`` and how its return sets are certified
    (:mod:`safemm.safety`, :mod:`safemm.certify`)."""

    certify: bool = True
    """Explore plans must end in a box from which ``pi_safe`` is certified to avoid every
    unsafe box for all time (:func:`~safemm.certify.certify_return`). False: the paper's
    terminal constraint only (the final box inside the safe or terminal box), with no
    proof of Assumption 1."""
    target: tuple[float, ...] | None = None
    """Quadrotor: hover point ``(y, z)`` of the station keeping (m), inside the safe box.
    None: the point of the safe box (shrunk by ``margin``) farthest from every unsafe box,
    the nearest to the start among equally far ones. ``controller = "auto"``: the station
    point, all ``n`` states or one value per position-like state (unit without ``/s``);
    None: the safe box's centre on those, 0 on the velocity-like states. A user factory
    reads it as it documents."""
    margin: float = 0.5
    """Quadrotor: distance of the default hover point from the safe box's faces (m),
    at most half the box's width."""
    tau: float = 0.05
    """Sub-step of the certified closed-loop return tube (s)."""
    t_max: float = 10.0
    """Longest return a certificate may take (s)."""
    top: int = 4
    """Feasible candidates certified per search iteration, best cost first (1)."""
    library: bool = True
    """Keep the boxes certified so far and accept a plan whose final box lies inside one
    without certifying it again (reset after an out-of-band observation)."""
    returns: str = "auto"
    """How return sets are certified: ``"stations"``, the quadrotor's hover sets at any
    station point (:mod:`safemm.hover`: an explore plan ends inside the certified invariant
    set of the hover law at its end), ``"tube"``, a certified return tube into the
    invariant box of the one safety controller (:mod:`safemm.certify`), or ``"auto"``:
    stations for the quadrotor's built-in controller, tubes otherwise."""
    climb: bool = True
    """With moving stations (``returns``): the station moves at speed, the hover law
    tracking a reference that accelerates, brakes and holds, each leg certified
    (:mod:`safemm.climb`); false: station steps only (a hover at every step)."""
    controller: str | None = None
    """The safety controller, ``"path/to/file.py:attr"`` (relative to the scenario file)
    or ``"module:attr"``: a controller object (it has a ``hold`` attribute) or a factory
    ``f(system, scenario, gp) -> controller`` (:func:`safemm.safety.user_safety`);
    ``"auto"``: a saturated LQR station keeping generated from the declared model
    (:mod:`safemm.autolaw`, at ``target``); ``"auto-brake"``: a brake generated from it
    that stops wherever the system is, for systems that can be held at rest whatever the
    unknown (:mod:`safemm.autobrake`). None: the system's built-in controller."""

    def __post_init__(self) -> None:
        if not all(isinstance(v, bool) for v in (self.certify, self.library, self.climb)):
            raise ScenarioTypeError(
                "safety.certify, safety.library and safety.climb must be true or false")
        if self.target is not None:
            t = _vector(self.target, "safety.target")
            if not len(t):
                raise ScenarioError("safety.target must hold at least one number, got []")
            object.__setattr__(self, "target", t)
        for name in ("margin", "tau", "t_max"):
            object.__setattr__(self, name, _positive(getattr(self, name), f"safety.{name}"))
        if self.tau > self.t_max:
            raise ScenarioError(f"safety.tau = {self.tau} exceeds safety.t_max = {self.t_max}")
        if self.t_max / self.tau > 10_000:
            raise ScenarioError(
                f"safety.t_max / safety.tau = {self.t_max / self.tau:.0f} sub-steps is too many "
                "(at most 10000)"
            )
        object.__setattr__(self, "top", _int(self.top, "safety.top", 1))
        _str(self.returns, "safety.returns", ("auto", "stations", "tube"))
        if (self.controller is not None and self.controller not in AUTO_CONTROLLERS
                and not is_user_spec(_str(self.controller, "safety.controller"))):
            raise ScenarioError(
                f"safety.controller = {self.controller!r} must be one of {list(AUTO_CONTROLLERS)} "
                "or name 'path/to/file.py:attribute' or 'module:attribute'"
            )


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One closed-loop task: system, plant, sets, learner, cost and planner.

    Construction validates everything (:func:`validate`); change a scenario with
    ``dataclasses.replace``, which validates again. Boxes are in the full state dimension
    ``n``; an unsafe box's free components are ``[-inf, inf]``.
    """

    name: str
    """Identifier (the built-ins' file stems)."""
    system: str
    """``"car"`` (kinematic bicycle, section V-A) or ``"quadrotor"`` (section V-B)."""
    system_params: dict = field(default_factory=dict)
    """Overrides of :class:`~safemm.systems.CarParams` / :class:`~safemm.systems.QuadParams`
    (units of those fields), e.g. ``{"a_max": 6.0}``."""
    plant: str
    """``"ode"`` (the paper's equations) or ``"mujoco"``."""
    h: float
    """Control step: each action is held for ``h`` (s)."""
    horizon: int
    """MPC horizon ``D``: actions per plan (1)."""
    substeps: int
    """Sub-intervals of the embedding per step; every sub-interval end is checked
    against the unsafe boxes (1)."""
    x0: tuple[float, ...]
    """Start state, shape (n,) (state units)."""
    input_box: Box
    """Input box ``U``, dimension m (input units); inside the system's own box."""
    safe: Box
    """Safe box ``X_s``, the backup policy's terminal set, dimension n (state units)."""
    goal: Box
    """Goal box, dimension n (state units); the episode ends when the state is in it."""
    terminal: Box | None = None
    """Terminal box of the explore problem, a subset of the safe box from which the
    safety controller is known to keep the system safe (state units). None: the safe
    box itself, as in the paper."""
    unsafe: tuple[Box, ...] = ()
    """Unsafe boxes ``X_u``, each of dimension n (state units), free components infinite."""
    gp: GPConfig
    """GP learner settings."""
    initial_observations: tuple[tuple[float, ...], ...]
    """GP inputs (q-vectors, unit of the inputs) measured before step 0."""
    truth: str
    """Ground truth of ``g``: ``"reference_ice"``, ``"reference_wind"``, ``"random_wind"``
    or ``"scene"`` (the MJCF scene embodies it)."""
    truth_seed: int | None = None
    """Seed of the ``"random_wind"`` family (1); only for that truth."""
    truth_data: dict | None = None
    """The ground truth as data (``truth = "data"``): a grid, anchor points or a GP-prior
    draw (:mod:`safemm.plants.truthdata`); on the MuJoCo car it is painted into the
    road's friction patches."""
    scene: str | None = None
    """MJCF scene file of a MuJoCo plant, relative to ``models/`` or absolute; None: the
    plant's default."""
    physics_dt: float | None = None
    """MuJoCo physics step (s); ``h`` must be a whole multiple. None: the plant's
    default. Only for MuJoCo plants."""
    cost: CostConfig
    """MPC cost."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """Planner settings."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    """Safety controller and return-set certification."""
    max_steps: int
    """Episode length limit in control steps (1)."""
    seed: int = 0
    """Seed of the planner's random numbers (1)."""
    description: str = ""
    """Free text: what the scenario is and where its numbers come from."""
    units: str = ""
    """Which units hold (e.g. the time-rescaled car of ``case_studies.md``)."""

    def __post_init__(self) -> None:
        s = object.__setattr__
        for name in ("name", "description", "units"):
            s(self, name, _str(getattr(self, name), name))
        if not self.name:
            raise ScenarioError("name must not be empty")
        s(self, "system", _system_name(self.system))
        s(self, "plant", _str(self.plant, "plant", PLANTS))
        s(self, "truth", _str(self.truth, "truth", None if is_user_spec(self.truth) else TRUTHS))
        if not isinstance(self.system_params, dict):
            raise ScenarioTypeError(
                f"system_params must be a table, got {type(self.system_params).__name__}"
            )
        s(self, "system_params", _system_params(self.system, self.system_params))
        s(self, "h", _positive(self.h, "h"))
        for name in ("horizon", "substeps", "max_steps"):
            s(self, name, _int(getattr(self, name), name, 1))
        s(self, "seed", _int(self.seed, "seed", 0))
        if self.truth_seed is not None:
            s(self, "truth_seed", _int(self.truth_seed, "truth_seed", 0))
        if self.scene is not None:
            s(self, "scene", _str(self.scene, "scene"))
            if not self.scene.strip():
                raise ScenarioError("scene must not be empty")
        if self.physics_dt is not None:
            s(self, "physics_dt", _positive(self.physics_dt, "physics_dt"))
        s(self, "x0", _vector(self.x0, "x0"))
        for name in ("input_box", "safe", "goal"):
            value = getattr(self, name)
            if not isinstance(value, Box):
                raise ScenarioTypeError(f"{name} must be a Box, got {type(value).__name__}")
        if self.terminal is not None and not isinstance(self.terminal, Box):
            raise ScenarioTypeError(
                f"terminal must be a Box, got {type(self.terminal).__name__}"
            )
        unsafe = tuple(_seq(self.unsafe, "unsafe"))
        for i, b in enumerate(unsafe):
            if not isinstance(b, Box):
                raise ScenarioTypeError(f"unsafe[{i}] must be a Box, got {type(b).__name__}")
        s(self, "unsafe", unsafe)
        s(
            self,
            "initial_observations",
            tuple(
                _vector(z, f"initial_observations[{i}]")
                for i, z in enumerate(_seq(self.initial_observations, "initial_observations"))
            ),
        )
        for name, cls in (("gp", GPConfig), ("cost", CostConfig), ("planner", PlannerConfig),
                          ("safety", SafetyConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ScenarioTypeError(
                    f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}"
                )
        validate(self)

    # -- derived helpers ----------------------------------------------------------------
    def system_obj(self) -> System:
        """The system: ``make_system(system, **system_params)`` for a built-in, else the
        user's (:func:`load_user_object`; the same object on every call)."""
        return _make_system(self.system, self.system_params)

    @property
    def plane(self) -> tuple[int, int]:
        """State indices of the plane plots draw (:func:`system_planes`): (X, Y) for the
        car, (y, z) for the quadrotor, a user system's first ``planes`` pair."""
        return system_planes(self.system_obj())[0]

    @property
    def extra_planes(self) -> tuple[tuple[int, int], ...]:
        """The further state pairs plotted (car: (psi, v); quadrotor: (vy, vz), (theta,
        omega); a user system's other ``planes``)."""
        return system_planes(self.system_obj())[1]


def _system_name(value: Any) -> str:
    """A built-in system name or a user spec (``"file.py:attr"``, ``"module:attr"``)."""
    if is_user_spec(value):
        return _str(value, "system")
    hint = "; a user system is named 'path/to/file.py:attribute' or 'module:attribute'"
    try:
        return _str(value, "system", tuple(SYSTEMS))
    except ScenarioTypeError:
        raise
    except ScenarioError as exc:
        raise ScenarioError(f"{exc}{hint}") from None


def _make_system(system: str, params: dict) -> System:
    if is_user_spec(system):
        return _user_system(system, params)
    return make_system(system, **params)


def _system_params(system: str, params: dict) -> dict:
    if is_user_spec(system):
        return {k: _finite(v, f"system_params.{k}") for k, v in params.items()}
    known = [f.name for f in dataclasses.fields(_PARAMS[system])]
    out = {}
    for key, value in params.items():
        if key not in known:
            where = f"system_params (fields of {_PARAMS[system].__name__})"
            raise ScenarioError(_unknown_key_message(f"system_params.{key}", key, known, where))
        out[key] = _finite(value, f"system_params.{key}")
    return out


# ---------------------------------------------------------------------------------------
# Validation across fields
# ---------------------------------------------------------------------------------------


def _box_check(box: Box, dim: int, what: str, names: tuple[str, ...]) -> None:
    if box.dim != dim:
        raise ScenarioError(
            f"{what} has {box.dim} components, the system needs {dim} ({', '.join(names)})"
        )


def _entered_check(box: Box | None, what: str, names: tuple[str, ...]) -> None:
    """Refuse a box that no reachable box can lie inside: one with a zero-width component
    (``lo = hi``; an unbounded component, ``[-inf, inf]``, is free, not thin). A reachable
    box of a step has positive width wherever the GP band or the dynamics spread it, so
    such a goal is never certified reached and such a safe box never certified returned to."""
    if box is None:
        return
    thin = [i for i in range(box.dim) if box.lo[i] == box.hi[i]]
    if thin:
        where = "; ".join(f"{what}.lo{_name(names, i)} = {what}.hi = {float(box.lo[i])!r}" for i in thin)
        raise ScenarioError(f"{what} has zero width ({where}): no reachable box can lie inside it; "
                            "give it a positive width (or [-inf, inf] for a free component)")


def _name(names: tuple[str, ...], i: int) -> str:
    return f"[{i}] ({names[i]})" if i < len(names) else f"[{i}]"


def _inside(a: float, b: float) -> float:
    """A point strictly inside ``(a, b)``, ``a < b``, either end possibly infinite (a free
    component of the goal)."""
    if math.isfinite(a) and math.isfinite(b):
        return 0.5 * (a + b)
    if math.isfinite(a):
        return a + 1.0
    return b - 1.0 if math.isfinite(b) else 0.0


def _uncovered_point(goal: Box, boxes: list[Box]) -> np.ndarray | None:
    """A point of ``goal`` outside the union of the closed ``boxes``, or None.

    The breakpoints of the boxes inside the goal cut it into cells; each cell lies in a
    box or is disjoint from the interiors of all, so testing the cell centres decides.
    """
    cuts = []
    for i in range(goal.dim):
        pts = {goal.lo[i], goal.hi[i]}
        for b in boxes:
            pts |= {v for v in (b.lo[i], b.hi[i]) if goal.lo[i] < v < goal.hi[i]}
        pts = sorted(pts)
        cuts.append([_inside(a, b) for a, b in zip(pts[:-1], pts[1:])] or [pts[0]])
    for c in product(*cuts):
        if not any(b.contains(np.array(c)) for b in boxes):
            return np.array(c)
    return None


def _check_user_truth(s: Scenario, system: System) -> None:
    """A user truth: a callable ``z (k, q) -> w (k, p)``, finite on the GP domain."""
    if system.name == "car" and s.plant == "mujoco":
        raise ScenarioError(
            f"truth = {s.truth!r}: the MuJoCo car's ground truth is its scene's friction "
            "patches; use truth = 'scene' or 'data'"
        )
    fn = load_user_object(s.truth, "truth")
    if not callable(fn):
        raise ScenarioTypeError(
            f"truth = {s.truth!r} is a {type(fn).__name__}, not a function z -> w"
        )
    q, p = len(system.gp_inputs), system.p
    dom = s.gp.domain
    z = np.stack([dom.center, dom.lo, dom.hi])
    try:
        w = np.asarray(fn(z), dtype=float)
    except Exception as exc:
        raise ScenarioError(
            f"truth = {s.truth!r} failed on GP inputs of shape (3, {q}): "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    if w.shape != (3, p):
        fix = " (return w[:, None] or np.reshape(w, (-1, 1)))" if w.shape == (3,) else ""
        raise ScenarioError(
            f"truth = {s.truth!r} returned shape {w.shape} for GP inputs of shape (3, {q}); "
            f"expected (3, {p}): it must return shape (k, {p}) "
            f"({', '.join(system.disturbance_names)}){fix}"
        )
    if not np.all(np.isfinite(w)):
        raise ScenarioError(
            f"truth = {s.truth!r} is not finite on the GP domain's centre and corners: "
            f"{w.reshape(3, p).tolist()}"
        )


def validate(s: Scenario) -> None:
    """Check a scenario's fields against each other and against its system.

    Checked: the system parameters build a system; box dimensions (``input_box`` m,
    ``safe``, ``goal``, ``unsafe`` n); ``input_box`` inside the system's own box; ``x0``
    in the safe box and in no unsafe box; the safe box's interior apart from every unsafe
    box; the goal neither inside one unsafe box nor covered by their union; the GP domain,
    cells and initial observations of dimension ``q = len(system.gp_inputs)``; cost and
    residual dimensions; plant / truth / system compatible; ``scene`` and ``physics_dt``
    only for MuJoCo, ``h`` a whole multiple of ``physics_dt`` (relative tolerance 1e-9);
    ``truth_seed`` exactly for ``"random_wind"``. Warns (``UserWarning``) when the start or
    the goal's GP inputs leave the GP's tabulated domain.

    Raises
    ------
    ScenarioError
        Naming the first failed check, its key path and the values.
    """
    try:
        system = s.system_obj()
    except ScenarioError:
        raise
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"system_params = {s.system_params!r} are invalid: {exc}") from exc
    n, m, names = system.n, system.m, system.state_names
    sizes = {"input_box": (m, system.input_names), "safe": (n, names), "goal": (n, names)}
    for key, (dim, nm) in sizes.items():
        _box_check(getattr(s, key), dim, key, nm)
    for i, b in enumerate(s.unsafe):
        _box_check(b, n, f"unsafe[{i}]", names)
    for key in ("safe", "goal", "terminal"):
        _entered_check(getattr(s, key), key, names)
    if len(s.x0) != n:
        raise ScenarioError(
            f"x0 has {len(s.x0)} components, the system needs {n} ({', '.join(names)})"
        )

    # U inside the system's own input box
    lo, hi = s.input_box.lo.tolist(), s.input_box.hi.tolist()
    own_lo, own_hi = system.input_box.lo.tolist(), system.input_box.hi.tolist()
    out = [
        f"{system.input_names[i]}: [{lo[i]!r}, {hi[i]!r}] not in [{own_lo[i]!r}, {own_hi[i]!r}]"
        for i in range(m)
        if lo[i] < own_lo[i] or hi[i] > own_hi[i]
    ]
    if out:
        tip = ""
        if all(
            max(own_lo[i] - lo[i], hi[i] - own_hi[i]) <= 1e-4 * abs(own_hi[i] - own_lo[i])
            for i in range(m)
        ):
            tip = "; write exact angles as strings such as 'pi/3'"
        raise ScenarioError(
            f"input_box leaves the system's input box (set by system_params "
            f"{s.system_params!r}) in {'; '.join(out)}{tip}"
        )

    # start state
    x0 = np.array(s.x0)
    safe_lo, safe_hi = s.safe.lo.tolist(), s.safe.hi.tolist()
    out = [
        f"x0{_name(names, i)} = {s.x0[i]!r} not in [{safe_lo[i]!r}, {safe_hi[i]!r}]"
        for i in range(n)
        if not safe_lo[i] <= s.x0[i] <= safe_hi[i]
    ]
    if out:
        raise ScenarioError(f"x0 lies outside the safe box: {'; '.join(out)}")
    for i, b in enumerate(s.unsafe):
        if b.contains(x0):
            raise ScenarioError(f"x0 = {list(s.x0)} lies in unsafe[{i}] = {b!r}")
        if np.all(s.safe.lo < b.hi) and np.all(b.lo < s.safe.hi):
            raise ScenarioError(f"the safe box {s.safe!r} overlaps unsafe[{i}] = {b!r}")

    # explore terminal box
    if s.terminal is not None:
        _box_check(s.terminal, n, "terminal", names)
        if not s.safe.contains(s.terminal):
            raise ScenarioError(f"the terminal box {s.terminal!r} is not inside the safe box {s.safe!r}")

    # goal
    for i, b in enumerate(s.unsafe):
        if b.contains(s.goal):
            raise ScenarioError(f"the goal box {s.goal!r} lies inside unsafe[{i}] = {b!r}")
    meeting = [b for b in s.unsafe if b.intersects(s.goal)]
    if meeting and _uncovered_point(s.goal, meeting) is None:
        raise ScenarioError(
            f"the goal box {s.goal!r} has no point outside the union of the unsafe boxes"
        )

    # GP
    q = len(system.gp_inputs)
    gp_names = tuple(names[j] for j in system.gp_inputs)
    if s.gp.q != q:
        raise ScenarioError(
            f"gp.domain_lo / gp.domain_hi have {s.gp.q} components; the {s.system}'s GP "
            f"inputs are {q} ({', '.join(gp_names)})"
        )
    for i, z in enumerate(s.initial_observations):
        if len(z) != q:
            raise ScenarioError(
                f"initial_observations[{i}] = {list(z)} has {len(z)} components; the GP "
                f"inputs are {q} ({', '.join(gp_names)})"
            )
    dom = s.gp.domain
    if not dom.contains(x0[list(system.gp_inputs)]):
        warnings.warn(
            f"scenario {s.name!r}: x0's GP inputs {x0[list(system.gp_inputs)].tolist()} "
            f"lie outside the GP domain {dom!r}",
            stacklevel=3,
        )
    if not dom.contains(s.goal.project(system.gp_inputs)):
        warnings.warn(
            f"scenario {s.name!r}: the goal box's GP inputs leave the GP domain {dom!r}",
            stacklevel=3,
        )

    # cost and planner
    _check_indices(s.cost.goal_dims, n, "cost.goal_dims")
    _check_indices(s.cost.explore_dims, n, "cost.explore_dims")
    if s.cost.distance == "geodesic":
        dims = s.cost.explore_dims or s.cost.goal_dims or tuple(range(n))
        if len(dims) not in (1, 2):
            raise ScenarioError(
                f"cost.distance = 'geodesic' needs one or two explore dims, got {list(dims)}; "
                "set cost.explore_dims (the car: [0, 1])"
            )
    if s.cost.explore == "altitude" and s.cost.altitude_index >= n:
        raise ScenarioError(
            f"cost.altitude_index = {s.cost.altitude_index} is outside the state (n = {n})"
        )
    if s.planner.residual is not None and len(s.planner.residual) != n:
        raise ScenarioError(
            f"planner.residual has {len(s.planner.residual)} components, the state {n}"
        )

    # plant, truth, scene, safety controller
    user = is_user_spec(s.system) and system.name not in _PLANES
    if (s.safety.controller is None and system.name == "quadrotor"
            and s.safety.target is not None and len(s.safety.target) != 2):
        raise ScenarioError(f"safety.target must be (y, z), got {list(s.safety.target)}")
    if s.safety.controller in AUTO_CONTROLLERS:
        if not hasattr(system, "function"):
            raise ScenarioError(
                f"safety.controller = {s.safety.controller!r} generates the law from a declared "
                f"model; system = {s.system!r} is not declared with safemm.declare.declare"
            )
    elif s.safety.controller is not None:
        ctl = load_user_object(s.safety.controller, "safety.controller")
        if not callable(ctl):
            raise ScenarioTypeError(
                f"safety.controller = {s.safety.controller!r} is a {type(ctl).__name__}: "
                "name a controller (callable x -> u with a 'hold') or a factory "
                "f(system, scenario, gp) -> controller"
            )
    elif user:
        raise ScenarioError(
            f"system = {s.system!r} ({system.name}) has no built-in safety controller; name "
            "one with [safety] controller = 'path/to/file.py:attribute'"
        )
    if is_user_spec(s.truth):
        _check_user_truth(s, system)
    elif user and s.truth != "data":
        raise ScenarioError(
            f"truth = {s.truth!r} is a built-in truth of the car or the quadrotor; the user "
            f"system {s.system!r} needs truth = 'path/to/file.py:attribute' (a function "
            "z -> w) or 'data'"
        )
    elif not user and (s.system, s.plant) not in _TRUTH_USE[s.truth]:
        ok = sorted(t for t, use in _TRUTH_USE.items() if (s.system, s.plant) in use)
        raise ScenarioError(
            f"truth = {s.truth!r} does not serve the {s.system} on the {s.plant!r} plant; "
            f"use one of {ok}"
        )
    if user and s.plant == "mujoco":
        from safemm.plants.factory import mujoco_plant_factory

        try:
            mujoco_plant_factory(system)
        except ValueError as exc:
            raise ScenarioError(f"plant = 'mujoco': {exc}") from exc
    if (s.truth == "random_wind") != (s.truth_seed is not None):
        raise ScenarioError(
            "truth = 'random_wind' needs truth_seed"
            if s.truth == "random_wind"
            else f"truth_seed = {s.truth_seed} is only used by truth = 'random_wind', "
            f"not {s.truth!r}"
        )
    if (s.truth == "data") != (s.truth_data is not None):
        raise ScenarioError(
            "truth = 'data' needs a [truth_data] table" if s.truth == "data"
            else f"[truth_data] is only used by truth = 'data', not {s.truth!r}"
        )
    if s.truth_data is not None:
        from safemm.plants.truthdata import TruthDataError, truth_from_data

        sys_obj = s.system_obj()
        try:
            truth_from_data(s.truth_data, q=len(sys_obj.gp_inputs), p=sys_obj.p)
        except TruthDataError as exc:
            raise ScenarioError(str(exc)) from exc
    if s.plant != "mujoco":
        for key in ("scene", "physics_dt"):
            if getattr(s, key) is not None:
                raise ScenarioError(
                    f"{key} = {getattr(s, key)!r} is only used by the 'mujoco' plant, "
                    f"not {s.plant!r}"
                )
    if s.physics_dt is not None:
        ratio = s.h / s.physics_dt
        k = round(ratio)
        if k < 1 or abs(ratio - k) > _DT_RTOL * ratio:
            raise ScenarioError(
                f"h = {s.h!r} is not a whole multiple of physics_dt = {s.physics_dt!r} "
                f"(ratio {ratio!r})"
            )
    _check_sizes(s, system)


MAX_H = 3600.0
"""Longest control step accepted (s): beyond it the sub-step arithmetic overflows."""
MAX_TUBE_BYTES = 2 << 30
"""Largest batch of tubes a search may hold (bytes): ``candidates x (horizon x substeps
+ 1) x n`` lower and upper corners and enclosures, in float64."""
MAX_TABLE_CELLS = 10_000_000
"""Most cells of the GP bound's tables (the product of ``gp.cells``)."""


def _check_sizes(s: Scenario, system) -> None:
    """Sizes a run can hold: ``h`` at most :data:`MAX_H`, the search's tubes at most
    :data:`MAX_TUBE_BYTES`, the GP tables at most :data:`MAX_TABLE_CELLS` cells (errors
    naming the values, instead of an overflow, a hang or a MemoryError mid-run)."""
    if s.h > MAX_H:
        raise ScenarioError(f"h = {s.h!r} s is longer than {MAX_H:g} s; the control step "
                            "must be a physical time")
    batch = max(s.planner.candidates, s.planner.polish_candidates)
    nodes = s.horizon * s.substeps + 1
    need = 4 * batch * nodes * system.n * 8
    if need > MAX_TUBE_BYTES:
        raise ScenarioError(
            f"horizon = {s.horizon}, substeps = {s.substeps} and {batch} candidates need "
            f"{need / 2**30:.1f} GiB of tubes per search (at most {MAX_TUBE_BYTES / 2**30:g} "
            "GiB); lower horizon, substeps or planner.candidates / polish_candidates"
        )
    if s.gp.cells is not None and math.prod(s.gp.cells) > MAX_TABLE_CELLS:
        raise ScenarioError(
            f"gp.cells = {list(s.gp.cells)} makes {math.prod(s.gp.cells):,} table cells (at "
            f"most {MAX_TABLE_CELLS:,})"
        )


# ---------------------------------------------------------------------------------------
# Dict / TOML form
# ---------------------------------------------------------------------------------------

_TOP_REQUIRED = (
    "name", "system", "plant", "truth", "h", "horizon", "substeps", "max_steps",
    "x0", "safe", "goal", "gp", "initial_observations", "cost",
)  # fmt: skip
_TOP_OPTIONAL = (
    "description", "units", "system_params", "truth_seed", "scene", "physics_dt",
    "seed", "input_box", "unsafe", "planner", "terminal", "safety", "truth_data",
)  # fmt: skip
_GP_REQUIRED = ("sigma_f", "length_scale", "sigma_n", "domain_lo", "domain_hi")
_GP_OPTIONAL = ("beta", "bound", "cells", "novelty")
_COST_REQUIRED = ("explore",)
_COST_OPTIONAL = ("goal_dims", "explore_dims", "alpha", "altitude_index", "distance")
_SAFETY_OPTIONAL = ("certify", "returns", "target", "margin", "tau", "t_max", "top", "library",
                    "climb", "controller")
_PLANNER_OPTIONAL = (
    "candidates", "iterations", "elite", "integrator", "residual", "polish_candidates",
    "polish_iterations",
)  # fmt: skip


def _unknown_key_message(
    path: str, key: str, known: list[str] | tuple[str, ...], where: str
) -> str:
    hint = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    tip = f"did you mean {hint[0]!r}?" if hint else f"known keys: {sorted(known)}"
    return f"unknown key {path!r} in {where}; {tip}"


def _table(value: Any, path: str, required: tuple[str, ...], optional: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise ScenarioTypeError(f"{path} must be a table, got {type(value).__name__} {value!r}")
    prefix = f"{path}." if path else ""
    known = required + optional
    for key in value:
        if key not in known:
            raise ScenarioError(
                _unknown_key_message(prefix + key, key, known, path or "the top level")
            )
    missing = [k for k in required if k not in value]
    if missing:
        raise ScenarioError(
            f"missing required key(s) {[prefix + k for k in missing]} in {path or 'the top level'}"
        )
    return value


def _parse_box(value: Any, path: str, names: tuple[str, ...]) -> Box:
    t = _table(value, path, ("lo", "hi"), ())
    lo = _vector(t["lo"], f"{path}.lo", finite=False)
    hi = _vector(t["hi"], f"{path}.hi", finite=False)
    n = len(names)
    for key, v in (("lo", lo), ("hi", hi)):
        if len(v) != n:
            raise ScenarioError(
                f"{path}.{key} has {len(v)} components, needs {n} ({', '.join(names)})"
            )
    bad = [
        f"{path}.lo{_name(names, i)} = {a!r} > hi = {b!r}"
        for i, (a, b) in enumerate(zip(lo, hi))
        if a > b
    ]
    if bad:
        raise ScenarioError(f"{path} is inverted: {'; '.join(bad)}")
    return Box(lo, hi)


def _parse_unsafe(value: Any, path: str, names: tuple[str, ...]) -> Box:
    n = len(names)
    t = _table(value, path, ("lo", "hi"), ("dims",))
    dims = _indices(t["dims"], f"{path}.dims") if "dims" in t else tuple(range(n))
    _check_indices(dims, n, f"{path}.dims")
    sub = _parse_box({"lo": t["lo"], "hi": t["hi"]}, path, tuple(names[i] for i in dims))
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    lo[list(dims)], hi[list(dims)] = sub.lo, sub.hi
    return Box(lo, hi)


def scenario_from_dict(data: dict) -> Scenario:
    """Build and validate a scenario from its plain-data (TOML) form.

    Parameters
    ----------
    data : dict
        The parsed TOML document: keys as in ``docs/scenario_schema.md``; unsafe boxes
        as ``{"dims": [...], "lo": [...], "hi": [...]}`` on a subset of the state; numbers
        may be strings such as ``"2pi"`` or ``"-inf"`` (:func:`parse_number`).

    Raises
    ------
    ScenarioError
        On an unknown key (naming it and the closest known one), a missing key, a wrong
        type or any check of :func:`validate`.
    """
    d = _table(data, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    system = _system_name(d["system"])
    params = d.get("system_params", {})
    if not isinstance(params, dict):
        raise ScenarioTypeError(f"system_params must be a table, got {type(params).__name__}")
    params = _system_params(system, params)
    try:
        sys_obj = _make_system(system, params)
    except ScenarioError:
        raise
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"system_params = {params!r} are invalid: {exc}") from exc
    names, q = sys_obj.state_names, len(sys_obj.gp_inputs)

    gp = dict(_table(d["gp"], "gp", _GP_REQUIRED, _GP_OPTIONAL))
    if gp.get("novelty") == "none":
        gp["novelty"] = None
    if isinstance(gp.get("cells"), int) and not isinstance(gp["cells"], bool):
        gp["cells"] = (gp["cells"],) * q
    cost = _table(d["cost"], "cost", _COST_REQUIRED, _COST_OPTIONAL)
    planner = _table(d.get("planner", {}), "planner", (), _PLANNER_OPTIONAL)
    safety = _table(d.get("safety", {}), "safety", (), _SAFETY_OPTIONAL)
    obs = []
    for _i, z in enumerate(_seq(d["initial_observations"], "initial_observations")):
        # a scalar is a 1-vector (the quadrotor's single GP input z)
        obs.append([z] if isinstance(z, (int, float, str)) and q == 1 else z)
    input_box = (
        _parse_box(d["input_box"], "input_box", sys_obj.input_names)
        if "input_box" in d
        else sys_obj.input_box
    )
    kwargs = {
        k: d[k]
        for k in _TOP_REQUIRED + _TOP_OPTIONAL
        if k in d
        and k not in ("gp", "cost", "planner", "safety", "safe", "goal", "unsafe", "input_box",
                      "terminal")
    }
    kwargs.update(
        system_params=params,
        initial_observations=obs,
        input_box=input_box,
        safe=_parse_box(d["safe"], "safe", names),
        goal=_parse_box(d["goal"], "goal", names),
        terminal=_parse_box(d["terminal"], "terminal", names) if "terminal" in d else None,
        unsafe=tuple(
            _parse_unsafe(b, f"unsafe[{i}]", names)
            for i, b in enumerate(_seq(d.get("unsafe", []), "unsafe"))
        ),
        gp=GPConfig(**gp),
        cost=CostConfig(**cost),
        planner=PlannerConfig(**planner),
        safety=SafetyConfig(**safety),
    )
    return Scenario(**kwargs)


def _num_out(x: float) -> float | str:
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _box_out(b: Box, dims: list[int] | None = None) -> dict:
    idx = list(range(b.dim)) if dims is None else dims
    return {
        "lo": [_num_out(float(b.lo[i])) for i in idx],
        "hi": [_num_out(float(b.hi[i])) for i in idx],
    }


def scenario_to_dict(s: Scenario) -> dict:
    """The plain-data (TOML) form of a scenario: JSON-safe, every field explicit.

    Infinite numbers become the strings ``"inf"`` / ``"-inf"``, None fields are omitted,
    unsafe boxes are given on their constrained components. ``scenario_from_dict``
    inverts it exactly.
    """
    out: dict[str, Any] = {}
    for f in dataclasses.fields(s):
        v = getattr(s, f.name)
        if v is None:
            continue
        if f.name in ("input_box", "safe", "goal", "terminal"):
            v = _box_out(v)
        elif f.name == "unsafe":
            v = [
                {"dims": dims, **_box_out(b, dims)}
                for b in v
                for dims in [[i for i in range(b.dim) if (b.lo[i], b.hi[i]) != (-np.inf, np.inf)]]
            ]
        elif f.name in ("gp", "cost", "planner", "safety"):
            sub = {g.name: getattr(v, g.name) for g in dataclasses.fields(v)}
            v = {k: list(x) if isinstance(x, tuple) else x for k, x in sub.items() if x is not None}
        elif f.name == "x0":
            v = list(v)
        elif f.name == "initial_observations":
            v = [list(z) for z in v]
        elif f.name == "system_params":
            v = dict(v)
        out[f.name] = v
    return out


# ---------------------------------------------------------------------------------------
# TOML writing (the subset this schema uses)
# ---------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ScenarioTypeError(f"cannot write {type(v).__name__} {v!r} to TOML")


def scenario_to_toml(s: Scenario) -> str:
    """A TOML document of the scenario that :func:`load_scenario` reads back equal."""
    d = scenario_to_dict(s)
    lines = [
        f"{k} = {_toml_value(v)}"
        for k, v in d.items()
        if not isinstance(v, dict) and k != "unsafe"
    ]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for b in d["unsafe"]:
        lines += ["", "[[unsafe]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in b.items()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``safemm/scenarios`` (sorted)."""
    root = resources.files("safemm") / "scenarios"
    return sorted(p.name[: -len(".toml")] for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load and validate a scenario: a built-in name (``"car_paper"``) or a TOML path.

    Raises
    ------
    FileNotFoundError
        If the argument is neither a built-in name nor an existing file (naming it, the
        built-ins and the closest one).
    ScenarioError
        If the file is not valid TOML or not a valid scenario; the message starts with
        the file.
    """
    if isinstance(path_or_name, str) and path_or_name in builtin_scenarios():
        res = resources.files("safemm") / "scenarios" / f"{path_or_name}.toml"
        text, where = res.read_text(encoding="utf-8"), f"built-in scenario {path_or_name!r}"
        base = None
    else:
        if not isinstance(path_or_name, (str, Path)):
            raise TypeError(
                f"load_scenario takes a name or a path, got {type(path_or_name).__name__}"
            )
        path = Path(path_or_name)
        if not path.is_file():
            names = builtin_scenarios()
            hint = difflib.get_close_matches(str(path_or_name), names, n=1)
            tip = f"; did you mean {hint[0]!r}?" if hint else ""
            raise FileNotFoundError(
                f"no scenario file {str(path)!r} (resolved: {path.resolve()}) and no "
                f"built-in scenario of that name; built-ins: {names}{tip}"
            )
        where = str(path)
        raw = path.read_bytes()
        try:  # "utf-8-sig": a byte-order mark (saved by some Windows editors) is accepted
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"{where}: not a text (UTF-8) file, so not a scenario TOML: byte "
                                f"0x{raw[exc.start]:02x} at offset {exc.start}") from None
        if "\x00" in text:
            raise ScenarioError(f"{where}: not a text file (it holds NUL bytes), so not a scenario TOML")
        base = path.resolve().parent
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from exc
    if base is not None:
        # user objects named by a relative file path are taken from the scenario's folder
        for table, key in ((data, "system"), (data, "truth"), (data.get("safety"), "controller")):
            if (isinstance(table, dict) and is_user_spec(table.get(key))
                    and table.get(key) not in AUTO_CONTROLLERS):
                table[key] = resolve_spec(table[key], base)
    try:
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise type(exc)(f"{where}: {exc}") from exc
