"""Plain-JSON encoding of the run vocabulary (:mod:`safemm.records`) for MCAP channels.

Every record the loggers write can be rebuilt exactly: ``record_from_json(record_to_json(r))``
equals ``r`` up to the camera frame (frames travel as compressed images on their own
channel). Non-finite floats, which JSON cannot hold, are written as the strings ``"inf"``,
``"-inf"`` and ``"nan"`` (unsafe boxes have infinite free components).
"""

from __future__ import annotations

import base64
import math
from typing import Any

import numpy as np

from safemm.box import Box
from safemm.records import MODES, GPSnapshot, RunInfo, StepRecord

__all__ = [
    "encode_array",
    "decode_array",
    "info_to_json",
    "info_from_json",
    "record_to_json",
    "record_from_json",
    "gp_to_json",
    "gp_from_json",
    "jsonable",
    "NUMBER",
    "ARRAY",
    "INFO_SCHEMA",
    "RECORD_SCHEMA",
    "GP_SCHEMA",
]

_NONFINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}

NUMBER: dict = {"type": ["number", "string"], "description": "a float; 'inf', '-inf', 'nan' if not finite"}
"""JSON schema of a float as written by :func:`encode_array`."""
ARRAY: dict = {
    "type": ["array", "object", "null"],
    "description": "nested lists of floats (row-major), or {dtype '<f8', shape, b64} for large arrays",
}
"""JSON schema of an array as written by :func:`encode_array`."""


def _enc_float(v: float) -> float | str:
    if math.isfinite(v):
        return float(v)
    if math.isnan(v):
        return "nan"
    return "inf" if v > 0 else "-inf"


def _dec_float(v: Any) -> float:
    if isinstance(v, str):
        if v not in _NONFINITE:
            raise ValueError(f"not an encoded float: {v!r}")
        return _NONFINITE[v]
    return float(v)


BINARY_MIN_SIZE = 64
"""Arrays of at least this many elements are written in binary by :func:`encode_array`
with ``binary=True``."""


def encode_array(a: Any, binary: bool = False) -> Any:
    """Return ``a`` as nested lists of JSON-safe floats, or ``None`` for ``None``.

    Parameters
    ----------
    a : array_like or None
        Any float array (shape kept as nesting).
    binary : bool
        Write arrays of at least :data:`BINARY_MIN_SIZE` elements as
        ``{"dtype": "<f8", "shape": [...], "b64": "..."}`` (little-endian float64,
        base64): exact, about 4 times faster and 40 % smaller than decimal text.
        Empty arrays of more than one dimension (e.g. a tube of shape ``(0, n)``) are
        always written that way, so that their shape survives.
    """
    if a is None:
        return None
    arr = np.asarray(a, dtype=float)
    if (binary and arr.size >= BINARY_MIN_SIZE) or (arr.size == 0 and arr.ndim > 1):
        # (an empty array of several dimensions in nested lists would lose its shape)
        raw = np.ascontiguousarray(arr, dtype="<f8").tobytes()
        return {"dtype": "<f8", "shape": list(arr.shape), "b64": base64.b64encode(raw).decode("ascii")}
    if arr.ndim == 0:
        return _enc_float(float(arr))
    if np.all(np.isfinite(arr)):
        return arr.tolist()
    return [encode_array(row) for row in arr] if arr.ndim > 1 else [_enc_float(v) for v in arr.tolist()]


def decode_array(v: Any, ndim: int | None = None) -> np.ndarray | None:
    """Inverse of :func:`encode_array`.

    Parameters
    ----------
    v : nested lists or None
    ndim : int, optional
        Expected number of dimensions; an empty list decodes to shape ``(0,) * ndim``.
    """
    if v is None:
        return None
    if isinstance(v, dict):
        if v.get("dtype") != "<f8" or "b64" not in v or "shape" not in v:
            raise ValueError(f"not an encoded binary array: keys {sorted(v)}, dtype {v.get('dtype')!r}")
        out = np.frombuffer(base64.b64decode(v["b64"]), dtype="<f8").astype(float).reshape(v["shape"])
        if ndim is not None and out.ndim != ndim:
            raise ValueError(f"decoded array has {out.ndim} dimension(s), expected {ndim}: shape {out.shape}")
        return out
    if isinstance(v, list) and len(v) == 0:
        return np.zeros((0,) * (ndim or 1))

    def conv(x: Any) -> Any:
        return [conv(y) for y in x] if isinstance(x, list) else _dec_float(x)

    out = np.array(conv(v), dtype=float)
    if ndim is not None and out.ndim != ndim:
        raise ValueError(f"decoded array has {out.ndim} dimension(s), expected {ndim}: shape {out.shape}")
    return out


def jsonable(value: Any) -> Any:
    """Deep-convert ``value`` (dicts, lists, tuples, numpy scalars and arrays, Boxes,
    non-finite floats) into plain JSON data."""
    if isinstance(value, Box):
        return {"lo": encode_array(value.lo), "hi": encode_array(value.hi)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _enc_float(float(value))
    if value is None or isinstance(value, str):
        return value
    return str(value)


def _box_to(b: Box) -> dict:
    return {"lo": encode_array(b.lo), "hi": encode_array(b.hi)}


def _box_from(d: dict) -> Box:
    return Box(decode_array(d["lo"], 1), decode_array(d["hi"], 1))


_BOX_SCHEMA = {"type": "object", "properties": {"lo": ARRAY, "hi": ARRAY}, "required": ["lo", "hi"]}

INFO_SCHEMA: dict = {
    "title": "safemm.RunInfo",
    "type": "object",
    "properties": {
        "scenario": {"type": "string"},
        "plant": {"type": "string"},
        "system": {"type": "string"},
        "state_names": {"type": "array", "items": {"type": "string"}},
        "state_units": {"type": "array", "items": {"type": "string"}},
        "input_names": {"type": "array", "items": {"type": "string"}},
        "input_units": {"type": "array", "items": {"type": "string"}},
        "disturbance_names": {"type": "array", "items": {"type": "string"}},
        "gp_inputs": {"type": "array", "items": {"type": "integer"}},
        "h": {"type": "number", "description": "control step (s)"},
        "horizon": {"type": "integer"},
        "substeps": {"type": "integer"},
        "safe": _BOX_SCHEMA,
        "goal": _BOX_SCHEMA,
        "unsafe": {"type": "array", "items": _BOX_SCHEMA},
        "input_box": _BOX_SCHEMA,
        "x0": ARRAY,
        "beta": {"type": "number"},
        "plane": {"type": "array", "items": {"type": "integer"}},
        "extra_planes": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
        "config": {"type": "object"},
        "mjcf_path": {"type": ["string", "null"]},
    },
    "required": ["scenario", "system", "state_names", "h", "safe", "goal", "unsafe", "plane"],
}
"""JSON schema of :func:`info_to_json` output."""


def info_to_json(info: RunInfo) -> dict:
    """Encode a :class:`~safemm.records.RunInfo` as plain JSON data."""
    return {
        "scenario": info.scenario,
        "plant": info.plant,
        "system": info.system,
        "state_names": list(info.state_names),
        "state_units": list(info.state_units),
        "input_names": list(info.input_names),
        "input_units": list(info.input_units),
        "disturbance_names": list(info.disturbance_names),
        "gp_inputs": [int(i) for i in info.gp_inputs],
        "h": float(info.h),
        "horizon": int(info.horizon),
        "substeps": int(info.substeps),
        "safe": _box_to(info.safe),
        "goal": _box_to(info.goal),
        "unsafe": [_box_to(b) for b in info.unsafe],
        "input_box": _box_to(info.input_box),
        "x0": encode_array(info.x0),
        "beta": float(info.beta),
        "plane": [int(i) for i in info.plane],
        "extra_planes": [[int(i) for i in pl] for pl in info.extra_planes],
        "config": jsonable(info.config),
        "mjcf_path": info.mjcf_path,
    }


def info_from_json(d: dict) -> RunInfo:
    """Rebuild a :class:`~safemm.records.RunInfo` from :func:`info_to_json` output."""
    return RunInfo(
        scenario=d["scenario"],
        plant=d["plant"],
        system=d["system"],
        state_names=tuple(d["state_names"]),
        state_units=tuple(d["state_units"]),
        input_names=tuple(d["input_names"]),
        input_units=tuple(d["input_units"]),
        disturbance_names=tuple(d["disturbance_names"]),
        gp_inputs=tuple(int(i) for i in d["gp_inputs"]),
        h=float(d["h"]),
        horizon=int(d["horizon"]),
        substeps=int(d["substeps"]),
        safe=_box_from(d["safe"]),
        goal=_box_from(d["goal"]),
        unsafe=tuple(_box_from(b) for b in d["unsafe"]),
        input_box=_box_from(d["input_box"]),
        x0=decode_array(d["x0"], 1),
        beta=float(d["beta"]),
        plane=(int(d["plane"][0]), int(d["plane"][1])),
        extra_planes=tuple((int(a), int(b)) for a, b in d.get("extra_planes", ())),
        config=d.get("config", {}),
        mjcf_path=d.get("mjcf_path"),
    )


_REC_ARRAYS_1D = ("x", "u", "predicted_lo", "predicted_hi", "x_next", "observation_z", "observation_w")
_REC_ARRAYS_2D = ("plan_inputs", "tube_lo", "tube_hi", "enc_lo", "enc_hi", "plant_path")

RECORD_SCHEMA: dict = {
    "title": "safemm.StepRecord",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "t": {"type": "number", "description": "time at the step start (s)"},
        "mode": {"type": "string", "enum": list(MODES)},
        **{name: ARRAY for name in _REC_ARRAYS_1D + _REC_ARRAYS_2D},
        "contained": {"type": "boolean"},
        "unsafe_hit": {"type": "boolean"},
        "gp_size": {"type": "integer"},
        "solve_time_s": NUMBER,
        "step_time_s": NUMBER,
        "solver_status": {"type": "string"},
        "cost": NUMBER,
        "feasible": {"type": "boolean"},
        "events": {"type": "array", "items": {"type": "string"}},
        "has_frame": {"type": "boolean"},
        "bound_time_s": NUMBER,
        "containment_checked": {"type": "boolean"},
        "band_violation": {"type": "boolean"},
        "band_excess": ARRAY,
        "return_certified": {"type": ["boolean", "null"]},
    },
    "required": ["k", "t", "mode", "x", "u", "x_next"],
}
"""JSON schema of :func:`record_to_json` output."""


def record_to_json(record: StepRecord) -> dict:
    """Encode a :class:`~safemm.records.StepRecord` (without its frame) as JSON data.

    ``has_frame`` says whether the record carried a camera frame.
    """
    out: dict[str, Any] = {"k": int(record.k), "t": float(record.t), "mode": record.mode}
    for name in _REC_ARRAYS_1D + _REC_ARRAYS_2D:
        out[name] = encode_array(getattr(record, name))
    out.update(
        contained=bool(record.contained),
        unsafe_hit=bool(record.unsafe_hit),
        gp_size=int(record.gp_size),
        solve_time_s=_enc_float(float(record.solve_time_s)),
        step_time_s=_enc_float(float(record.step_time_s)),
        solver_status=str(record.solver_status),
        cost=_enc_float(float(record.cost)),
        feasible=bool(record.feasible),
        events=list(record.events),
        has_frame=record.frame is not None,
        bound_time_s=_enc_float(float(record.bound_time_s)),
        containment_checked=bool(record.containment_checked),
        band_violation=bool(record.band_violation),
        band_excess=encode_array(record.band_excess),
        return_certified=None if record.return_certified is None else bool(record.return_certified),
    )
    return out


def record_from_json(d: dict, frame: np.ndarray | None = None) -> StepRecord:
    """Rebuild a :class:`~safemm.records.StepRecord` from :func:`record_to_json` output.

    Fields that older files lack (``bound_time_s``, ``containment_checked``,
    ``band_violation``, ``band_excess``, ``return_certified``) take the defaults of
    :class:`~safemm.records.StepRecord`.

    Parameters
    ----------
    d : dict
    frame : ndarray, shape (H, W, 3), optional
        The camera frame, which is not part of the JSON.
    """
    if d.get("mode") not in MODES:
        raise ValueError(f"record mode must be one of {MODES}, got {d.get('mode')!r}")
    arrays = {name: decode_array(d.get(name), 1) for name in _REC_ARRAYS_1D}
    arrays.update({name: decode_array(d.get(name), 2) for name in _REC_ARRAYS_2D})
    return StepRecord(
        k=int(d["k"]),
        t=float(d["t"]),
        mode=d["mode"],
        contained=bool(d["contained"]),
        unsafe_hit=bool(d["unsafe_hit"]),
        gp_size=int(d["gp_size"]),
        solve_time_s=_dec_float(d["solve_time_s"]),
        step_time_s=_dec_float(d["step_time_s"]),
        solver_status=str(d["solver_status"]),
        cost=_dec_float(d["cost"]),
        feasible=bool(d["feasible"]),
        events=tuple(d.get("events", ())),
        frame=frame,
        bound_time_s=_dec_float(d.get("bound_time_s", 0.0)),
        containment_checked=bool(d.get("containment_checked", True)),
        band_violation=bool(d.get("band_violation", False)),
        band_excess=decode_array(d.get("band_excess"), 1),
        return_certified=None if d.get("return_certified") is None else bool(d["return_certified"]),
        **arrays,
    )


_GP_ARRAYS_2D = ("grid", "mean", "sd", "truth", "z_obs", "w_obs", "bound_boxes_lo", "bound_boxes_hi", "bound_w_lo", "bound_w_hi")

GP_SCHEMA: dict = {
    "title": "safemm.GPSnapshot",
    "type": "object",
    "properties": {
        "grid_shape": {"type": "array", "items": {"type": "integer"}},
        "beta": {"type": "number"},
        "after_step": {"type": "integer", "description": "step whose update produced it; -1 before the first"},
        "same_grid": {"type": "boolean", "description": "grid is null: same as in the previous message"},
        "same_truth": {"type": "boolean", "description": "truth is null: same as in the previous message"},
        **{name: ARRAY for name in _GP_ARRAYS_2D},
    },
    "required": ["grid", "grid_shape", "mean", "sd", "beta", "z_obs", "w_obs"],
}
"""JSON schema of :func:`gp_to_json` output."""


def gp_to_json(gp: GPSnapshot, binary: bool = True) -> dict:
    """Encode a :class:`~safemm.records.GPSnapshot` as JSON data.

    Parameters
    ----------
    gp : GPSnapshot
    binary : bool
        Large arrays (the grid fields) in base64 binary, see :func:`encode_array`.
    """
    out: dict[str, Any] = {"grid_shape": [int(s) for s in gp.grid_shape], "beta": float(gp.beta)}
    for name in _GP_ARRAYS_2D:
        out[name] = encode_array(getattr(gp, name), binary=binary)
    return out


def gp_from_json(d: dict) -> GPSnapshot:
    """Rebuild a :class:`~safemm.records.GPSnapshot` from :func:`gp_to_json` output."""
    arrays = {name: decode_array(d.get(name), 2) for name in _GP_ARRAYS_2D}
    return GPSnapshot(grid_shape=tuple(int(s) for s in d["grid_shape"]), beta=float(d["beta"]), **arrays)
