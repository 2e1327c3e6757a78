"""Why a box tube cannot end in a hover set (issue 18): the smallest box a face-wise tube
of the hover law can shrink to, against the certified hover ellipsoid, under one band.

A return tube of boxes (``safemm.certify``) contracts at best to the box-invariant limit of
the linear closed loop, ``r = (-M)^-1 |T J_w| d`` in coordinates ``z = T x`` (``M`` the
Metzler part of ``T A T^-1``), whose image in the states is ``|T^-1| r``. For the hover
law's lateral chain ``(b, vb, psi, chi)`` (``b'' = psi + d_b``, ``psi'' = -(c1 b + c2 vb
+ c3 psi + c4 chi)``, :mod:`safemm.hover`) this prints that image for every order of the
bidiagonal error coordinates ``e_{k+1} = e_k' + p_k e_k`` (whose Metzler part is Hurwitz,
the coordinates boxes suit best) and for the modal coordinates, beside the half-widths of
the certified ellipsoid (:func:`safemm.hover.cached_hover`) at the same band. Where the
limit exceeds the ellipsoid along a state, no box tube in those coordinates ends inside it.

    python benchmarks/bench_hover_box_limit.py [--band 0.32] [--g 4.5 5.25]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import numpy as np

from safemm.hover import HoverDesign, cached_hover


def _chain(poles) -> np.ndarray:
    """The linear lateral chain's matrix, states ``(b, vb, psi, chi)``."""
    c = np.poly(-np.asarray(poles, float))
    return np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [-c[4], -c[3], -c[2], -c[1]]], float)


def box_limit(a: np.ndarray, t: np.ndarray, jw: np.ndarray, d: float) -> np.ndarray | None:
    """``|T^-1| r`` with ``r = (-M)^-1 |T J_w| d``, or None when ``M`` is not Hurwitz."""
    v = np.linalg.inv(t)
    g = t @ a @ v
    m = np.where(np.eye(len(a), dtype=bool), g, np.abs(g))
    if np.max(np.linalg.eigvals(m).real) >= 0:
        return None
    return np.abs(v) @ (-np.linalg.solve(m, np.abs(t @ jw) * d))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--band", type=float, default=0.32, help="half-width of d_b (m/s^2)")
    ap.add_argument("--g", type=float, nargs=2, default=(4.5, 5.25), help="|G| range (m/s^2)")
    args = ap.parse_args()
    design = dataclasses.replace(HoverDesign(), g_lo=args.g[0], g_hi=args.g[1])
    poles = design.poles[:4]
    a = _chain(poles)
    jw = np.array([0.0, 1.0, 0.0, 0.0])
    ell = cached_hover(design, args.band, residual=np.array([1e-4, 1e-4, 1e-4]))
    print(f"lateral poles {poles}, band +-{args.band:g} m/s^2, |G| in [{args.g[0]:g}, {args.g[1]:g}]")
    print("| coordinates | b (m) | vb (m/s) | psi (m/s^2) | chi (m/s^3) | worst ratio to the ellipsoid |")
    print("| --- | --- | --- | --- | --- | --- |")
    if isinstance(ell, str):
        print(f"| certified ellipsoid | refused: {ell} | | | | |")
        ext = np.ones(4)
    else:
        # zeta = (b, vb, a_a, va, psi, chi): the lateral rows are 0, 1, 4, 5
        ext = ell.extent(np.eye(6)[[0, 1, 4, 5]])
        print("| certified ellipsoid (MuJoCo residual) | " + " | ".join(f"{v:.3g}" for v in ext) + " | 1 |")

    def row(name, lim):
        print(f"| {name} | " + " | ".join(f"{v:.3g}" for v in lim) + f" | {np.max(lim / ext):.3g} |")

    best = None
    for order in itertools.permutations(poles):
        rows = [np.array([1.0, 0.0, 0.0, 0.0])]
        for p in order[:3]:
            rows.append(rows[-1] @ a + p * rows[-1])
        lim = box_limit(a, np.array(rows), jw, args.band)
        if lim is not None and (best is None or np.max(lim / ext) < np.max(best[1] / ext)):
            best = (order, lim)
    _, vec = np.linalg.eig(a)
    modal = box_limit(a, np.linalg.inv(vec.real), jw, args.band)
    if best is not None:
        row(f"bidiagonal, best order {best[0]}", best[1])
    if modal is not None:
        row("modal", modal)


if __name__ == "__main__":
    main()
