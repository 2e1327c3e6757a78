"""Running a campaign on Ray: long-lived worker actors, episodes as actor calls, rows
streamed to the results folder as they finish.

Local by default (``ray.init`` starts an embedded instance on this machine with
``workers`` CPUs); ``address="auto"`` or ``"HOST:PORT"`` joins an existing cluster, whose
nodes need ``safemm`` installed in the same Python. Each actor takes one CPU, loads the
compiled rollout kernels once (a one-step warm-up episode) and then runs one episode at a
time. A worker that dies mid-episode (killed, out of memory, a segfault in a native
library) or overruns ``spec.timeout_s`` is replaced by a new actor and its episode is run
again, up to ``spec.retries`` times; then the episode gets an error row. Nothing is lost:
an episode has a row, or is still to run.

SIGINT and SIGTERM stop the dispatch, write every finished row, compact the table and
return (``interrupted``); the episodes in flight are run again by the next invocation.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from safemm.campaign.episodes import run_episode
from safemm.campaign.results import ResultStore
from safemm.campaign.spec import CampaignSpec, spec_payload

__all__ = ["EpisodeWorker", "run_campaign", "CampaignRun", "todo_episodes"]


class EpisodeWorker:
    """The body of a worker actor: rebuilds the spec from its plain-data payload
    (:func:`~safemm.campaign.spec.spec_payload`), loads the kernels once, runs episodes."""

    def __init__(self, payload: dict) -> None:
        from safemm.campaign.spec import spec_from_payload

        os.environ.setdefault("MUJOCO_GL", "egl")
        self.spec = spec_from_payload(payload)
        self.warmup_s = self._warm_up()

    def _warm_up(self) -> float:
        """Load (or compile) the rollout kernels: one step of the base task on its ODE
        plant (cheap to build; the kernels depend on the system, not the plant)."""
        from threadpoolctl import threadpool_limits

        from safemm.loop import make_scenario_plant, run_scenario

        t0 = time.perf_counter()
        base = self.spec.base
        scn = dataclasses.replace(base, max_steps=1)
        if scn.plant != "ode":
            scn = dataclasses.replace(scn, plant="ode", scene=None, physics_dt=None,
                                      truth="reference_ice" if base.system == "car" else
                                      ("reference_wind" if base.truth == "scene" else base.truth))
        system = scn.system_obj()
        # the scenario's own ODE plant: its truth (a user's function, "data", a built-in)
        plant = make_scenario_plant(scn, system)
        with threadpool_limits(1):
            run_scenario(scn, plant=plant, progress=False)
        return time.perf_counter() - t0

    def info(self) -> dict:
        """Process id, host and warm-up time of this worker."""
        import socket

        return {"pid": os.getpid(), "host": socket.gethostname(), "warmup_s": self.warmup_s}

    def run(self, index: int) -> dict:
        """Run one episode; returns its row."""
        return run_episode(self.spec, index)


@dataclasses.dataclass
class CampaignRun:
    """What one invocation of :func:`run_campaign` did."""

    folder: Path
    """The results folder."""
    total: int
    """Episodes in the campaign."""
    done_before: int
    """Episodes that already had a row."""
    ran: int = 0
    """Rows written by this invocation."""
    errors: int = 0
    """Error rows written by this invocation."""
    retried: int = 0
    """Episodes re-run after a worker crash or a timeout."""
    interrupted: bool = False
    """Whether SIGINT / SIGTERM stopped the run."""
    wall_s: float = 0.0
    """Wall time of the invocation (s)."""
    workers: int = 0
    """Worker actors started."""
    warmup_s: float = 0.0
    """Longest worker warm-up (s)."""

    @property
    def remaining(self) -> int:
        """Episodes without a row after this invocation."""
        return self.total - self.done_before - self.ran


def todo_episodes(spec: CampaignSpec, store: ResultStore, *, retry_errors: bool = False,
                  limit: int | None = None) -> list[int]:
    """Episodes still to run: those without a row (and, with ``retry_errors``, those
    whose row is an error), at most ``limit``."""
    done = store.finished(include_errors=not retry_errors)
    todo = [i for i in range(spec.episodes) if i not in done]
    return todo if limit is None else todo[: max(0, int(limit))]


class _Progress:
    """One status line on stderr: done / total, errors, rate and ETA."""

    def __init__(self, total: int, done: int, enabled: bool) -> None:
        self.total, self.start_done, self.enabled = total, done, enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.last = 0.0

    def update(self, done: int, errors: int, running: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < (0.5 if self.tty else 30.0):
            return
        self.last = now
        new = done - self.start_done
        rate = new / max(now - self.t0, 1e-9)
        left = self.total - done
        eta = f"{left / rate / 60:.1f} min" if rate > 0 else "?"
        width = 30
        fill = int(width * done / max(self.total, 1))
        line = (f"[{'#' * fill}{'.' * (width - fill)}] {done}/{self.total} episodes, "
                f"{errors} errors, {running} running, {rate * 3600:.0f}/h, ETA {eta}")
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


class _Stop:
    """SIGINT / SIGTERM set a flag (main thread only); a second SIGINT raises."""

    def __init__(self) -> None:
        self.flag = False
        self.signum: int | None = None
        self._old: dict = {}

    def __enter__(self) -> _Stop:
        self.install()
        return self

    def install(self) -> None:
        """(Re)install the handlers; called again after ``ray.init``, which installs its
        own SIGTERM handler (one that exits at once)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old = signal.signal(sig, self._handle)
                self._old.setdefault(sig, old)

    def _handle(self, signum, _frame) -> None:
        if self.flag and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.flag, self.signum = True, signum

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _lock(folder: Path) -> Path:
    lock = folder / ".lock"
    if lock.is_file():
        try:
            pid = int(lock.read_text().strip() or 0)
        except ValueError:
            pid = 0
        alive = False
        if pid > 0:
            try:
                os.kill(pid, 0)
                alive = pid != os.getpid()
            except OSError:
                alive = False
        if alive:
            raise RuntimeError(f"{folder} is being written by process {pid} (remove {lock} if not)")
    lock.write_text(str(os.getpid()))
    return lock


def _init_ray(address: str | None, workers: int | None):
    import ray

    if ray.is_initialized():
        return ray, False
    env = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False,
              runtime_env={"env_vars": env})
    if address is None:  # "local": a new instance even if `ray start` left a cluster
        ray.init(address="local", num_cpus=workers or os.cpu_count() or 1, **kw)
    else:
        ray.init(address=address, **kw)
    return ray, True


def run_campaign(
    spec: CampaignSpec,
    folder: str | Path,
    *,
    address: str | None = None,
    workers: int | None = None,
    limit: int | None = None,
    retry_errors: bool = False,
    progress: bool = True,
    flush_every_s: float = 5.0,
    on_event: Callable[..., None] | None = None,
) -> CampaignRun:
    """Run the episodes of ``spec`` that have no row yet in ``folder`` on Ray.

    Parameters
    ----------
    spec : CampaignSpec
    folder : str or Path
        Results folder (:class:`~safemm.campaign.results.ResultStore`); claimed for
        ``spec`` (an error if it holds another campaign).
    address : str, optional
        Ray cluster address (``"auto"``, ``"HOST:PORT"``); None starts a local instance.
        An already initialised Ray is used as it is.
    workers : int, optional
        Worker actors (one CPU each); default: the CPUs of the local instance or cluster.
    limit : int, optional
        Run at most this many new episodes (a chunk); the next invocation resumes.
    retry_errors : bool
        Also re-run episodes whose row is an error.
    progress : bool
        Status line with the ETA on stderr.
    flush_every_s : float
        Write the finished rows at least this often (s).
    on_event : callable, optional
        ``on_event(kind, **data)`` for ``"worker"`` (pid, host, warmup_s),
        ``"dispatch"`` (episode, attempt, pid), ``"row"`` (row), ``"crash"`` (episode,
        attempt, pid, error).

    Returns
    -------
    CampaignRun
    """
    t_start = time.perf_counter()
    folder = Path(folder)
    store = ResultStore(folder)
    store.bind(spec)
    lock = _lock(folder)
    emit = on_event or (lambda kind, **data: None)
    try:
        todo = todo_episodes(spec, store, retry_errors=retry_errors, limit=limit)
        run = CampaignRun(folder, spec.episodes, len(store.finished(include_errors=not retry_errors)))
        if not todo:
            store.compact()
            run.wall_s = time.perf_counter() - t_start
            return run
        with _Stop() as stop:
            _dispatch(spec, store, todo, run, stop, address, workers, progress,
                      flush_every_s, emit)
        store.compact()
        run.wall_s = time.perf_counter() - t_start
        return run
    finally:
        lock.unlink(missing_ok=True)


def _dispatch(spec, store, todo, run, stop, address, workers, progress, flush_every_s, emit):
    ray, owned = _init_ray(address, workers)
    stop.install()
    from ray.exceptions import RayActorError, RayError, RayTaskError

    n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    n = max(1, min(n, len(todo)))
    payload = spec_payload(spec)
    Remote = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(EpisodeWorker)
    actors: dict[int, tuple] = {}  # slot -> (actor, pid)
    next_slot = [0]

    def new_actor():
        a = Remote.remote(payload)
        slot = next_slot[0]
        next_slot[0] += 1
        return slot, a

    def start(count):
        pending = [new_actor() for _ in range(count)]
        try:
            infos = ray.get([a.info.remote() for _, a in pending])
        except RayError as exc:  # the warm-up failed: no episode could run either
            for _, a in pending:
                ray.kill(a, no_restart=True)
            raise RuntimeError(f"a campaign worker failed to start (warm-up of "
                               f"{spec.base.name!r}): {_root_cause(exc)}") from exc
        for (slot, a), info in zip(pending, infos):
            actors[slot] = (a, info["pid"])
            run.workers += 1
            run.warmup_s = max(run.warmup_s, float(info["warmup_s"]))
            emit("worker", **info)

    queue = list(todo)
    attempts: dict[int, int] = {}
    inflight: dict = {}  # ref -> (episode, slot, t_dispatch)
    buffer: list[dict] = []
    last_flush = time.monotonic()
    bar = _Progress(run.total, run.done_before, progress)
    try:
        start(n)
        while (queue or inflight) and not stop.flag:
            busy = {slot for _, slot, _ in inflight.values()}
            for slot in [s for s in actors if s not in busy]:
                if not queue:
                    break
                ep = queue.pop(0)
                attempts[ep] = attempts.get(ep, 0) + 1
                actor, pid = actors[slot]
                inflight[actor.run.remote(ep)] = (ep, slot, time.monotonic())
                emit("dispatch", episode=ep, attempt=attempts[ep], pid=pid)
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
            crashed: list[tuple[int, int, str]] = []
            for ref in ready:
                ep, slot, _t = inflight.pop(ref)
                try:
                    row = ray.get(ref)
                except RayTaskError as exc:  # raised outside the episode's own guard
                    row = _error_row(spec, ep, f"worker raised: {exc}".splitlines()[0], attempts[ep])
                except (RayActorError, RayError) as exc:
                    crashed.append((ep, slot, f"{type(exc).__name__}: {str(exc).splitlines()[0]}"))
                    continue
                row["attempts"] = attempts[ep]
                buffer.append(row)
                run.ran += 1
                run.errors += row["status"] != "ok"
                emit("row", row=row)
            if spec.timeout_s is not None:
                now = time.monotonic()
                for ref, (ep, slot, t) in list(inflight.items()):
                    if now - t > spec.timeout_s:
                        inflight.pop(ref)
                        ray.kill(actors[slot][0], no_restart=True)
                        crashed.append((ep, slot, f"episode exceeded timeout_s = {spec.timeout_s} s"))
            if crashed:
                time.sleep(0.2)  # a signal that killed the workers reaches us first
                if stop.flag:
                    break
            for ep, slot, why in crashed:
                pid = actors.pop(slot)[1]
                emit("crash", episode=ep, attempt=attempts[ep], pid=pid, error=why)
                if attempts[ep] <= spec.retries:
                    run.retried += 1
                    queue.insert(0, ep)
                else:
                    buffer.append(_error_row(
                        spec, ep, f"worker died {attempts[ep]} times; last: {why}", attempts[ep]))
                    run.ran += 1
                    run.errors += 1
                start(1)
            if buffer and (time.monotonic() - last_flush >= flush_every_s or not (queue or inflight)):
                store.append(buffer)
                buffer.clear()
                last_flush = time.monotonic()
            bar.update(run.done_before + run.ran, run.errors, len(inflight))
        run.interrupted = stop.flag
    except KeyboardInterrupt:
        run.interrupted = True
    finally:
        store.append(buffer)
        bar.update(run.done_before + run.ran, run.errors, 0, force=True)
        bar.close()
        for actor, _pid in actors.values():
            try:
                ray.kill(actor, no_restart=True)
            except (RayError, ValueError):
                pass
        if owned:
            ray.shutdown()


def _root_cause(exc: BaseException) -> str:
    """The one line that says why: the last ``SomeError: message`` line of a (remote)
    traceback, else its last non-empty line."""
    import re

    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    errs = [ln for ln in lines if re.match(r"^[\w.]*(Error|Exception|Exit)\b", ln)]
    return (errs[-1] if errs else lines[-1] if lines else type(exc).__name__)[:600]


def _error_row(spec: CampaignSpec, index: int, text: str, attempts: int) -> dict:
    from datetime import UTC, datetime

    from safemm.campaign.episodes import draw_params, params_fields

    row = params_fields(spec, draw_params(spec, index))
    row.update(status="error", error=text, attempts=attempts, worker=None,
               finished_at=datetime.now(UTC).isoformat(timespec="seconds"))
    return row
