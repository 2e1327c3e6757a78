"""Monte Carlo oracle for reachable tubes: true trajectories of eq. (2) with disturbances
inside a band, integrated tightly (DOP853, rtol 1e-10, atol 1e-12), checked against the
tube's boxes at the nodes and its enclosures on a dense time grid."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.integrate import solve_ivp

from safemm.decomposition import sin_range

TOL = 1e-8  # integration slack on containment checks


class SineBand:
    """A state-dependent band ``w in A sin(z + phase) +- delta`` with an exact (sound)
    box bound: the disturbance bound the GP would give, with a known truth."""

    def __init__(self, amp, phase, delta, gp_inputs):
        self.amp = np.asarray(amp, float)
        self.phase = np.asarray(phase, float)
        self.delta = float(delta)
        self.gp_inputs = list(gp_inputs)

    def centre(self, z):
        # one output per entry of amp, driven by the first GP input
        return self.amp * np.sin(z[..., :1] + self.phase)

    def box_bounds(self, lo, hi):
        lo = np.asarray(lo, float)[..., :1] + self.phase
        hi = np.asarray(hi, float)[..., :1] + self.phase
        big = np.isinf(lo) | np.isinf(hi)
        mn, mx = sin_range(np.where(big, 0.0, lo), np.where(big, 0.0, hi))
        mn = np.where(big, -1.0, mn)
        mx = np.where(big, 1.0, mx)
        a = self.amp
        wlo = np.where(a >= 0, a * mn, a * mx) - self.delta
        whi = np.where(a >= 0, a * mx, a * mn) + self.delta
        return wlo, whi


def start_points(box, n_random, rng):
    """Corners, face centres and random interior points of ``box``."""
    lo, hi = box.lo, box.hi
    n = lo.size
    corners = np.array(list(itertools.product(*zip(lo, hi))))
    faces = []
    c = box.center
    for i in range(n):
        for v in (lo[i], hi[i]):
            f = c.copy()
            f[i] = v
            faces.append(f)
    rand = rng.uniform(lo, hi, size=(n_random, n))
    return np.vstack([corners, np.array(faces), rand])


def simulate(system, x0, inputs, h, wfun, switch_times=(), dense=20):
    """Integrate eq. (2) under piecewise-constant inputs and a disturbance ``wfun(t, x)``.

    ``switch_times`` are the instants where ``wfun`` jumps (integration restarts there).
    Returns times ``(T,)`` and states ``(T, n)`` on a dense grid (``dense`` points per
    segment) including every control-step end.
    """
    inputs = np.asarray(inputs, float)
    D = inputs.shape[0]
    cuts = sorted(set([k * h for k in range(D + 1)] + [t for t in switch_times if 0 < t < D * h]))
    ts, xs = [0.0], [np.asarray(x0, float)]
    x = np.asarray(x0, float)
    for a, b in zip(cuts[:-1], cuts[1:]):
        k = min(int((a + 1e-12) // h), D - 1)
        u = inputs[k]

        def rhs(t, y, u=u):
            return system.f(y, u, wfun(t, y))

        sol = solve_ivp(rhs, (a, b), x, method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True)
        grid = np.linspace(a, b, dense + 1)[1:]
        ts.extend(grid)
        xs.extend(sol.sol(grid).T)
        x = sol.y[:, -1]
    return np.array(ts), np.array(xs)


def tube_violation(tube, ts, xs, idx=0):
    """Worst containment violation of a trajectory against tube ``idx``: at the nodes,
    and (when present) inside the sub-step enclosures on the dense grid."""
    worst = 0.0
    for j, tj in enumerate(tube.t):
        k = np.argmin(np.abs(ts - tj))
        if abs(ts[k] - tj) > 1e-9:
            continue
        x = xs[k]
        worst = max(worst, np.max(tube.lo[idx, j] - x), np.max(x - tube.hi[idx, j]))
    if tube.enc_lo is not None:
        tau = tube.t[1] - tube.t[0]
        j = np.minimum((ts / tau).astype(int), tube.enc_lo.shape[1] - 1)
        lo = tube.enc_lo[idx, j]
        hi = tube.enc_hi[idx, j]
        worst = max(worst, np.max(lo - xs), np.max(xs - hi))
    return worst


def rk4_held(f, x, u, w, h, steps):
    """``steps`` classic RK4 steps of ``h`` of ``x' = f(x, u, w)`` with ``u`` and ``w``
    held (a sampled law's input, a bang-bang disturbance between switches)."""
    for _ in range(steps):
        k1 = f(x, u, w)
        k2 = f(x + 0.5 * h * k1, u, w)
        k3 = f(x + 0.5 * h * k2, u, w)
        k4 = f(x + h * k3, u, w)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
