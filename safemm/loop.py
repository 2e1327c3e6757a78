"""Algorithm 1 in closed loop: the controller, the plant and the learner, step by step.

    controller = SafeController(planner, safety, ...)   # Pi_0 = all safety actions
    decision = controller.step(x, bound, gp)           # goal, explore or fallback
    outcome = plant.step(decision.action)              # hold for h (or feedback)
    gp.update(outcome.z_obs, outcome.w_obs)            # one observation per step

:func:`run_scenario` wires a :class:`~safemm.scenario.Scenario` into that loop, streams
every step to the loggers and returns the run's summary.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from safemm.box import Box
from safemm.interrupts import StepBoundary
from safemm.planner import CostSpec, Planner, PlanResult, SearchConfig
from safemm.reach import Tube, intersects_any
from safemm.records import GPSnapshot, RunInfo, StepRecord
from safemm.safety import make_safety, wrap_angle
from safemm.tables import TabulatedBound

__all__ = ["SAFETY", "Decision", "SafeController", "Episode", "build_episode", "run_scenario",
           "wrap_state", "align_periodic"]

SAFETY = None
"""Marker of a safety action ``pi_safe`` inside a saved plan."""


@dataclass(frozen=True)
class Decision:
    """What Algorithm 1 decided at one step."""

    mode: str
    """``"goal"``, ``"explore"`` or ``"fallback"``."""
    action: np.ndarray | Callable
    """Input held for the step, or the safety feedback law (``hold == "continuous"``)."""
    plan: list
    """The plan ``Pi_k`` in force (arrays, and :data:`SAFETY` for safety actions)."""
    result: PlanResult | None
    """The solve that produced a new plan this step (None when none did)."""
    tried: tuple[PlanResult, ...]
    """Every solve of this step (goal, then explore)."""
    solve_s: float
    """Planning time of the step (s)."""
    events: tuple[str, ...]
    certificate: object | None = None
    """The return certificate of the plan in force (:mod:`safemm.certify`), if any."""
    safety_offset: float | None = None
    """When this step applies ``pi_safe`` from a certified plan: the time since the plan's
    end at which the step ends (s), where the certificate's box predicts the state."""
    law: Callable | None = None
    """The safety law the plan's :data:`SAFETY` entries stand for this step."""
    voided: str | None = None
    """Why no certificate is in force, when :meth:`SafeController.void` dropped it."""
    held: str | None = None
    """When this step's certified plan only holds the vehicle where it is (a climb at rest
    that does not accelerate): why no move nearer the goal was certified."""


class SafeController:
    """Algorithm 1 (section IV-B).

    Parameters
    ----------
    planner : Planner
        Both MPC problems (eq. (12)).
    safety : callable
        ``pi_safe`` (:mod:`safemm.safety`).
    """

    def __init__(self, planner: Planner, safety, *, start_certificate=None,
                 terminal_certificate=None) -> None:
        self.planner = planner
        self.safety = safety
        self.plan: list = [SAFETY] * planner.horizon  # line 1: Pi_0 = {pi_safe, ...}
        self.committed = False
        self.last_mode: str | None = None
        self._best: dict[str, np.ndarray] = {}  # last best sequence of each problem
        self.terminal_certificate = terminal_certificate
        # the certificate of the plan in force, and the safety steps run after its end
        self.certificate = start_certificate
        self._since_end = 0
        # the law of a certificate dropped by void() (held until a new one is in force),
        # and why it was dropped
        self._held_law = None
        self.voided: str | None = None
        # why the last station step's climb only holds (Decision.held)
        self._held_why: str | None = None
        # steps the law of the certificate in force (or held) has been applied
        self._law_steps = 0

    def void(self, why: str) -> None:
        """Drop every guarantee computed under the band in force: the certificate of the
        plan in force and a goal plan being executed whole (an observation outside the
        band falsified their assumption). The safety law of the dropped certificate (a
        station's hover law) keeps being applied, now uncertified, and the saved plan is
        replaced by safety actions, until a plan certified under the new band is found."""
        if self.certificate is not None:
            self._held_law = getattr(self.certificate, "controller", None) or self._held_law
        self.certificate = None
        self.committed = False
        self.plan = [SAFETY] * self.planner.horizon
        self._since_end = 0
        self.voided = why

    def step(self, x, bound, sd_fn=None) -> Decision:
        """One pass of lines 3-11 of Algorithm 1 from the measured state ``x``."""
        t0 = time.perf_counter()
        events: list[str] = []
        tried: list[PlanResult] = []
        result = None
        if self.committed:
            # a certified goal plan is being executed whole (line 5); no more planning
            self.plan = self.plan[1:] + [SAFETY]
            if self.plan[0] is SAFETY:
                # the plan is spent without the goal box reached (possible only outside
                # the band's confidence): plan again
                self.committed = False
                events.append("goal plan executed without reaching the goal; planning again")
        if self.committed:
            mode = "goal"
        else:
            warm = self._warm()
            res = self.planner.solve(  # line 3
                x, bound, "goal", sd_fn=sd_fn, warm=self._shifted("goal", warm), seeds=[warm]
            )
            tried.append(res)
            self._best["goal"] = res.inputs
            if res.feasible:
                self.plan, self.committed, mode, result = list(res.inputs), True, "goal", res
                self.certificate, self._since_end = None, 0
                self._held_law, self.voided = None, None
                events.append(f"goal plan certified (cost {res.cost:.3g}); executing it whole")
            else:
                res = self._station_step(x, bound)
                if res is None:
                    res = self.planner.solve(  # line 7
                        x, bound, "explore", sd_fn=sd_fn, warm=warm,
                        seeds=[self._shifted("explore", None)],
                    )
                    self._best["explore"] = res.inputs
                else:
                    text = res.certificate.controller.station_text
                    events.append(text if text.startswith("climb") else f"station step to {text}")
                    if self._held_why:
                        events.append(f"holding: {self._held_why}")
                tried.append(res)
                if res.feasible:
                    # line 9 (a station step's plan has no actions: its law from now on)
                    self.plan = list(res.inputs) or [SAFETY] * self.planner.horizon
                    mode, result = "explore", res
                    self.certificate = (res.certificate if res.certificate is not None
                                        else self.terminal_certificate)
                    self._since_end = 0
                    self._law_steps = 0
                    self._held_law, self.voided = None, None
                else:
                    self.plan = self.plan[1:] + [SAFETY]  # line 11
                    mode = "fallback"
                    events.append(
                        f"goal and explore infeasible (violation {res.violation:.3g}); "
                        "shifting the saved plan"
                    )
        if mode != self.last_mode:
            events.append(f"mode {self.last_mode} -> {mode}")
        self.last_mode = mode
        first = self.plan[0]
        # the law the certificate in force holds for (a station's hover law), else that of
        # a certificate void() dropped, else pi_safe
        law = getattr(self.certificate, "controller", None) or self._held_law or self.safety
        action = law if first is SAFETY else np.asarray(first, float)
        offset = None
        if first is SAFETY:
            self._since_end += 1
            offset = self._since_end * self.planner.h
            if hasattr(law, "clocked"):
                # a law tracking a reference (safemm.climb): its time runs from its
                # certificate's start, whatever void() dropped since
                t_law = self._law_steps * self.planner.h
                action, law = law.clocked(t_law), law.at(t_law)
            self._law_steps += 1
        if first is SAFETY and getattr(law, "hold", "step") == "step":
            action = law(x)
        held = self._held_why if result is not None and mode == "explore" else None
        return Decision(mode, action, list(self.plan), result, tuple(tried),
                        time.perf_counter() - t0, tuple(events), self.certificate, offset,
                        law=law, voided=self.voided if self.certificate is None else None,
                        held=held)

    def _station_step(self, x, bound) -> PlanResult | None:
        """With moving stations (:meth:`safemm.hover.StationCertifier.advance`): the
        explore step of a plan of no actions, whose certified return set (the invariant set
        of a station nearer the goal) holds ``x``; None when no such station is certified."""
        advance = getattr(self.planner.certifier, "advance", None)
        if advance is None:
            return None
        t0 = time.perf_counter()
        law = getattr(self.certificate, "controller", None)
        here = getattr(law, "station", None)
        if here is None:
            here = (float(x[0]), float(x[2]))
        cert = None
        self._held_why = None
        if getattr(self.planner.certifier, "climb_design", None) is not None:
            if hasattr(law, "reference"):
                p, v = law.reference(self._law_steps * self.planner.h)
            elif self.certificate is not None:
                p, v = np.asarray(here, float), np.zeros(2)
            else:
                p, v = np.array([x[0], x[2]], float), np.zeros(2)
            from safemm import climb

            cert, note = climb.climb(self.planner.certifier, bound, x, p, v,
                                     self.planner.goal, self.planner.h)
            legs = getattr(getattr(cert, "controller", None), "legs", ())
            if legs and not np.any(legs[0].a) and not np.any(legs[0].v0):
                self._held_why = note or "the climb nearest the goal holds"
        if cert is None:
            cert, _ = advance(bound, x, here, self.planner.goal,
                              held=self.certificate is not None)
        if cert is None:
            return None
        m = self.planner.input_box.lo.shape[0]
        return PlanResult("explore", np.zeros((0, m)), None, True, "station step", 0, 0.0, 0.0,
                          time.perf_counter() - t0, 0, certificate=cert)

    def _shifted(self, mode: str, default):
        """The last best sequence of ``mode``'s problem shifted by one step."""
        best = self._best.get(mode)
        if best is None:
            return default
        return np.vstack([best[1:], best[-1:]])

    def _warm(self):
        """The saved plan shifted by one, as the search's starting point."""
        rest = [p for p in self.plan[1:] if p is not SAFETY]
        if not rest:
            return None
        seq = rest + [rest[-1]] * (self.planner.horizon - len(rest))
        return np.array(seq)


@dataclass
class Episode:
    """Everything a run needs, built from a scenario by :func:`build_episode`."""

    scenario: object
    system: object
    plant: object
    gp: object
    planner: Planner
    controller: SafeController
    info: RunInfo
    domain: Box
    cells: tuple[int, ...]
    certifier: object | None = None
    """The :class:`~safemm.certify.ReturnCertifier` of the safety controller, if any."""
    predictor: object | None = None
    """A certifier in the state's own coordinates for the feedback law's sound one-step
    tubes (the prediction a fallback step is checked against), if the law has a model."""


def _table_cells(domain: Box, cells) -> tuple[int, ...]:
    if cells is not None:
        return tuple(int(c) for c in np.broadcast_to(cells, (domain.dim,)))
    return (2000,) if domain.dim == 1 else (120, 120)


def make_truth(name: str, seed: int | None = None):
    """The ground truth named by a scenario (None for ``"scene"``: the MJCF embodies it);
    a user truth ``"file.py:attr"`` / ``"module:attr"`` is that callable."""
    from safemm.plants import RandomWind, ReferenceWind, reference_ice
    from safemm.scenario import is_user_spec, load_user_object

    if is_user_spec(name):
        return load_user_object(name, "truth")

    if name == "reference_ice":
        return reference_ice()
    if name == "reference_wind":
        return ReferenceWind()
    if name == "random_wind":
        return RandomWind(seed)
    if name == "scene":
        return None
    raise ValueError(f"unknown truth {name!r}")


def make_scenario_plant(scn, system):
    """The plant of a scenario (its kind, truth, scene and physics step)."""
    from safemm.plants import make_plant
    from safemm.plants.ode import ODE_POLICY_DT

    if scn.truth == "data":
        from safemm.plants.truthdata import plant_with_truth, truth_from_data

        truth = truth_from_data(scn.truth_data, q=len(system.gp_inputs), p=system.p)
        return plant_with_truth(scn, system, truth)
    kw = {"system": system} if scn.plant == "ode" or system.name not in ("car", "quadrotor") else {}
    if scn.plant == "ode" and system.name == "quadrotor":
        kw["policy_dt"] = ODE_POLICY_DT
    return make_plant(
        scn.plant,
        system.name,
        h=scn.h,
        truth=make_truth(scn.truth, scn.truth_seed),
        scene=scn.scene,
        physics_dt=scn.physics_dt,
        **kw,
    )


def build_episode(scn, *, plant=None) -> Episode:
    """Build the system, plant, learner, planner and controller of a scenario."""
    from safemm.gp import GPLearner

    system = scn.system_obj()
    own_plant = plant is None
    if own_plant:
        plant = make_scenario_plant(scn, system)
    g = scn.gp
    gp = GPLearner(
        sigma_f=g.sigma_f,
        length_scale=g.length_scale,
        sigma_n=g.sigma_n,
        beta=g.beta,
        domain_lo=g.domain_lo,
        domain_hi=g.domain_hi,
        cells=g.cells,
        mode=g.bound,
        novelty=g.novelty,
    )
    z0 = np.array(scn.initial_observations, dtype=float)
    gp.fit(z0, np.array([plant.observe_at(z) for z in z0]))
    domain = Box(g.domain_lo, g.domain_hi)
    c = scn.cost
    p = scn.planner
    planner = Planner(
        system=system,
        h=scn.h,
        horizon=scn.horizon,
        substeps=scn.substeps,
        goal=scn.goal,
        safe=scn.terminal if scn.terminal is not None else scn.safe,
        unsafe=tuple(scn.unsafe),
        input_box=scn.input_box,
        cost=CostSpec(c.explore, c.goal_dims, c.explore_dims, c.alpha, c.altitude_index,
                      c.distance),
        search=SearchConfig(
            candidates=p.candidates,
            iterations=p.iterations,
            elite=p.elite,
            integrator=p.integrator,
            polish_candidates=p.polish_candidates,
            polish_iterations=p.polish_iterations,
        ),
        residual=_residual(scn),
        seed=scn.seed,
    )
    safety = _make_safety(scn, system, gp, plant, own_plant)
    certifier, start_cert, terminal_cert = _certification(scn, system, safety, gp, domain, planner)
    controller = SafeController(planner, safety, start_certificate=start_cert,
                                terminal_certificate=terminal_cert)
    from safemm.scenario import scenario_to_dict, system_planes

    plane, extra = system_planes(system)

    info = RunInfo(
        scenario=scn.name,
        plant=scn.plant,
        system=system.name,
        state_names=system.state_names,
        state_units=system.state_units,
        input_names=system.input_names,
        input_units=system.input_units,
        disturbance_names=system.disturbance_names,
        gp_inputs=system.gp_inputs,
        h=scn.h,
        horizon=scn.horizon,
        substeps=scn.substeps,
        safe=scn.safe,
        goal=scn.goal,
        unsafe=tuple(scn.unsafe),
        input_box=scn.input_box,
        x0=np.array(scn.x0, float),
        beta=g.beta,
        plane=plane,
        extra_planes=extra,
        config=scenario_to_dict(scn),
        mjcf_path=_scene_path(plant),
    )
    predictor = None
    if hasattr(safety, "closed_loop"):
        from safemm.certify import ReturnCertifier

        try:
            predictor = ReturnCertifier(system, safety, scn.unsafe, scn.safe, tau=scn.h / 4,
                                        t_max=scn.h, coordinates="identity",
                                        residual=_residual(scn))
        except ValueError:
            # a law the certifier cannot treat (unstable linearisation, ...) still runs
            # with certify = false, only without a predicted box on its own steps
            if scn.safety.certify:
                raise
            predictor = None
    return Episode(scn, system, plant, gp, planner, controller, info, domain,
                   _table_cells(domain, g.cells), certifier, predictor)


def _residual(scn) -> np.ndarray | None:
    """The scenario's model-error bound as an array, or None."""
    return None if scn.planner.residual is None else np.asarray(scn.planner.residual, float)


def _certification(scn, system, safety, gp, domain, planner):
    """The certifier of the scenario's safety controller, wired into the planner, and the
    certificates of the start state and of a user's terminal box (a ``ValueError`` naming
    the reason when the terminal box cannot be certified)."""
    from safemm.certify import ReturnCertifier

    cfg = scn.safety
    if not cfg.certify:
        return None, None, None
    lo, hi = scn.safe.lo.copy(), scn.safe.hi.copy()
    gi = list(system.gp_inputs)
    lo[gi], hi[gi] = domain.lo, domain.hi
    region = Box(lo, hi)
    if _stations(scn, system):
        from safemm.climb import ClimbDesign
        from safemm.hover import StationCertifier

        certifier = StationCertifier(system, scn.input_box, scn.unsafe, region,
                                     design=safety.design, residual=_residual(scn),
                                     climb=ClimbDesign() if cfg.climb else None)
    else:
        certifier = ReturnCertifier(system, safety, scn.unsafe, scn.safe,
                                    residual=_residual(scn), tau=cfg.tau, t_max=cfg.t_max)
    bound = _gp_bound(scn, gp, domain, _table_cells(domain, scn.gp.cells))
    x0 = np.asarray(scn.x0, float)
    start = certifier.certify(bound, x0[None], x0[None])[0]
    certifier.start_reason = None if start.certified else start.reason
    terminal = None
    if scn.terminal is not None:
        terminal = certifier.certify(bound, scn.terminal.lo[None], scn.terminal.hi[None])[0]
        if not terminal.certified:
            raise ValueError(
                f"the terminal box {scn.terminal!r} cannot be certified as a return set of the "
                f"safety controller: {terminal.reason}"
            )
    else:
        planner.certifier = certifier
        planner.certify_top = cfg.top
        planner.library = cfg.library
        # explore plans end where the learner's bound is meaningful: the GP's domain on
        # its inputs, the safe box on the other components
        planner.region = region
    return certifier, (start if start.certified else None), terminal


def _stations(scn, system) -> bool:
    """Whether the scenario's return sets are the quadrotor's moving stations
    (``safety.returns``, :mod:`safemm.hover`)."""
    cfg = scn.safety
    builtin_quad = system.name == "quadrotor" and cfg.controller is None
    if cfg.returns == "stations" and not builtin_quad:
        raise ValueError("safety.returns = 'stations' needs the quadrotor's built-in "
                         "controller (safemm.hover)")
    return cfg.certify and builtin_quad and cfg.returns in ("auto", "stations")


def _hover_target(scn, margin: float) -> np.ndarray:
    """The quadrotor's default hover point: in the safe box shrunk by ``margin`` on
    ``(y, z)``, the point farthest from every unsafe box (a 41 x 41 grid), the nearest to
    the start among equally far ones."""
    lo, hi = scn.safe.lo[[0, 2]].copy(), scn.safe.hi[[0, 2]].copy()
    x0 = np.asarray(scn.x0, float)[[0, 2]]
    lo = np.where(np.isfinite(lo), lo, x0 - 10.0)
    hi = np.where(np.isfinite(hi), hi, x0 + 10.0)
    m = np.minimum(0.5 * (hi - lo), margin)
    axes = [np.linspace(lo[i] + m[i], hi[i] - m[i], 41) for i in range(2)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    clearance = np.full(len(pts), np.inf)
    for b in scn.unsafe:
        blo, bhi = b.lo[[0, 2]], b.hi[[0, 2]]
        gap = np.maximum(np.maximum(blo - pts, pts - bhi), 0.0)
        clearance = np.minimum(clearance, np.linalg.norm(gap, axis=1))
    best = clearance >= np.max(clearance) - 1e-9
    d0 = np.where(best, np.linalg.norm(pts - x0, axis=1), np.inf)
    return pts[int(np.argmin(d0))]


def _make_safety(scn, system, gp, plant, own_plant=True):
    """The scenario's safety controller, fixed for the whole run: one generated from the
    declared model (``safety.controller = "auto"``, :func:`safemm.autolaw.tuned_auto_law`,
    scored by :func:`_auto_score`; ``"auto-brake"``, :func:`safemm.autobrake.brake_law`),
    a user's
    (``safety.controller``, :func:`safemm.safety.user_safety`; an ODE plant built here
    samples a feedback law every ``sample_dt``), or the built-in one: the quadrotor's
    hover target (``safety.target``, else :func:`_hover_target`) and its wind
    feed-forward, the initial GP mean there."""
    if scn.safety.controller == "auto":
        from safemm.autolaw import tuned_auto_law
        from safemm.safety import user_safety

        dt = getattr(plant, "policy_dt", None) or getattr(plant, "dt", None) or 0.01
        law, _ = tuned_auto_law(system, scn, gp, _auto_score(scn, system, gp), sample_dt=dt)
        return user_safety(law, system, scn, gp)
    if scn.safety.controller == "auto-brake":
        from safemm.autobrake import brake_law
        from safemm.safety import user_safety

        dt = getattr(plant, "policy_dt", None) or getattr(plant, "dt", None) or 0.01
        return user_safety(brake_law(system, scn, gp, sample_dt=dt), system, scn, gp)
    if scn.safety.controller is not None:
        from safemm.safety import user_safety
        from safemm.scenario import load_user_object

        obj = load_user_object(scn.safety.controller, "safety.controller")
        safety = user_safety(obj, system, scn, gp)
        if safety.hold == "continuous":
            dt = float(safety.sample_dt)
            if own_plant and hasattr(plant, "policy_dt"):
                plant.policy_dt = dt
            elif hasattr(plant, "dt") and dt > 0 and abs(plant.dt - dt) > 1e-9 * dt:
                raise ValueError(
                    f"safety.controller = {scn.safety.controller!r}: sample_dt = {dt:g} s, but "
                    f"the plant samples the law every physics step of {plant.dt:g} s"
                )
        return safety
    if system.name != "quadrotor":
        return make_safety(system, scn.h, scn.input_box, scn.safe)
    s = scn.safety
    dt = getattr(plant, "policy_dt", None) or getattr(plant, "dt", None)
    if not dt:
        from safemm.plants.ode import ODE_POLICY_DT

        dt = ODE_POLICY_DT
    if _stations(scn, system):
        # the hover law at the start (returns are certified at moving stations; this is
        # the law of the start station when its set is not certified)
        from safemm.hover import HoverDesign, hover_law

        x0 = np.asarray(scn.x0, float)
        wind_ff = gp.predict(np.array([[x0[2]]]))[0][0]
        design = HoverDesign(a_g=system.params.a_g, sample_dt=float(dt))
        return hover_law((x0[0], x0[2]), wind_ff, design, scn.input_box)
    if s.target is not None:
        target = np.asarray(s.target, float)
    else:
        target = _hover_target(scn, s.margin)
    wind_ff = gp.predict(np.array([[target[1]]]))[0][0]
    # the period at which the plant samples the law: its feedback period or physics step
    return make_safety(system, scn.h, scn.input_box, scn.safe, wind_ff=wind_ff, target=target,
                       sample_dt=dt)


def _auto_score(scn, system, gp):
    """``certify(law, states)`` for :func:`safemm.autolaw.tuned_auto_law`: which states
    the scenario's certifier proves a return from, under the first GP bound (all False
    with ``certify = false``: the first design is taken)."""
    from safemm.certify import ReturnCertifier

    domain = Box(np.asarray(scn.gp.domain_lo, float), np.asarray(scn.gp.domain_hi, float))
    bound = _gp_bound(scn, gp, domain, _table_cells(domain, scn.gp.cells))

    def certify(law, states):
        if not scn.safety.certify:
            return np.zeros(len(states), bool)
        cert = ReturnCertifier(system, law, scn.unsafe, scn.safe, residual=_residual(scn),
                               tau=scn.safety.tau, t_max=scn.safety.t_max)
        return np.array([c.certified for c in cert.certify(bound, states, states)])

    return certify


def _scene_path(plant) -> str | None:
    scene = getattr(plant, "scene", None)
    if scene is None:
        return None
    from safemm.plants.paths import model_path

    return str(model_path(scene))


def _gp_bound(scn, gp, domain: Box, cells):
    """The disturbance bound of a scenario's learner: cell tables of the certified GP
    bound (compiled rollout), or the GP itself in reference mode (the paper's sampling)."""
    if scn.gp.bound == "reference":
        return gp
    return TabulatedBound.from_bound(gp, domain, cells)


def _bound_for(ep: Episode):
    """The disturbance bound the planner uses this step (:func:`_gp_bound`)."""
    return _gp_bound(ep.scenario, ep.gp, ep.domain, ep.cells)


def _snapshot(ep: Episode, tube_lo, tube_hi, bound) -> GPSnapshot:
    snap = ep.gp.snapshot()
    truth = np.asarray(ep.plant.truth(snap.grid), float).reshape(snap.mean.shape)
    idx = list(ep.system.gp_inputs)
    blo = bhi = wlo = whi = None
    if tube_lo is not None and np.all(np.isfinite(tube_lo)):
        blo, bhi = tube_lo[:, idx], tube_hi[:, idx]
        wlo, whi = bound.box_bounds(blo, bhi)
    return GPSnapshot(snap.grid, snap.grid_shape, snap.mean, snap.sd, snap.beta, truth,
                      snap.z_obs, snap.w_obs, blo, bhi, wlo, whi)


def _percentile(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


class _Progress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled = total, enabled and sys.stderr.isatty()

    def update(self, k: int, mode: str, solve_s: float) -> None:
        if self.enabled:
            done = int(30 * (k + 1) / self.total)
            sys.stderr.write(
                f"\r[{'#' * done}{'.' * (30 - done)}] step {k + 1}/{self.total} "
                f"{mode:<8} solve {solve_s * 1e3:7.1f} ms"
            )
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run_scenario(
    scn,
    *,
    loggers: Iterable | Callable[[RunInfo, GPSnapshot], Iterable] = (),
    steps: int | None = None,
    plant=None,
    frames: bool = False,
    progress: bool = True,
    on_step: Callable[[StepRecord], None] | None = None,
    threads: int = 1,
) -> dict:
    """Run Algorithm 1 on a scenario until the goal box is reached or the step limit.

    Parameters
    ----------
    scn : Scenario
    loggers : iterable of RunLogger, or callable ``(RunInfo, GPSnapshot) -> iterable``
        Sinks of every step (a callable is given the run's description and first GP
        snapshot, e.g. to build a blueprint).
    steps : int, optional
        Step limit (default: the scenario's ``max_steps``).
    plant : Plant, optional
        Overrides the scenario's plant.
    frames : bool
        Render a camera frame after every step (MuJoCo plants).
    progress : bool
        Show a progress bar on a terminal.
    on_step : callable, optional
        Called with every :class:`StepRecord`.
    threads : int
        Threads of the compiled rollout during the run (restored afterwards). One is the
        default by measurement: at the loop's batch sizes (a few hundred sequences) the
        second thread gains little, and the parallel layer made the first episode of a
        process two to three times slower (``benchmarks/bench_closed_loop.py``).

    On Ctrl-C or an exception the loggers are still closed with the summary so far
    (``summary["interrupted"] = True``), then the exception propagates.

    Returns
    -------
    dict
        The run's summary (see ``--summary-json`` in ``docs/running.md``).
    """
    import numba

    if int(threads) < 1:
        raise ValueError(f"threads must be positive, got {threads!r}")
    from threadpoolctl import threadpool_limits

    threads_before = numba.get_num_threads()
    numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
    try:
        # one BLAS thread: the loop's small triangular solves (GP posteriors at a few
        # hundred points) took 23 ms with OpenBLAS's two threads on the loaded 2-core
        # machine, 0.05 ms with one
        with threadpool_limits(1):
            return _run(scn, loggers, steps, plant, frames, progress, on_step)
    finally:
        numba.set_num_threads(threads_before)


def _run(scn, loggers, steps, plant, frames, progress, on_step) -> dict:
    ep = build_episode(scn, plant=plant)
    bound = _bound_for(ep)
    # Load (or compile) the rollout kernels now, so that the first step's planning time
    # measures planning and not the JIT.
    ep.planner.warm_up(np.array(scn.x0, float), bound, lambda z: ep.gp.predict(z)[1])
    snap0 = _snapshot(ep, None, None, bound)
    loggers = list(loggers(ep.info, snap0) if callable(loggers) else loggers)
    limit = scn.max_steps if steps is None else int(steps)
    if limit < 1:
        raise ValueError(f"the step limit must be positive, got {limit}")
    gp, ctl = ep.gp, ep.controller
    x_plant = ep.plant.reset(np.array(scn.x0, float))
    # the periodic components (angles) measured wrapped; ``offset`` (whole periods) takes
    # the plant's own coordinates to the chart the step is planned in
    x = wrap_state(ep.system, x_plant)
    offset = x_plant - x
    # what the summary needs of each step, not the records themselves (their plan tubes,
    # paths and camera frames would make memory grow with the run)
    records: list[_Tally] = []
    summary = _summary(ep, records, reached=False, interrupted=False)
    bar = _Progress(limit, progress)
    begun = []  # every logger that started to begin is ended, whatever happens
    # Ctrl-C and SIGTERM raise at the gate's checks (between steps), never inside a
    # logger, the plant or a native library that could swallow them; a signal during
    # the loggers' closing is raised once they are closed
    with StepBoundary() as gate:
        try:
            for lg in loggers:
                begun.append(lg)
                lg.begin(ep.info, snap0)
            reached = bool(ep.info.goal.contains(x))

            def sd_fn(z):  # the GP's sigma at the box centres, eq. (22)
                return gp.predict(z)[1]

            k = 0
            revision = gp.revision_
            start_event = _start_refusal(ep)
            while not reached and k < limit:
                gate.check()
                t_step = time.perf_counter()
                seen = dict(getattr(ep.certifier, "reasons", {}))
                dec = ctl.step(x, bound, sd_fn)
                gate.check()  # planned, not applied: nothing to undo
                rec = _execute(ep, k, x, dec, bound, t_step, offset)
                if k == 0 and start_event is not None:
                    rec = dataclasses.replace(rec, events=(start_event, *rec.events))
                if frames:
                    try:
                        rec = dataclasses.replace(rec, frame=ep.plant.render())
                    except Exception as exc:  # no offscreen GL: keep running without frames
                        frames = False
                        warnings.warn(
                            f"camera frames disabled: the plant could not render ({exc}); "
                            "install EGL (apt-get install libegl1 libgl1 libegl-mesa0) or "
                            "pass --no-frames",
                            RuntimeWarning,
                            stacklevel=2,
                        )
                # x_next is in this step's chart (that of its prediction); the next step's
                # chart wraps it again
                x = wrap_state(ep.system, rec.x_next)
                offset = offset + (rec.x_next - x)
                reached = bool(ep.info.goal.contains(rec.x_next) or ep.info.goal.contains(x))
                # the GP on its plotting grid, only when somebody draws it
                snap = _snapshot(ep, rec.tube_lo, rec.tube_hi, bound) if loggers else None
                t_bound = time.perf_counter()
                if gp.revision_ != revision:
                    # the GP changed in _execute; a skipped observation leaves the tables valid
                    bound = _bound_for(ep)
                    revision = gp.revision_
                rec = dataclasses.replace(rec, bound_time_s=time.perf_counter() - t_bound)
                records.append(_Tally.of(rec, _fallback_reason(ep, rec, dec, seen),
                                         _fallback_why(ep, rec, dec, seen), dec.held))
                for lg in loggers:
                    lg.log_step(rec, snap)
                if on_step is not None:
                    on_step(rec)
                bar.update(k, dec.mode, dec.solve_s)
                k += 1
            gate.check()  # a stop asked for during the last step: the logs say interrupted
            summary = _summary(ep, records, reached=reached, interrupted=False)
        except BaseException as exc:
            summary = _summary(ep, records, reached=False, interrupted=True)
            summary["error"] = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            bar.close()
            for lg in begun:
                try:
                    lg.end(summary)
                except Exception as exc:  # a failing logger must not hide the others
                    sys.stderr.write(f"logger {type(lg).__name__} failed to close: {exc}\n")
            ep.plant.close()
    return summary


def _start_refusal(ep: Episode) -> str | None:
    """When no return is certified from the start (:func:`safemm.reasons.start_line`), or
    none is ever proved (``[safety] certify = false``, :data:`safemm.reasons.CERTIFY_OFF`):
    the one line printed on stderr and logged as an event of the first step."""
    from safemm.reasons import CERTIFY_OFF, start_line

    if ep.certifier is None:
        # asked for: not a refusal, but a run that proves no return says so at the start
        line = CERTIFY_OFF
    else:
        why = getattr(ep.certifier, "start_reason", None)
        if why is None:
            return None
        line = start_line(ep.info.x0, why)
    sys.stderr.write(f"safemm: {line}\n")
    return line


def _fallback_reason(ep: Episode, rec: StepRecord, dec: Decision, seen: dict) -> str | None:
    """Why a fallback step ran with no certified return in force (None otherwise)."""
    if rec.mode != "fallback" or rec.return_certified:
        return None
    if ep.certifier is None:
        return "[safety] certify = false: no return is certified"
    return _fallback_why(ep, rec, dec, seen)


def _fallback_why(ep: Episode, rec: StepRecord, dec: Decision, seen: dict) -> str | None:
    """Why a step fell back at all, certified return or not (None on other steps): the
    explore solve's status and the certifier's reasons, as :func:`_fallback_reason`
    gives them for the uncertified ones."""
    if rec.mode != "fallback":
        return None
    if dec.voided is not None:
        return dec.voided
    from safemm.reasons import fallback_kind

    now = getattr(ep.certifier, "reasons", {})
    counts = {k: v - seen.get(k, 0) for k, v in now.items() if v > seen.get(k, 0)}
    return fallback_kind(dec, counts, getattr(ep.certifier, "start_reason", None))


def _plan_tube(ep: Episode, x, dec: Decision, bound) -> Tube | None:
    """The sound tube of the plan in force (for the record): the solve's own tube, or,
    for a shifted plan, the rollout of its leading concrete actions."""
    if dec.result is not None:
        return dec.result.tube
    seq = []
    for p in dec.plan:
        if p is SAFETY:
            break
        seq.append(np.asarray(p, float))
    if not seq and not callable(dec.action):
        seq = [np.asarray(dec.action, float)]
    if not seq:
        return None
    return ep.planner.rollout(x, bound, np.array(seq)[None])


def wrap_state(system, x) -> np.ndarray:
    """``x`` (``(..., n)``) with the system's periodic components (``system.periodic``,
    ``(index, period)`` pairs; none when the system has no such attribute) wrapped into
    ``[-period / 2, period / 2)``. The dynamics are periodic there, so the wrapped state
    is the same physical state: the closed loop plans, checks and logs in that chart."""
    out = np.array(x, float)
    for i, period in getattr(system, "periodic", ()):
        out[..., i] = wrap_angle(out[..., i], period)
    return out


def align_periodic(system, x, centre) -> np.ndarray:
    """``x`` (``(n,)``) with each periodic component moved by the whole number of periods
    that brings it nearest ``centre`` (``(n,)``): the same physical state, in the chart of
    a box centred there."""
    out = np.array(x, float)
    for i, period in getattr(system, "periodic", ()):
        out[i] += period * np.round((centre[i] - out[i]) / period)
    return out


def _execute(ep: Episode, k: int, x, dec: Decision, bound, t_step: float,
             offset=None) -> StepRecord:
    """One step from ``x`` (the chart of :func:`wrap_state`); ``offset`` takes the plant's
    coordinates to that chart (whole periods of the periodic components)."""
    system, plant, gp, info = ep.system, ep.plant, ep.gp, ep.info
    offset = np.zeros(system.n) if offset is None else np.asarray(offset, float)
    tube = _plan_tube(ep, x, dec, bound)
    S = info.substeps
    predicted = None
    if not callable(dec.action):
        if tube is not None and dec.plan[0] is not SAFETY and tube.lo.shape[1] > S:
            predicted = (tube.lo[0, S], tube.hi[0, S])
        else:
            one = ep.planner.rollout(x, bound, np.asarray(dec.action, float)[None, None])
            predicted = (one.lo[0, S], one.hi[0, S])
    elif dec.certificate is not None and dec.safety_offset is not None:
        # the safety law from a certified plan: the certificate's box at this time
        predicted = dec.certificate.box_at(dec.safety_offset)
    elif ep.predictor is not None:
        # no certificate in force: the law's sound one-step tube from the measured state
        one = ep.predictor.tube(bound, np.asarray(x, float), info.h)
        if one is not None:
            predicted = one
    out = plant.step(dec.action)
    # the plant's state and path in the step's chart (that of x and of the prediction)
    x_next = np.asarray(out.x, float) - offset
    path = np.asarray(out.path, float) - offset
    checked = predicted is not None and bool(np.all(np.isfinite(predicted[0])))
    if checked:
        # a certificate's box may be in the chart of an earlier step: compare the periodic
        # components by the turn nearest the box (the same physical state)
        near = align_periodic(system, x_next, 0.5 * (predicted[0] + predicted[1]))
        contained = bool(np.all(predicted[0] - 1e-9 <= near)
                         and np.all(near <= predicted[1] + 1e-9))
    else:
        contained = True
    unsafe_hit = bool(np.any(intersects_any(path, path, info.unsafe)))
    if out.z_obs is not None and getattr(system, "periodic", ()):
        # a periodic GP input is learned wrapped, as the planner queries it
        full = np.zeros(system.n)
        full[list(system.gp_inputs)] = out.z_obs
        out = dataclasses.replace(out, z_obs=wrap_state(system, full)[list(system.gp_inputs)])
    z_obs = np.full(len(system.gp_inputs), np.nan) if out.z_obs is None else out.z_obs
    w_obs = np.full(system.p, np.nan) if out.w_obs is None else out.w_obs
    events = list(dec.events)
    band_violation, band_excess = False, None
    if out.z_obs is not None:
        # the assumption the guarantee rests on: the observation inside the band the
        # planner used, checked before the GP learns it
        z = np.asarray(out.z_obs, float)[None]
        blo, bhi = (np.asarray(v, float)[0] for v in bound.box_bounds(z, z))
        w = np.asarray(out.w_obs, float)
        band_excess = np.maximum(blo - w, 0.0) + np.maximum(w - bhi, 0.0)
        band_violation = bool(np.any(band_excess > 0))
        if band_violation:
            names = ", ".join(
                f"{nm}={w[i]:.4g} outside [{blo[i]:.4g}, {bhi[i]:.4g}]"
                for i, nm in enumerate(system.disturbance_names) if band_excess[i] > 0
            )
            events.append(f"BAND: observation at {z[0].tolist()} lies outside the planner's band: "
                          f"{names}; the guarantees computed under it are dropped (the "
                          "certificate in force, a goal plan, the certified library)")
            ep.planner.reset_library()
            ep.controller.void("an observation outside the band dropped the certificate "
                               "in force")
        gp.update(out.z_obs, out.w_obs)  # one observation per step (section V)
    if checked and not contained:
        events.append(f"containment violated at step {k}: state left the predicted box")
    if unsafe_hit:
        events.append(f"UNSAFE: the plant entered an unsafe box during step {k}")
    # safety actions as evaluated at the step start (what the first one applies first)
    law = dec.law or ep.controller.safety
    plan_inputs = np.array([law(x) if p is SAFETY else np.asarray(p, float) for p in dec.plan])
    res = dec.result if dec.result is not None else (dec.tried[-1] if dec.tried else None)
    nan_n = np.full(system.n, np.nan)
    return StepRecord(
        k=k,
        t=k * info.h,
        x=np.asarray(x, float),
        u=np.asarray(plan_inputs[0], float),
        mode=dec.mode,
        plan_inputs=plan_inputs,
        tube_lo=None if tube is None else tube.lo[0],
        tube_hi=None if tube is None else tube.hi[0],
        enc_lo=None if tube is None or tube.enc_lo is None else tube.enc_lo[0],
        enc_hi=None if tube is None or tube.enc_hi is None else tube.enc_hi[0],
        predicted_lo=nan_n if predicted is None else predicted[0],
        predicted_hi=nan_n if predicted is None else predicted[1],
        x_next=x_next,
        contained=contained,
        plant_path=path,
        unsafe_hit=unsafe_hit,
        gp_size=int(gp.n_obs_),
        solve_time_s=dec.solve_s,
        step_time_s=time.perf_counter() - t_step,
        solver_status="committed" if res is None else res.status,
        cost=float("nan") if res is None else res.cost,
        feasible=dec.mode != "fallback",
        observation_z=z_obs,
        observation_w=w_obs,
        events=tuple(events),
        containment_checked=checked,
        band_violation=band_violation,
        band_excess=band_excess,
        return_certified=(None if ep.certifier is None or dec.mode == "goal"
                          else dec.certificate is not None),
    )


@dataclass(frozen=True)
class _Tally:
    """The fields of a :class:`~safemm.records.StepRecord` that :func:`_summary` reads."""

    k: int
    mode: str
    solver_status: str
    solve_time_s: float
    bound_time_s: float
    unsafe_hit: bool
    band_violation: bool
    return_certified: bool | None
    containment_checked: bool
    contained: bool
    x_next: np.ndarray
    fallback_reason: str | None = None
    """Why a fallback step had no certified return (:func:`_fallback_reason`)."""
    fallback_why: str | None = None
    """Why a step fell back (:func:`_fallback_why`)."""
    held_why: str | None = None
    """Why a step's certified plan only holds the vehicle (:attr:`Decision.held`)."""

    @classmethod
    def of(cls, rec: StepRecord, fallback_reason: str | None = None,
           fallback_why: str | None = None, held_why: str | None = None) -> _Tally:
        return cls(rec.k, rec.mode, rec.solver_status, rec.solve_time_s, rec.bound_time_s,
                   rec.unsafe_hit, rec.band_violation, rec.return_certified,
                   rec.containment_checked, rec.contained, np.array(rec.x_next, float),
                   fallback_reason, fallback_why, held_why)


def _count(values) -> dict:
    out: dict = {}
    for v in values:
        if v is not None:
            out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _summary(ep: Episode, records: list[_Tally], *, reached: bool, interrupted: bool) -> dict:
    from safemm.reasons import kind

    solve = [r.solve_time_s for r in records if r.solver_status != "committed"]
    modes = {m: sum(r.mode == m for r in records) for m in ("goal", "explore", "fallback")}
    first_goal = next((r.k for r in records if r.mode == "goal"), None)
    return {
        "scenario": ep.info.scenario,
        "plant": ep.info.plant,
        "system": ep.info.system,
        "reached_goal": bool(reached),
        "steps": len(records),
        "unsafe_entries": sum(r.unsafe_hit for r in records),
        "modes": modes,
        "first_goal_step": first_goal,
        "safe": not any(r.unsafe_hit for r in records),
        "fallback_steps": modes["fallback"],
        "band_violations": sum(r.band_violation for r in records),
        # the first step whose observation left the band: every guarantee in force then was
        # dropped (SafeController.void)
        "first_band_violation_step": next((r.k for r in records if r.band_violation), None),
        "return_certified_steps": sum(bool(r.return_certified) for r in records),
        # [safety] certify: whether explore plans' returns are proved at all
        "certify": ep.certifier is not None,
        # Assumption 1 taken on trust: fallback steps with no certified return in force
        "uncertified_fallback_steps": sum(r.mode == "fallback" and not r.return_certified
                                          for r in records),
        # why, counted by kind (safemm.reasons)
        "uncertified_fallback_reasons": _count(r.fallback_reason for r in records),
        # why every fallback step fell back (certified return or not), counted by kind
        "fallback_reasons": _count(r.fallback_why for r in records),
        # explore steps whose certified plan only holds the vehicle (a climb at rest that
        # does not accelerate), and why no move nearer the goal was certified, by kind
        "held_steps": sum(r.held_why is not None for r in records),
        "held_reasons": _count(None if r.held_why is None else kind(r.held_why)
                               for r in records),
        # steps ending outside the safe box X_s (a certified return may leave it; an
        # uncertified one leaving it is the safety net failing to hold)
        "outside_safe_steps": sum(not ep.info.safe.contains(r.x_next) for r in records),
        "containment": {
            "checked": sum(r.containment_checked for r in records),
            "violations": sum(r.containment_checked and not r.contained for r in records),
        },
        "solve_time_s": {
            "median": _percentile(solve, 50),
            "p95": _percentile(solve, 95),
            "max": float(max(solve)) if solve else float("nan"),
        },
        "bound_time_s": {
            "median": _percentile([r.bound_time_s for r in records], 50),
            "max": float(max(r.bound_time_s for r in records)) if records else float("nan"),
        },
        "gp_size": int(ep.gp.n_obs_),
        "final_state": [float(v) for v in (records[-1].x_next if records else ep.info.x0)],
        "interrupted": bool(interrupted),
    }
