"""Monte Carlo of the quadrotor's station keeping (``QuadReturn``) from random states of
boxes inside the safe set: where an uncertified return may start, how often does it end
in an unsafe box?

    python benchmarks/bench_quad_return.py [--scenario quad_paper] [--n 1000] [--t 10]

The law is built as the loop builds it (hover point at the centre of the safe box's
``(y, z)``, wind feed-forward the truth at the hover altitude, which is what the GP mean
there tends to) and sampled and held every millisecond; the plant is eq. (23) with the
scenario's reference wind, integrated by RK4 at the same step. For each box: the share of
starts (uniform in the box) whose path enters an unsafe box within ``--t`` seconds, the
share back inside the safe box at the end, and the 5th percentile of the lowest altitude.
The boxes are the safe box ``X_s`` itself (where the paper's explore plans, and the
quadrotor scenarios', may end) and smaller boxes of slow, level states in it.
"""

from __future__ import annotations

import argparse

import numpy as np

from safemm.plants.truths import ReferenceWind
from safemm.safety import make_safety
from safemm.scenario import load_scenario

BOXES = {
    "X_s (the explore plans' terminal set)": None,
    "v, theta, omega within +-8, +-pi/2, +-3": ([-5, -8, -2, -8, -1.57, -3], [5, 8, 0, 8, 1.57, 3]),
    "v, theta, omega within +-5, +-1, +-2": ([-5, -5, -2, -5, -1.0, -2.0], [5, 5, 0, 5, 1.0, 2.0]),
    "v, theta, omega within +-3, +-0.5, +-1": ([-5, -3, -2, -3, -0.5, -1.0], [5, 3, 0, 3, 0.5, 1.0]),
    "y, v, theta, omega within +-4, +-2, +-0.5, +-1": (
        [-4, -2, -2, -2, -0.5, -1.0], [4, 2, 0, 2, 0.5, 1.0]),
}


def simulate(policy, scn, wind, x, t_end: float, dt: float):
    """Paths of the closed loop from the rows of ``x``; returns (entered an unsafe box,
    inside the safe box at the end, lowest altitude)."""
    system = scn.system_obj()

    def f(s, u):  # eq. (23) under the true wind
        return system.f(s, u, wind(s[:, list(system.gp_inputs)]))

    hit = np.zeros(len(x), bool)
    low = x[:, 2].copy()
    for _ in range(int(round(t_end / dt))):
        u = policy.act(x)  # sampled and held for dt
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        for b in scn.unsafe:
            hit |= np.all((x >= b.lo) & (x <= b.hi), axis=1)
        low = np.minimum(low, x[:, 2])
    back = np.all((x >= scn.safe.lo) & (x <= scn.safe.hi), axis=1)
    return hit, back, low


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="quad_paper")
    ap.add_argument("--n", type=int, default=1000, help="starts per box")
    ap.add_argument("--t", type=float, default=10.0, help="simulated time (s)")
    ap.add_argument("--dt", type=float, default=0.001, help="sample-and-hold and RK4 step (s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scn = load_scenario(args.scenario)
    system = scn.system_obj()
    if system.name != "quadrotor":
        raise SystemExit(f"{args.scenario} is not a quadrotor scenario")
    wind = ReferenceWind()
    hover = scn.safe.center[2]
    policy = make_safety(system, scn.h, scn.input_box, scn.safe,
                         wind_ff=wind(np.array([[hover]]))[0], sample_dt=args.dt)
    rng = np.random.default_rng(args.seed)
    print(f"{args.scenario}: {args.n} starts per box, {args.t:g} s, reference wind")
    print("| start box (inside X_s) | unsafe entries | back in X_s | 5th pct of lowest z (m) |")
    print("| --- | --- | --- | --- |")
    for name, box in BOXES.items():
        lo, hi = (scn.safe.lo, scn.safe.hi) if box is None else map(np.asarray, box)
        x = rng.uniform(lo, hi, (args.n, system.n))
        hit, back, low = simulate(policy, scn, wind, x, args.t, args.dt)
        print(f"| {name} | {100 * hit.mean():.1f} % | {100 * back.mean():.1f} % | "
              f"{np.percentile(low, 5):.1f} |", flush=True)


if __name__ == "__main__":
    main()
