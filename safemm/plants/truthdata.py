"""Truths as data: a scenario's (or a campaign's) ground truth given in TOML instead of by
name, and the plant that embodies it.

Three kinds, for ``q`` GP inputs and ``p`` outputs (quadrotor: altitude ``z`` -> ``(g1,
g2)``; car: ``(X, Y)`` -> the lost share ``g``)::

    [truth_data]                      # values on a grid, cubic splines between the nodes
    kind = "grid"
    axes = [[-3.0, 0.0, 3.0, 6.0, 9.0, 13.0]]          # q axes (m)
    values = [[3, 5], [1, 5], [4, 4], [4, 1], [5, 3], [3, 6]]   # shape (n_1, ..., n_q, p)

    [truth_data]                      # GP posterior means through anchor points
    kind = "anchors"
    length_scale = 2.0                # m; sigma_f (1.0) and sigma_n (1e-3) optional
    outputs = [ { points = [[-3.0], [0.0], [8.0]], values = [3.0, 1.0, 5.0] },
                { points = [[0.0], [10.0]], values = [5.0, 3.0] } ]      # one per output

    [truth_data]                      # one draw from the GP prior
    kind = "gp_prior"
    seed = 4
    sigma_f = 5.0
    length_scale = 2.0
    lo = [-7.0]
    hi = [17.0]

Every kind takes an optional ``clip = [lo, hi]``. On the MuJoCo car the map is painted
into the road's friction patches (:func:`plant_with_truth`); elsewhere it is the
callable ground truth of the ODE plant or the quadrotor's wind.
"""

from __future__ import annotations

import difflib
import math
from typing import Any

import numpy as np

from safemm.plants.truths import AnchorMean, GridTruth, gp_prior_truth

__all__ = ["TruthDataError", "truth_from_data", "plant_with_truth", "paint_ice", "DATA_KINDS"]

DATA_KINDS = ("grid", "anchors", "gp_prior")
"""Kinds of a truth given as data."""

_KEYS = {
    "grid": (("axes", "values"), ("clip",)),
    "anchors": (("length_scale", "outputs"), ("sigma_f", "sigma_n", "clip")),
    "gp_prior": (("seed", "sigma_f", "length_scale", "lo", "hi"), ("mean", "step", "clip")),
}


class TruthDataError(ValueError):
    """An invalid truth given as data; the message names the key and the value."""


def _check_keys(d: dict, path: str, required, optional) -> None:
    known = ("kind",) + tuple(required) + tuple(optional)
    for key in d:
        if key not in known:
            hint = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
            tip = f"did you mean {hint[0]!r}?" if hint else f"known keys: {sorted(known)}"
            raise TruthDataError(f"unknown key '{path}.{key}' in {path} (kind {d.get('kind')!r}); {tip}")
    missing = [k for k in required if k not in d]
    if missing:
        raise TruthDataError(f"missing key(s) {[f'{path}.{k}' for k in missing]} for kind {d['kind']!r}")


def _num(v: Any, path: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TruthDataError(f"{path} must be a number, got {type(v).__name__} {v!r}")
    out = float(v)
    if not math.isfinite(out) or (positive and out <= 0):
        raise TruthDataError(f"{path} must be {'positive and ' if positive else ''}finite, got {out!r}")
    return out


def _array(v: Any, path: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TruthDataError(f"{path} must be a (nested) list of numbers of even lengths: {exc}") from exc
    if not np.all(np.isfinite(a)):
        raise TruthDataError(f"{path} holds a non-finite value")
    return a


def _clip(d: dict, path: str):
    if "clip" not in d:
        return None
    c = _array(d["clip"], f"{path}.clip")
    if c.shape != (2,) or c[0] > c[1]:
        raise TruthDataError(f"{path}.clip must be [lo, hi] with lo <= hi, got {d['clip']!r}")
    return float(c[0]), float(c[1])


class _Anchors:
    """``p`` independent GP posterior means, one per output, each with its anchors."""

    def __init__(self, means, clip) -> None:
        self.means, self.clip = means, clip

    def __call__(self, z) -> np.ndarray:
        out = np.stack([m(z) for m in self.means], axis=-1)
        return out if self.clip is None else np.clip(out, *self.clip)

    def __repr__(self) -> str:
        return f"anchors({len(self.means)} outputs)"


def truth_from_data(data: Any, *, q: int, p: int, path: str = "truth_data"):
    """The ground truth ``z (..., q) -> (..., p)`` that ``data`` describes.

    Parameters
    ----------
    data : dict
        The ``[truth_data]`` table (module docstring).
    q, p : int
        GP inputs and outputs of the system.
    path : str
        Key path used in error messages.

    Raises
    ------
    TruthDataError
        On an unknown or missing key, a wrong shape or value, naming the key.
    """
    if not isinstance(data, dict):
        raise TruthDataError(f"{path} must be a table, got {type(data).__name__} {data!r}")
    kind = data.get("kind")
    if kind not in DATA_KINDS:
        hint = difflib.get_close_matches(str(kind), DATA_KINDS, n=1)
        tip = f"; did you mean {hint[0]!r}?" if hint else ""
        raise TruthDataError(f"unknown {path}.kind {kind!r}; known: {list(DATA_KINDS)}{tip}")
    _check_keys(data, path, *_KEYS[kind])
    clip = _clip(data, path)
    if kind == "grid":
        axes_raw = data["axes"]
        if not isinstance(axes_raw, list) or len(axes_raw) != q:
            n_axes = len(axes_raw) if isinstance(axes_raw, list) else "no"
            raise TruthDataError(f"{path}.axes has {n_axes} axes, the GP inputs are {q}")
        axes = tuple(_array(a, f"{path}.axes[{i}]") for i, a in enumerate(axes_raw))
        vals = _array(data["values"], f"{path}.values")
        shape = tuple(a.size for a in axes)
        if vals.shape not in (shape + (p,),) + ((shape,) if p == 1 else ()):
            raise TruthDataError(f"{path}.values has shape {vals.shape}, needs {shape + (p,)} "
                                 f"(axes of {shape} nodes, {p} outputs)")
        try:
            return GridTruth(axes, vals, clip=clip, label="data")
        except ValueError as exc:
            raise TruthDataError(f"{path}: {exc}") from exc
    if kind == "anchors":
        outs = data["outputs"]
        if not isinstance(outs, list) or len(outs) != p:
            n_out = len(outs) if isinstance(outs, list) else "no"
            raise TruthDataError(f"{path}.outputs has {n_out} entries, the unknown function has {p} outputs")
        ell = _num(data["length_scale"], f"{path}.length_scale", positive=True)
        sf = _num(data.get("sigma_f", 1.0), f"{path}.sigma_f", positive=True)
        sn = _num(data.get("sigma_n", 1e-3), f"{path}.sigma_n", positive=True)
        means = []
        for j, o in enumerate(outs):
            where = f"{path}.outputs[{j}]"
            if not isinstance(o, dict) or set(o) != {"points", "values"}:
                raise TruthDataError(f"{where} must be a table with exactly 'points' and 'values', got {o!r}")
            pts = _array(o["points"], f"{where}.points")
            vals = _array(o["values"], f"{where}.values").reshape(-1)
            if pts.ndim != 2 or pts.shape[1] != q or pts.shape[0] != vals.size or vals.size == 0:
                raise TruthDataError(f"{where}: points must have shape (N, {q}) with one value each, "
                                     f"got {pts.shape} points and {vals.size} values")
            means.append(AnchorMean(pts, vals, sf, ell, sn))
        return _Anchors(means, clip)
    seed = data["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise TruthDataError(f"{path}.seed must be >= 0 (an integer), got {seed!r}")
    lo, hi = _array(data["lo"], f"{path}.lo"), _array(data["hi"], f"{path}.hi")
    if lo.shape != (q,) or hi.shape != (q,) or not np.all(lo < hi):
        raise TruthDataError(f"{path}.lo / hi must be {q} numbers each with lo < hi, got {lo} / {hi}")
    return gp_prior_truth(
        seed,
        sigma_f=_num(data["sigma_f"], f"{path}.sigma_f", positive=True),
        length_scale=_num(data["length_scale"], f"{path}.length_scale", positive=True),
        lo=lo, hi=hi, outputs=p,
        mean=_num(data.get("mean", 0.0), f"{path}.mean"),
        step=_num(data["step"], f"{path}.step", positive=True) if "step" in data else None,
        clip=clip,
    )


def plant_with_truth(scn, system, truth):
    """The plant of scenario ``scn`` with ground truth ``truth``: an ODE plant of the
    system with it, the MuJoCo quadrotor in it as its wind, or the MuJoCo car on its road
    with the patches' friction painted from it (:func:`paint_ice`)."""
    from safemm.plants.factory import make_plant

    if scn.plant == "ode":
        from safemm.plants.ode import ODE_POLICY_DT

        kw = {"policy_dt": ODE_POLICY_DT} if system.name == "quadrotor" else {}
        return make_plant("ode", system.name, h=scn.h, truth=truth, system=system, **kw)
    if system.name == "quadrotor":
        return make_plant("mujoco", "quadrotor", h=scn.h, truth=truth, scene=scn.scene,
                          physics_dt=scn.physics_dt)
    plant = make_plant("mujoco", "car", h=scn.h, scene=scn.scene, physics_dt=scn.physics_dt)
    paint_ice(plant, truth)
    return plant


def paint_ice(plant, truth) -> np.ndarray:
    """Give a MuJoCo :class:`~safemm.plants.CarPlant`'s road patches the ice map
    ``truth`` ``(X, Y) -> g``: friction ``mu_dry (1 - g(patch centre))`` (the traction
    law reads it every physics step, so this changes the physics and the plant's truth
    together), shaded like ``safemm.plants.icy_road``.

    Returns
    -------
    ndarray, shape (nx, ny)
        The lost share ``g`` of every patch.

    Raises
    ------
    ValueError
        If ``g >= 1`` somewhere (the friction would not be positive), naming the patch.
    """
    x0, y0, s, nx, ny = plant.grid
    xs = x0 + s * (np.arange(nx) + 0.5)
    ys = y0 + s * (np.arange(ny) + 0.5)
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    g = np.asarray(truth(centres), float)[..., 0]
    if np.max(g) >= 1.0:
        i, j = np.unravel_index(np.argmax(g), g.shape)
        raise ValueError(
            f"ice map gives g = {g[i, j]:.4g} >= 1 at the patch centred ({xs[i]:.3g}, "
            f"{ys[j]:.3g}): the friction mu_dry (1 - g) would not be positive; clip the truth"
        )
    ids = plant.patch_at(centres)
    m = plant.model
    m.geom_friction[ids, 0] = plant.mu_dry * (1.0 - g)
    shade = 0.35 + 0.6 * np.clip(g / 0.25, 0.0, 1.0)
    m.geom_rgba[ids, 0] = 0.3 + 0.48 * shade
    m.geom_rgba[ids, 1] = 0.3 + 0.6 * shade
    m.geom_rgba[ids, 2] = 0.35 + 0.65 * shade
    return g
