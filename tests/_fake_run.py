"""A plausible closed-loop run without a planner, for the logging tests and benchmarks.

The plant is the real vector field of :mod:`safemm.systems` driven by a simple feedback
towards the goal; the "plan" boxes are a widening tube around a nominal rollout; the "GP"
is a kernel smoother of the true function on the observations so far. Nothing here is a
controller: it only has the shapes and magnitudes of one.

As a script it runs a slow fake run through the real loggers (used by the interruption
test)::

    python tests/_fake_run.py --system quadrotor --steps 40 --delay 0.1 --mcap run.mcap --rrd run.rrd
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from safemm.box import Box
from safemm.records import GPSnapshot, RunInfo, StepRecord
from safemm.systems import make_system

INF = np.inf


def car_truth(z: np.ndarray) -> np.ndarray:
    """A smooth icy patch ``g(X, Y)`` in ``[0, 0.8]``, shape ``(N, 1)``."""
    z = np.atleast_2d(z)
    g = 0.3 * np.exp(-((z[:, 0] - 2.0) ** 2 + (z[:, 1] - 0.5) ** 2) / 2.0)
    return np.clip(g, 0.0, 0.8)[:, None]


def quad_truth(z: np.ndarray) -> np.ndarray:
    """Wind ``(g1(z), g2(z))``, shape ``(N, 2)``."""
    z = np.atleast_2d(z)[:, 0]
    return np.stack([2.5 + 1.5 * np.sin(0.4 * z), 3.0 + 2.0 * np.cos(0.3 * z)], axis=1)


def make_info(system: str, plant: str = "ode", mjcf_path: str | None = None) -> RunInfo:
    """Case-study :class:`RunInfo` of ``system`` (``"car"`` or ``"quadrotor"``)."""
    sys_ = make_system(system)
    if system == "car":
        safe = Box([-2, -5, -2 * np.pi, -50], [7, 5, 2 * np.pi, 50])
        goal = Box([5, -5, -2 * np.pi, -15], [7, 5, 2 * np.pi, 15])
        xy = [((0.5, 2), (2, 3.5)), ((0.5, 2), (-3.5, -2)), ((3, 4.5), (-1, 1)), ((-2, 7), (5, 6)), ((-2, 7), (-6, -5))]
        unsafe = tuple(Box([a[0], b[0], -INF, -INF], [a[1], b[1], INF, INF]) for a, b in xy)
        x0 = np.array([-1.5, 0.0, 0.0, 0.0])
        h, horizon, substeps, plane, extra = 0.05, 4, 7, (0, 1), ((2, 3),)
    elif system == "quadrotor":
        safe = Box([-5, -30, -2, -30, -2 * np.pi, -2 * np.pi], [5, 30, 12, 30, 2 * np.pi, 2 * np.pi])
        goal = Box([-5, -8, 9, -8, -np.pi, -np.pi], [5, 8, 11, 8, np.pi, np.pi])
        yz = [((-6, -5), (-1, 10)), ((5, 6), (-1, 10)), ((-1, 1), (4, 7))]
        unsafe = tuple(Box([a[0], -INF, b[0], -INF, -INF, -INF], [a[1], INF, b[1], INF, INF, INF]) for a, b in yz)
        x0 = np.array([-3.0, 0.0, -0.25, 0.0, 0.0, 0.0])
        h, horizon, substeps, plane, extra = 0.2, 5, 8, (0, 2), ((1, 3), (4, 5))
    else:
        raise ValueError(f"unknown system {system!r}")
    return RunInfo(
        scenario=f"fake-{system}",
        plant=plant,
        system=system,
        state_names=sys_.state_names,
        state_units=sys_.state_units,
        input_names=sys_.input_names,
        input_units=sys_.input_units,
        disturbance_names=sys_.disturbance_names,
        gp_inputs=sys_.gp_inputs,
        h=h,
        horizon=horizon,
        substeps=substeps,
        safe=safe,
        goal=goal,
        unsafe=unsafe,
        input_box=sys_.input_box,
        x0=x0,
        beta=3.0,
        plane=plane,
        extra_planes=extra,
        config={"system": system, "h": h, "horizon": horizon, "fake": True},
        mjcf_path=mjcf_path,
    )


def _controller(system: str, x: np.ndarray) -> np.ndarray:
    if system == "car":
        return np.array([np.clip(3.0 * (6.0 - x[0]) - 4.0 * x[3], -60, 60), np.clip(-0.5 * x[1] - 0.8 * x[2], -1, 1)])
    u1 = 9.81 - 3.0 + 2.0 * (10.0 - x[2]) - 2.5 * x[3]
    theta_ref = np.clip(0.06 * x[0] + 0.25 * x[1] + 0.3, -0.5, 0.7)
    return np.array([np.clip(u1, -40, 40), np.clip(-12.0 * (x[4] - theta_ref) - 6.0 * x[5], -6, 6)])


def _gp(system: str, z_obs: np.ndarray, beta: float, grid_n: int) -> GPSnapshot:
    truth = car_truth if system == "car" else quad_truth
    if system == "car":
        gx, gy = np.linspace(-2, 7, grid_n), np.linspace(-5, 5, max(grid_n * 10 // 9, 2))
        grid = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
        shape, ell = (gx.size, gy.size), 1.5
    else:
        grid = np.linspace(-3, 12, grid_n)[:, None]
        shape, ell = (grid_n,), 2.0
    w_obs = truth(z_obs)
    d2 = ((grid[:, None, :] - z_obs[None, :, :]) ** 2).sum(-1)
    k = np.exp(-d2 / (2 * ell**2))
    wsum = k.sum(1, keepdims=True)
    prior = w_obs.mean(0, keepdims=True)
    mean = (k @ w_obs + 0.05 * prior) / (wsum + 0.05)
    scale = 0.05 if system == "car" else 1.0
    sd = np.repeat(scale / np.sqrt(1.0 + 4.0 * wsum), w_obs.shape[1], axis=1)
    return GPSnapshot(grid=grid, grid_shape=shape, mean=mean, sd=sd, beta=beta, truth=truth(grid), z_obs=z_obs, w_obs=w_obs)


def _frame(k: int, h: int = 96, w: int = 128) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 2 + k * 5) % 256, (yy * 2) % 256, np.full_like(xx, (k * 20) % 256)], axis=-1)
    return img.astype(np.uint8)


def fake_run(
    system: str = "car", steps: int = 12, frames: bool = False, grid_n: int = 30, bounds: bool = True,
    mjcf_path: str | None = None,
) -> tuple[RunInfo, GPSnapshot, Iterator[tuple[StepRecord, GPSnapshot]]]:
    """Return ``(info, gp0, steps)``; ``steps`` yields ``(StepRecord, GPSnapshot)`` pairs.

    Parameters
    ----------
    system : {"car", "quadrotor"}
    steps : int
        Number of steps.
    frames : bool
        Attach a synthetic camera frame ``(96, 128, 3)`` to every record.
    grid_n : int
        GP grid points along the first input.
    bounds : bool
        Fill the GP snapshot's certified bound boxes.
    mjcf_path : str, optional
        MJCF file named in the RunInfo (``frames`` makes the plant ``"mujoco"``).
    """
    info = make_info(system, "mujoco" if frames else "ode", mjcf_path)
    sys_ = make_system(system)
    gi = list(info.gp_inputs)
    truth = car_truth if system == "car" else quad_truth
    if system == "car":
        z0 = np.array([[a, b] for a in (-2, -1, 0) for b in (-2, 0, 2)], dtype=float)
    else:
        z0 = np.array([[-2.0], [-1.0], [0.0]])
    gp0 = _gp(system, z0, info.beta, grid_n)
    _n, horizon, sub = len(info.state_names), info.horizon, info.substeps

    def gen() -> Iterator[tuple[StepRecord, GPSnapshot]]:
        x = info.x0.astype(float).copy()
        z_obs = z0.copy()
        dt = info.h / sub
        for k in range(steps):
            mode = "explore" if k < 3 else ("fallback" if k % 5 == 4 else "goal")
            # nominal rollout of the plan with the true function
            xs, us, xn = [x.copy()], [], x.copy()
            for _ in range(horizon):
                u = _controller(system, xn)
                us.append(u)
                for _ in range(sub):
                    xn = xn + dt * sys_.f(xn, u, truth(xn[gi][None])[0])
                    xs.append(xn.copy())
            xs = np.array(xs)
            spread = np.maximum(np.abs(xs - xs[0]).max(0), 0.5)
            grow = 0.01 + 0.002 * np.arange(xs.shape[0])[:, None] * spread
            tube_lo, tube_hi = xs - grow, xs + grow
            enc_lo = np.minimum(tube_lo[:-1], tube_lo[1:]) - 0.5 * grow[1:]
            enc_hi = np.maximum(tube_hi[:-1], tube_hi[1:]) + 0.5 * grow[1:]
            u = us[0]
            path, xp = [x.copy()], x.copy()
            for _ in range(sub * 2):
                xp = xp + dt / 2 * sys_.f(xp, u, truth(xp[gi][None])[0])
                path.append(xp.copy())
            path = np.array(path)
            x_next = path[-1]
            pred_lo, pred_hi = tube_lo[sub], tube_hi[sub]
            z_new = x_next[gi]
            z_obs = np.vstack([z_obs, z_new])
            gp = _gp(system, z_obs, info.beta, grid_n)
            if bounds:
                blo = np.minimum(enc_lo[:, gi], enc_hi[:, gi])
                bhi = np.maximum(enc_lo[:, gi], enc_hi[:, gi])
                wl = truth(blo) - 0.05
                wh = truth(bhi) + 0.05
                gp = GPSnapshot(**{**gp.__dict__, "bound_boxes_lo": blo, "bound_boxes_hi": bhi,
                                   "bound_w_lo": np.minimum(wl, wh), "bound_w_hi": np.maximum(wl, wh)})
            events = ("goal and explore problems not certified: fallback plan",) if mode == "fallback" else ()
            rec = StepRecord(
                k=k, t=k * info.h, x=x.copy(), u=u, mode=mode, plan_inputs=np.array(us),
                tube_lo=tube_lo, tube_hi=tube_hi, enc_lo=enc_lo, enc_hi=enc_hi,
                predicted_lo=pred_lo, predicted_hi=pred_hi, x_next=x_next,
                contained=bool(np.all((pred_lo <= x_next) & (x_next <= pred_hi))),
                plant_path=path, unsafe_hit=False, gp_size=z_obs.shape[0],
                solve_time_s=0.01 + 0.001 * k, step_time_s=0.02 + 0.001 * k, solver_status="ok",
                cost=float(np.linalg.norm(x_next[list(info.plane)] - info.goal.center[list(info.plane)])),
                feasible=mode != "fallback", observation_z=z_new, observation_w=truth(z_new[None])[0],
                events=events, frame=_frame(k) if frames else None,
            )
            x = x_next
            yield rec, gp

    return info, gp0, gen()


def summary_of(records: list[StepRecord], interrupted: bool) -> dict:
    """A run summary like the loop's."""
    return {
        "steps": len(records),
        "interrupted": interrupted,
        "reached_goal": False,
        "containment_rate": float(np.mean([r.contained for r in records])) if records else None,
        "unsafe_hits": int(sum(r.unsafe_hit for r in records)),
    }


def main(argv: list[str] | None = None) -> int:
    """Run a slow fake run through the loggers; ``try/finally logger.end(summary)``."""
    from safemm.logging import (
        McapLogger,
        MultiLogger,
        RerunLogger,
        add_logging_args,
        default_blueprint,
        default_mcap_path,
        start_rerun,
    )

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--system", default="quadrotor")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--delay", type=float, default=0.0, help="sleep per step (s)")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    info, gp0, steps = fake_run(args.system, args.steps, frames=args.frames)
    loggers = []
    if not args.no_rrd:
        rec = start_rerun(args, f"safemm-{info.scenario}", default_blueprint(info, gp0))
        loggers.append(RerunLogger(rec, frames=args.frames, disconnect_on_end=not args.serve))
    if not args.no_mcap:
        loggers.append(McapLogger(args.mcap or default_mcap_path(info.scenario), frames=args.frames))
    logger = MultiLogger(loggers)
    records: list[StepRecord] = []
    interrupted = False
    try:
        logger.begin(info, gp0)
        print("STARTED", flush=True)
        for rec, gp in steps:
            logger.log_step(rec, gp)
            records.append(rec)
            print(f"STEP {rec.k}", flush=True)
            time.sleep(args.delay)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        logger.end(summary_of(records, interrupted))
    return 130 if interrupted else 0


# -- helpers shared by the logging tests --------------------------------------------------

RERUN = str(Path(sys.executable).with_name("rerun"))
"""The ``rerun`` command-line tool of this environment."""


def rrd_verify(path: str | Path) -> tuple[int, str]:
    """``rerun rrd verify PATH``: return code and combined output."""
    import subprocess

    out = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    return out.returncode, out.stdout + out.stderr


def rrd_entities(path: str | Path) -> dict[str, dict]:
    """Entities of the recording (not the blueprint) in an ``.rrd`` from ``rerun rrd print``.

    Returns ``{entity: {"rows": total rows, "columns": set of "Archetype:component"}}``.
    """
    import re
    import subprocess

    out = subprocess.run([RERUN, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    if out.returncode != 0:
        raise RuntimeError(f"rerun rrd print failed: {out.stderr[-2000:]}")
    pat = re.compile(r"^Chunk\(\S+\) with (\d+) rows \([^)]*\) - (/\S*) - data columns: \[(.*)\]$")
    ents: dict[str, dict] = {}
    for line in out.stdout.splitlines():
        m = pat.match(line.strip())
        if not m:
            continue
        rows, ent, cols = int(m.group(1)), m.group(2), set(m.group(3).split())
        if ent.startswith(("/view/", "/container/", "/viewport", "/time_panel", "/blueprint_panel", "/selection_panel", "/top_panel")):
            continue
        e = ents.setdefault(ent.lstrip("/"), {"rows": 0, "columns": set()})
        e["rows"] += rows
        e["columns"] |= cols
    return ents


def rrd_rows(path: str | Path, entity: str) -> list[dict]:
    """Rows of one entity of the recording in an ``.rrd`` (read with rerun's chunk reader),
    in step order: ``{"step": k or None (static), column: value, ...}`` with columns named
    ``"Archetype:component"`` (e.g. ``"TextLog:text"``, ``"Clear:is_recursive"``)."""
    import rerun as rr

    ent = "/" + entity.lstrip("/")
    rows = []
    for ch in rr.chunk.RrdReader(str(path)).stream():
        if ch.entity_path != ent:
            continue
        rb = ch.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names
                if n not in ("log_time", "time", "rerun.controls.RowId")}
        steps = cols.pop("step", [None] * rb.num_rows)
        for i in range(rb.num_rows):
            row = {"step": steps[i]}
            row.update({n: v[i] for n, v in cols.items() if v[i] is not None})
            rows.append(row)
    return sorted(rows, key=lambda r: -1 if r["step"] is None else r["step"])


def rrd_text_log(path: str | Path, entity: str = "log/events") -> list[tuple[int | None, str, str]]:
    """``(step, level, text)`` of every TextLog row of ``entity``."""
    out = []
    for row in rrd_rows(path, entity):
        if "TextLog:text" in row:
            out.append((row["step"], row["TextLog:level"][0], row["TextLog:text"][0]))
    return out


def mcap_messages(source, topic: str) -> list[tuple[int, object]]:
    """``(log_time, message)`` of every message on ``topic`` of an MCAP (path, bytes or
    binary file): JSON channels as dicts, protobuf channels (Foxglove schemas) as
    protobuf messages built from the file's own descriptors."""
    import io
    import json

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    if isinstance(source, (str, Path)):
        data = Path(source).read_bytes()
    elif isinstance(source, (bytes, bytearray)):
        data = bytes(source)
    else:
        source.seek(0)
        data = source.read()
    classes: dict[int, type] = {}
    out = []
    for schema, channel, msg in make_reader(io.BytesIO(data)).iter_messages(topics=[topic]):
        if channel.message_encoding == "json":
            out.append((msg.log_time, json.loads(msg.data)))
            continue
        if schema.id not in classes:
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        out.append((msg.log_time, classes[schema.id].FromString(msg.data)))
    return out


def record_fake(system: str, steps: int, rrd: Path | None, mcap, frames: bool = False, mjcf_path: str | None = None,
                interrupted: bool = False, **kw) -> tuple[RunInfo, GPSnapshot, list[tuple[StepRecord, GPSnapshot]], dict]:
    """Log a fake run to ``rrd`` (rerun file, if given) and ``mcap`` (path or file, if given).

    Returns ``(info, gp0, [(record, gp), ...], summary)``.
    """
    import rerun as rr

    from safemm.logging import McapLogger, MultiLogger, RerunLogger, default_blueprint

    info, gp0, it = fake_run(system, steps, frames=frames, mjcf_path=mjcf_path, **kw)
    loggers = []
    if rrd is not None:
        rec = rr.RecordingStream(f"test-{system}")
        rec.save(str(rrd), default_blueprint=default_blueprint(info, gp0))
        loggers.append(RerunLogger(rec))
    if mcap is not None:
        loggers.append(McapLogger(mcap))
    logger = MultiLogger(loggers)
    pairs = []
    logger.begin(info, gp0)
    for rec_, gp in it:
        logger.log_step(rec_, gp)
        pairs.append((rec_, gp))
    summary = summary_of([r for r, _ in pairs], interrupted)
    logger.end(summary)
    return info, gp0, pairs, summary


def same(a, b) -> bool:
    """Equal arrays (same shape, NaN equal to NaN), or both ``None``."""
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def assert_record_equal(r, s) -> None:
    """Every field of two StepRecords equal, except the frame."""
    for name in r.__dataclass_fields__:
        if name == "frame":
            continue
        va, vb = getattr(r, name), getattr(s, name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            assert same(va, vb), name
        elif isinstance(va, float) and isinstance(vb, float) and np.isnan(va):
            assert np.isnan(vb), name
        else:
            assert va == vb and type(va) is type(vb), name


def assert_gp_equal(g, h) -> None:
    """Every field of two GPSnapshots equal."""
    for name in g.__dataclass_fields__:
        va, vb = getattr(g, name), getattr(h, name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            assert same(va, vb), name
        else:
            assert va == vb, name


if __name__ == "__main__":
    import signal

    # Ctrl-C stops the fake run like a real one, also when it was started with SIGINT
    # ignored (a background job): what safemm.cli does for `safemm run`
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main())
