"""The embedding-system MPC of eq. (12), solved by a cross-entropy search whose every
candidate is evaluated by the sound rollout of :func:`safemm.reach.reach_tube`.

The search samples ``N`` input sequences in ``U``, rolls all of them out at once, scores
them by the cost (eq. (21) for the goal, eq. (22) or the altitude cost for exploring) when
they are *certified feasible* — final box inside the target, every sub-step enclosure
disjoint from every unsafe box (Observation 1, eq. (20)) — and by a constraint-violation
measure otherwise, and refits a Gaussian over the elite sequences. Because the score is
computed from the sound tube itself, the returned plan is feasible only when its own sound
rollout certifies it: no solver status is trusted alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from safemm.box import Box, as_vector
from safemm.reach import DisturbanceBound, Tube, reach_tube, rollout_scores
from safemm.systems import System
from safemm.tables import TabulatedBound

__all__ = ["CostSpec", "SearchConfig", "PlanResult", "Planner", "OBJECTIVES"]

OBJECTIVES = ("goal", "info", "altitude")


@dataclass(frozen=True)
class CostSpec:
    """Cost functions of the two problems."""

    explore: str = "info"
    """Explore cost: ``"info"`` (eq. (22)) or ``"altitude"`` (``-sum_d C_d,z``)."""
    goal_dims: tuple[int, ...] | None = None
    """State indices of the distance ``|C_d - C_goal|`` in eq. (21); None: all."""
    explore_dims: tuple[int, ...] | None = None
    """State indices of the distance in eq. (22); None: ``goal_dims``."""
    alpha: float = 5.0
    """``alpha`` of eq. (22) (1 / unit of the GP's standard deviation)."""
    altitude_index: int = 2
    """State index climbed by the altitude cost."""
    distance: str = "euclidean"
    """The distance in eq. (22): ``"euclidean"`` or ``"geodesic"`` (around the unsafe
    boxes, :class:`safemm.distance.GeodesicDistance`)."""


@dataclass(frozen=True)
class SearchConfig:
    """Cross-entropy search settings."""

    candidates: int = 256
    """Sequences sampled per iteration."""
    iterations: int = 4
    """Cross-entropy iterations."""
    elite: int = 24
    """Sequences kept to refit the sampling distribution."""
    integrator: str = "certified"
    """Rollout of :func:`safemm.reach.reach_tube`: ``"certified"`` or ``"rk4"``."""
    smoothing: float = 0.3
    """Weight of the previous distribution when refitting (0: none)."""
    min_std: float = 0.02
    """Floor of the sampling standard deviation, as a share of ``U``'s width."""
    uniform_share: float = 0.1
    """Share of each batch drawn uniformly from ``U`` (global exploration)."""
    stop_after_feasible: int = 1
    """Stop once a feasible plan has been found and this many further iterations ran."""
    give_up_after: int = 2
    """Iterations after which a search still far from feasible stops (budget)."""
    give_up_violation: float = 0.5
    """"Far from feasible": best violation above this (relative units of
    :meth:`Planner.violation`). The problem is posed again at the next step."""
    give_up_first_violation: float = 1.0
    """A goal search whose first iteration's best violation is above this stops after it
    (a budget rule, like ``give_up_after``: it only decides when the planner stops trying,
    never what is certified; explore searches, whose failure means a fallback, keep
    ``give_up_after``). Measured on ``quad_paper`` (seeds 0-2, 117 goal attempts):
    no attempt above 0.8 after its first iteration became feasible in that solve, and the
    failed goal attempts took 60 % of the planning time (the solves timed per mode).
    ``inf`` disables it."""
    polish_violation: float = 0.3
    """A search that ends infeasible but closer than this gets a second, larger round
    (``polish_candidates`` per iteration, ``polish_iterations`` more iterations)."""
    polish_candidates: int = 512
    """Sequences per iteration of the polishing round."""
    polish_iterations: int = 3
    """Iterations of the polishing round."""


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one MPC solve (eq. (12))."""

    mode: str
    """``"goal"`` or ``"explore"``."""
    inputs: np.ndarray
    """Best sequence found, shape ``(D, m)``."""
    tube: Tube
    """Its sound rollout (``N = 1``)."""
    feasible: bool
    """Whether the sound rollout certifies the plan (target reached, no unsafe box met)."""
    status: str
    """``"certified"``, ``"infeasible"`` (best violation reported), or ``"uncertified"``."""
    iterations: int
    """Cross-entropy iterations run."""
    cost: float
    """Cost of the plan (``inf`` if infeasible)."""
    violation: float
    """Constraint violation of the plan (0 if feasible)."""
    solve_s: float
    """Wall time (s)."""
    evaluated: int
    """Number of sequences rolled out."""
    certificate: object | None = None
    """Explore plans with a certifier: the :class:`~safemm.certify.ReturnCertificate` of
    the plan's final box (every state after the plan's last action)."""
    certified_boxes: int = 0
    """Final boxes sent to :func:`~safemm.certify.certify_return` during the solve."""


@dataclass
class Planner:
    """Both MPC problems of Algorithm 1 for one scenario, built once and stepped.

    Parameters
    ----------
    system : System
    h : float
        Control step (s).
    horizon : int
        Number of actions ``D``.
    substeps : int
        Sub-intervals per step.
    goal, safe : Box
        Goal box and the explore problem's terminal box (the safe box, or a subset of it
        from which the safety controller is known to work).
    unsafe : tuple of Box
        Unsafe boxes, full state dimension (free components infinite).
    input_box : Box
        ``U`` (within the system's own input box).
    cost : CostSpec
    search : SearchConfig
    residual : array_like, optional
        Model-error bound passed to the rollout.
    seed : int
    """

    system: System
    h: float
    horizon: int
    substeps: int
    goal: Box
    safe: Box
    unsafe: tuple[Box, ...]
    input_box: Box
    cost: CostSpec = field(default_factory=CostSpec)
    search: SearchConfig = field(default_factory=SearchConfig)
    residual: np.ndarray | None = None
    seed: int = 0
    certifier: object | None = None
    """A :class:`~safemm.certify.ReturnCertifier`: explore plans must then end in a box it
    certifies (Assumption 1 proved from the plan's end), instead of inside ``safe``."""
    certify_top: int = 4
    """Feasible candidates certified per search iteration, best cost first."""
    library: bool = True
    """Reuse certified boxes: a final box inside one is certified without a new proof."""
    region: Box | None = None
    """With a certifier: the box explore plans must end in besides being certified (where
    the learner's bound is meaningful); None: anywhere."""

    def __post_init__(self) -> None:
        n = self.system.n
        for name in ("goal", "safe"):
            b = getattr(self, name)
            if b.dim != n:
                raise ValueError(f"{name} box has {b.dim} components, the system has {n}")
        for i, b in enumerate(self.unsafe):
            if b.dim != n:
                raise ValueError(f"unsafe box {i} has {b.dim} components, the system has {n}")
        if self.input_box.dim != self.system.m:
            raise ValueError(
                f"input box has {self.input_box.dim} components, the system has {self.system.m}"
            )
        if self.cost.explore not in ("info", "altitude"):
            raise ValueError(f"unknown explore cost {self.cost.explore!r}; use 'info' or 'altitude'")
        if self.cost.distance not in ("euclidean", "geodesic"):
            raise ValueError(
                f"unknown distance {self.cost.distance!r}; use 'euclidean' or 'geodesic'"
            )
        if self.residual is not None:
            self.residual = as_vector(self.residual, "residual", n)
        self._rng = np.random.default_rng(self.seed)
        self._ulo = self.input_box.lo
        self._uhi = self.input_box.hi
        self._uw = self._uhi - self._ulo
        self._ugo = np.stack([b.lo for b in self.unsafe]) if self.unsafe else np.zeros((0, n))
        self._ugh = np.stack([b.hi for b in self.unsafe]) if self.unsafe else np.zeros((0, n))
        self._goal_dims = _dims(self.cost.goal_dims, n)
        self._explore_dims = _dims(self.cost.explore_dims or self.cost.goal_dims, n)
        self._cgoal = self.goal.center
        self._geodesic = (
            self._geodesic_field() if self.cost.distance == "geodesic" else None
        )
        self._lib_lo = np.zeros((0, n))
        self._lib_hi = np.zeros((0, n))
        self._lib_cert: list = []
        self._free = Box(np.full(n, -np.inf), np.full(n, np.inf))
        width = np.where(np.isfinite(self.safe.width) & (self.safe.width > 0), self.safe.width, 1.0)
        self._scale = width
        # the final speed's share in "gentle": components without a position meaning are
        # those the unsafe boxes leave free
        free = np.ones(n, bool)
        for b in self.unsafe:
            free &= ~(np.isfinite(b.lo) | np.isfinite(b.hi))
        self._speed_weight = np.where(free, 0.5 / width, 0.0)

    # -- certified return sets -----------------------------------------------------------
    def reset_library(self) -> None:
        """Forget the certified boxes (after an observation outside the band they used)."""
        n = self.system.n
        self._lib_lo, self._lib_hi, self._lib_cert = np.zeros((0, n)), np.zeros((0, n)), []

    @property
    def library_size(self) -> int:
        """Number of certified boxes kept."""
        return len(self._lib_cert)

    def _from_library(self, lo, hi):
        """The library certificate whose box holds ``[lo, hi]``, or None."""
        if not len(self._lib_cert):
            return None
        inside = np.all((self._lib_lo <= lo) & (hi <= self._lib_hi), axis=1)
        return self._lib_cert[int(np.argmax(inside))] if inside.any() else None

    def certify_final(self, bound, lo, hi) -> list:
        """Certificates of final boxes ``[lo, hi]`` (``(N, n)``): from the library, or
        proved now (each also tried inflated by half its width and 2 % of the state's
        scale, so that the library covers later plans that end nearby)."""
        out: list = [None] * len(lo)
        todo = []
        for i in range(len(lo)):
            c = self._from_library(lo[i], hi[i]) if self.library else None
            if c is not None:
                out[i] = c
            else:
                todo.append(i)
        if not todo:
            return out
        blo, bhi = lo[todo], hi[todo]
        if self.library:
            c = 0.5 * (blo + bhi)
            r = 0.5 * (bhi - blo)
            scale = np.where(np.isfinite(self.safe.width), 0.02 * self.safe.width, 0.02)
            r2 = 1.5 * r + scale
            certs = self.certifier.certify(bound, np.vstack([c - r2, blo]),
                                           np.vstack([c + r2, bhi]), **self._ranks(2, len(todo)))
            big, own = certs[: len(todo)], certs[len(todo):]
        else:
            big, own = [None] * len(todo), self.certifier.certify(
                bound, blo, bhi, **self._ranks(1, len(todo)))
        for k, i in enumerate(todo):
            if big[k] is not None and big[k].certified:
                self._lib_lo = np.vstack([self._lib_lo, c[k] - r2[k]])
                self._lib_hi = np.vstack([self._lib_hi, c[k] + r2[k]])
                self._lib_cert.append(big[k])
                out[i] = big[k]
            else:
                out[i] = own[k]
                if own[k].certified and self.library:
                    self._lib_lo = np.vstack([self._lib_lo, blo[k]])
                    self._lib_hi = np.vstack([self._lib_hi, bhi[k]])
                    self._lib_cert.append(own[k])
        return out

    def _ranks(self, copies: int, count: int) -> dict:
        """The certifier's ``rank`` for ``copies`` stacked copies of ``count`` final boxes
        ranked in order (the caller takes the first certified), when it takes one."""
        if not getattr(self.certifier, "ranks", False):
            return {}
        return {"rank": np.tile(np.arange(count), copies)}

    # -- evaluation ---------------------------------------------------------------------
    def rollout(self, x, bound: DisturbanceBound, inputs) -> Tube:
        """Sound rollout of ``inputs`` (``(N, D, m)``) from the measured state ``x``."""
        return reach_tube(
            self.system,
            bound,
            Box.point(x),
            inputs,
            self.h,
            self.substeps,
            self.search.integrator,
            residual=self.residual,
        )

    def violation(self, tube: Tube, target: Box) -> np.ndarray:
        """Constraint violation of each sequence, 0 when certified feasible, shape (N,).

        Sums how far the final box pokes out of ``target`` (relative to the target's
        width, free components ignored) and, over the path boxes, the depth of the worst
        overlap with an unsafe box (relative to that box's width).
        """
        lo_d, hi_d = tube.lo[:, -1], tube.hi[:, -1]
        tw = np.where(np.isfinite(target.width), target.width, 1.0)
        tw = np.where(tw > 0, tw, 1.0)
        out = np.maximum(target.lo - lo_d, 0.0) + np.maximum(hi_d - target.hi, 0.0)
        out = np.where(np.isfinite(target.width), out / tw, 0.0)
        v = np.nan_to_num(np.sum(out, axis=-1), nan=1e6, posinf=1e6)
        plo, phi = tube.path_boxes()
        if len(self.unsafe):
            # depth of overlap per dimension, negative when apart: (N, K, U, n)
            dep = np.minimum(phi[:, :, None] - self._ugo, self._ugh - plo[:, :, None])
            uw = self._ugh - self._ugo
            scale = np.where(np.isfinite(uw) & (uw > 0), uw, 1.0)
            rel = np.where(np.isfinite(uw), dep / scale, np.inf)
            depth = np.min(rel, axis=-1)  # (N, K, U): > = 0 iff the boxes meet
            hit = np.maximum(depth, 0.0) + (depth >= 0) * 1e-3
            v = v + np.nan_to_num(np.sum(np.max(hit, axis=-1), axis=-1), nan=1e6, posinf=1e6)
        v = np.where(tube.certified | (tube.method != "certified"), v, 1e6 + v)
        return v

    def objective(self, tube: Tube, mode: str, sd_fn: Callable | None) -> np.ndarray:
        """Cost of each sequence, shape (N,): eq. (21) for ``"goal"``, else the explore cost."""
        return self._cost(0.5 * (tube.step_lo + tube.step_hi), mode, sd_fn)

    def _cost(self, c, mode: str, sd_fn: Callable | None) -> np.ndarray:
        """:meth:`objective` from the centres ``c`` (``(N, D + 1, n)``) of the boxes at the
        control-step ends."""
        if mode == "goal":
            dist = np.linalg.norm(c[..., self._goal_dims] - self._cgoal[self._goal_dims], axis=-1)
            return np.sum(dist, axis=-1)  # eq. (21)
        if self.cost.explore == "altitude":
            return -np.sum(c[..., self.cost.altitude_index], axis=-1)
        if sd_fn is None:
            raise ValueError("the 'info' explore cost (eq. (22)) needs the GP's sd_fn")
        z = c[..., list(self.system.gp_inputs)]
        s = np.max(np.atleast_1d(sd_fn(z)).reshape(z.shape[:-1] + (-1,)), axis=-1)
        if self._geodesic is not None:
            dist = self._geodesic(c[..., self._explore_dims])
        else:
            dist = np.linalg.norm(c[..., self._explore_dims] - self._cgoal[self._explore_dims],
                                  axis=-1)
        a = self.cost.alpha
        return -np.sum(a * s - dist * np.exp(-a * s), axis=-1)  # eq. (22)

    def _geodesic_field(self):
        """The geodesic distance of eq. (22) on the plane of the explore dims, over the
        finite extent of the safe, goal and unsafe boxes there."""
        from safemm.distance import GeodesicDistance

        dims = list(self._explore_dims)
        boxes = [self.safe, self.goal, *self.unsafe]
        lo = np.stack([b.lo[dims] for b in boxes])
        hi = np.stack([b.hi[dims] for b in boxes])
        lo = np.where(np.isfinite(lo), lo, np.nan)
        hi = np.where(np.isfinite(hi), hi, np.nan)
        both = np.concatenate([lo, hi])
        if np.any(np.all(np.isnan(both), axis=0)):
            raise ValueError(
                f"a geodesic distance on dims {dims} needs finite bounds there: the safe, goal "
                "and unsafe boxes are all unbounded along one of them"
            )
        ext = Box(np.nanmin(both, axis=0), np.nanmax(both, axis=0))
        return GeodesicDistance(self.goal, self.unsafe, dims, ext)

    def _target(self, mode: str) -> Box:
        if mode == "goal":
            return self.goal
        return (self.region or self._free) if self.certifier is not None else self.safe

    def _compiled(self, bound) -> bool:
        """Whether rollouts against ``bound`` run the hand-written compiled kernel."""
        return (
            self.search.integrator == "certified" and hasattr(self.system, "kernel")
            and isinstance(bound, TabulatedBound)
        )

    def _spec(self, mode: str) -> tuple:
        """The scoring problem of ``mode`` as :func:`safemm._kernels._score` takes it."""
        target = self._target(mode)
        return (target.lo, target.hi, target.width, self._ugo, self._ugh,
                self._ugh - self._ugo, self._cgoal, self._goal_dims.astype(np.int64),
                0 if mode == "goal" else 1, int(self.cost.altitude_index))

    def evaluate(self, x, bound, batch, mode: str, sd_fn=None):
        """Roll out ``batch`` (``(N, D, m)``) and score it against ``mode``'s target.

        Returns ``(tube, violation, cost)``; ``cost`` is ``inf`` where infeasible. Uses
        the compiled scoring twin when the rollout ran compiled.
        """
        target = self._target(mode)
        tube = self.rollout(x, bound, batch)
        if self._compiled(bound):
            from safemm import _kernels

            plo, phi = tube.path_boxes()
            viol = np.empty(len(batch))
            cost = np.empty(len(batch))
            t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, code, alt = self._spec(mode)
            _kernels._score(
                tube.lo, tube.hi, plo, phi, tube.certified, t_lo, t_hi, t_w, u_lo, u_hi, u_w,
                centre, dims, self.substeps, code, alt, viol, cost,
            )
            feas = viol <= 0.0
            if mode == "explore" and self.cost.explore == "info":
                cost = np.full(len(batch), np.inf)
                if feas.any():
                    cost[feas] = self.objective(tube.select(feas), mode, sd_fn)
            cost = np.where(feas, cost, np.inf)
            return tube, viol, cost
        viol = self.violation(tube, target)
        feas = viol <= 0.0
        cost = np.full(len(batch), np.inf)
        if feas.any():
            cost[feas] = self.objective(tube.select(feas), mode, sd_fn)
        return tube, viol, cost

    def warm_up(self, x, bound, sd_fn=None) -> None:
        """Load (or compile) every rollout kernel a solve from ``x`` may call, so that the
        first step's planning time measures planning and not numba's JIT or its cache."""
        batch = np.broadcast_to(self.input_box.center, (2, self.horizon, self.system.m)).copy()
        self.rollout(x, bound, batch)  # the kept candidates' tubes
        info = self.cost.explore == "info" and sd_fn is None
        for mode in ("goal",) if info else ("goal", "explore"):
            self._score_batch(x, bound, batch, mode, sd_fn)

    def _score_batch(self, x, bound, batch, mode: str, sd_fn=None):
        """:meth:`evaluate` without the batch's tube: ``(violation, cost, tubes)``, where
        ``tubes(idx)`` rolls out ``batch[idx]`` again (an index array) for the candidates
        that are kept.

        With the compiled kernel the rollout and the scoring run fused
        (:func:`safemm._kernels.run_scored`): no tube of the ``N`` candidates is written,
        only their scores, the same values :meth:`evaluate` gives bit for bit
        (``tests/test_kernels_scored.py``); the kept ones' tubes are again the same boxes."""
        if not self._compiled(bound):
            tube, viol, cost = self.evaluate(x, bound, batch, mode, sd_fn)
            return viol, cost, tube.select
        info = mode == "explore" and self.cost.explore == "info"
        viol, cost, _, cen = rollout_scores(
            self.system, bound, Box.point(x), batch, self.h, self.substeps, self._spec(mode),
            residual=self.residual, centres=info,
        )
        feas = viol <= 0.0
        if info:
            cost = np.full(len(batch), np.inf)
            if feas.any():
                cost[feas] = self._cost(cen[feas], mode, sd_fn)
        cost = np.where(feas, cost, np.inf)

        def tubes(idx):
            return self.rollout(x, bound, batch[np.atleast_1d(idx)])

        return viol, cost, tubes

    # -- search -------------------------------------------------------------------------
    def solve(
        self,
        x,
        bound: DisturbanceBound,
        mode: str,
        *,
        sd_fn: Callable | None = None,
        warm: np.ndarray | None = None,
        seeds: list[np.ndarray] | None = None,
    ) -> PlanResult:
        """Solve eq. (12) with ``obj = mode`` from the measured state ``x``.

        Parameters
        ----------
        x : array_like, shape (n,)
        bound : DisturbanceBound
            Current bounds of the unknown function (the GP).
        mode : {"goal", "explore"}
        sd_fn : callable, optional
            ``z (..., q) -> sd (..., p)`` for the information cost of eq. (22).
        warm : ndarray, shape (D, m), optional
            Previous plan, used as the centre of the first sampling distribution.
        seeds : list of ndarray (D, m), optional
            Extra sequences evaluated in the first batch (e.g. the safety actions).
        """
        if mode not in ("goal", "explore"):
            raise ValueError(f"mode must be 'goal' or 'explore', got {mode!r}")
        t0 = time.perf_counter()
        x = as_vector(x, "state", self.system.n)
        cfg = self.search
        d, m = self.horizon, self.system.m
        mean = self._clip(warm) if warm is not None else np.broadcast_to(
            0.5 * (self._ulo + self._uhi), (d, m)
        ).copy()
        std = np.broadcast_to(0.35 * self._uw, (d, m)).copy()
        best = (np.inf, np.inf, None)  # (violation, cost, inputs)
        best_tube = None
        best_cert = None
        n_cert = 0
        returns = mode == "explore" and self.certifier is not None
        pool: dict = {}  # feasible candidates seen: inputs bytes -> (cost, inputs, tube)
        extra = [s for s in (seeds or []) if s is not None]
        if warm is not None:
            extra.append(mean.copy())
        evaluated = 0
        it = 0
        rounds = [(cfg.candidates, cfg.iterations, cfg.give_up_after)]
        polished = False
        while rounds:
            n_cand, n_iter, give_up = rounds.pop(0)
            found_at = None
            for r_it in range(1, n_iter + 1):
                it += 1
                batch = self._sample(mean, std, n_cand)
                if extra:
                    e = np.stack([self._clip(s) for s in extra])
                    batch[: len(e)] = e
                    extra = []
                if best[2] is not None:
                    batch[-1] = best[2]
                viol, cost, tubes = self._score_batch(x, bound, batch, mode, sd_fn)
                evaluated += len(batch)
                if returns:
                    self._keep_feasible(pool, batch, tubes, viol, cost)
                # Lexicographic score: feasible first (by cost), then by violation.
                order = np.lexsort((cost, viol))
                i = order[0]
                if (viol[i], cost[i]) < best[:2]:
                    best = (viol[i], cost[i], batch[i].copy())
                    best_tube = tubes(np.array([i]))
                if best[0] <= 0 and found_at is None:
                    found_at = r_it
                if found_at is not None and r_it - found_at >= cfg.stop_after_feasible:
                    break
                if found_at is None and r_it >= give_up and best[0] > cfg.give_up_violation:
                    break
                if (mode == "goal" and found_at is None and it == 1
                        and best[0] > cfg.give_up_first_violation):
                    break
                elite = batch[order[: cfg.elite]]
                new_mean = elite.mean(axis=0)
                new_std = elite.std(axis=0)
                mean = cfg.smoothing * mean + (1 - cfg.smoothing) * new_mean
                std = np.maximum(
                    cfg.smoothing * std + (1 - cfg.smoothing) * new_std, cfg.min_std * self._uw
                )
            if 0.0 < best[0] < cfg.polish_violation and not polished:
                # close to feasible: one larger round centred on the best sequence so far
                polished = True
                mean = best[2].copy()
                std = np.maximum(0.1 * self._uw, cfg.min_std * self._uw) * np.ones_like(mean)
                rounds.append((cfg.polish_candidates, cfg.polish_iterations, cfg.polish_iterations))
        if returns and best[0] <= 0.0:
            # the terminal constraint: the final box must be a certified return set; the
            # cheapest feasible candidates are certified, a few at a time
            best, best_tube, best_cert, n_cert = self._certify_pool(bound, pool)
        feasible = bool(best[0] <= 0.0)
        status = "certified" if feasible else (
            "return not certified" if returns and n_cert else
            "uncertified" if best_tube is not None and not best_tube.certified[0] else "infeasible"
        )
        return PlanResult(
            mode=mode,
            inputs=best[2],
            tube=best_tube,
            feasible=feasible,
            status=status,
            iterations=it,
            cost=float(best[1]) if feasible else float("inf"),
            violation=float(best[0]),
            solve_s=time.perf_counter() - t0,
            evaluated=evaluated,
            certificate=best_cert if feasible else None,
            certified_boxes=n_cert,
        )

    POOL = 24
    """Feasible candidates kept per explore solve for the return certification."""
    CERTIFY_ROUNDS = 2
    """Rounds of the ``certify_top`` cheapest candidates tried, before a last round of the
    gentlest ones (smallest final box and final speed)."""

    def _keep_feasible(self, pool: dict, batch, tubes, viol, cost) -> None:
        """Add the batch's feasible candidates to ``pool`` (the cheapest :data:`POOL`);
        ``tubes(idx)`` gives the tubes of ``batch[idx]`` (:meth:`_score_batch`)."""
        feas = np.flatnonzero(viol <= 0.0)
        new = {}
        for i in feas[np.argsort(cost[feas], kind="stable")][: self.POOL]:
            key = batch[i].tobytes()
            if key not in pool and key not in new:
                new[key] = int(i)
        if new:
            idx = np.fromiter(new.values(), dtype=np.int64, count=len(new))
            tube = tubes(idx)
            for k, (key, i) in enumerate(new.items()):
                pool[key] = (float(cost[i]), batch[i].copy(), tube.select(k))
        if len(pool) > self.POOL:
            for key in sorted(pool, key=lambda k: pool[k][0])[self.POOL:]:
                del pool[key]

    def _certify_pool(self, bound, pool: dict):
        """The cheapest candidate of ``pool`` whose final box is a certified return set:
        ``(best, tube, certificate, boxes sent)`` with ``best = (violation, cost, inputs)``;
        the violation is ``1e-3`` (just infeasible) when none is certified."""
        ranked = sorted(pool.values(), key=lambda e: e[0])
        # the cheapest plans go furthest and are the hardest to return from: the last
        # round takes the gentlest ones (smallest final box, then cost) instead
        gentle = sorted(ranked[self.CERTIFY_ROUNDS * self.certify_top:],
                        key=lambda e: float(np.sum((e[2].hi[0, -1] - e[2].lo[0, -1])
                                                   / self._scale)
                                            + np.sum(np.abs(e[2].hi[0, -1] + e[2].lo[0, -1])
                                                     * self._speed_weight)))
        rounds = [ranked[r * self.certify_top:(r + 1) * self.certify_top]
                  for r in range(self.CERTIFY_ROUNDS)] + [gentle[: self.certify_top]]
        if getattr(self.certifier, "ranks", False):
            # one proof of all rounds, ranked in their order: the same first certified
            # plan as round after round, with the law's tubes stepped once
            rounds = [[e for chunk in rounds for e in chunk]]
        sent = 0
        for chunk in rounds:
            if not chunk:
                continue
            lo = np.stack([e[2].lo[0, -1] for e in chunk])
            hi = np.stack([e[2].hi[0, -1] for e in chunk])
            certs = self.certify_final(bound, lo, hi)
            sent += len(chunk)
            for e, c in zip(chunk, certs):
                if c is not None and c.certified:
                    return (0.0, e[0], e[1]), e[2], c, sent
        first = ranked[0]
        return (1e-3, np.inf, first[1]), first[2], None, sent

    def _clip(self, seq) -> np.ndarray:
        s = np.asarray(seq, dtype=float)
        if s.shape != (self.horizon, self.system.m):
            raise ValueError(
                f"a plan must have shape ({self.horizon}, {self.system.m}), got {s.shape}"
            )
        return np.clip(s, self._ulo, self._uhi)

    def _sample(self, mean, std, n) -> np.ndarray:
        d, m = mean.shape
        z = self._rng.standard_normal((n, d, m))
        batch = np.clip(mean + std * z, self._ulo, self._uhi)
        k = int(round(self.search.uniform_share * n))
        if k:
            batch[-k - 1 : -1] = self._rng.uniform(self._ulo, self._uhi, size=(k, d, m))
        return batch


def _dims(dims, n) -> np.ndarray:
    if dims is None:
        return np.arange(n)
    idx = np.asarray(dims, dtype=int)
    if idx.size == 0 or np.any((idx < 0) | (idx >= n)):
        raise ValueError(f"state indices {list(dims)} out of range for n = {n}")
    return idx
