"""Compiled (numba) twin of the certified rollout for the built-in systems.

The numpy implementation in :mod:`safemm.reach` is the specification; this module
re-states the same arithmetic per candidate sequence in compiled loops, because the
planner evaluates thousands of sequences per control step and numpy's per-call overhead
dominates at that size (measured in ``benchmarks/bench_reach.py``). The tests check that
both give the same boxes.

Two layouts give the same boxes bit for bit (``tests/test_kernels_soa.py``): ``"aos"``
runs one sequence at a time (:func:`_one`, version 1's kernel) and ``"soa"`` (the
default, :data:`LAYOUT`) blocks of :data:`BLOCK` sequences with the loop over the block's
lanes innermost and per-lane masks in place of the data-dependent branches
(:func:`_block`), about five times faster per sequence at 1,024 sequences on one thread.

Systems are identified by a small integer code and a parameter vector:

- ``CAR`` (eq. (16)): ``prm = (l_f, l_r)``
- ``QUAD`` (eq. (24)): ``prm = (a_g,)``
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

CAR = 0
QUAD = 1

_LOG2 = np.zeros(1 << 16, dtype=np.int64)
"""floor(log2(i)) for the sparse-table level of a block of i cells (i >= 1)."""
for _i in range(2, _LOG2.shape[0]):
    _LOG2[_i] = _LOG2[_i >> 1] + 1

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi


@njit(cache=True, error_model="numpy", inline="always")
def _has(lo, hi, phase):
    k = math.ceil((lo - phase) / _TWO_PI)
    return phase + _TWO_PI * k <= hi


@njit(cache=True, error_model="numpy", inline="always")
def _sin_range(lo, hi):
    mn = -1.0 if _has(lo, hi, -_HALF_PI) else min(math.sin(lo), math.sin(hi))
    mx = 1.0 if _has(lo, hi, _HALF_PI) else max(math.sin(lo), math.sin(hi))
    return mn, mx


@njit(cache=True, error_model="numpy", inline="always")
def _cos_range(lo, hi):
    mn = -1.0 if _has(lo, hi, math.pi) else min(math.cos(lo), math.cos(hi))
    mx = 1.0 if _has(lo, hi, 0.0) else max(math.cos(lo), math.cos(hi))
    return mn, mx


@njit(cache=True, error_model="numpy", inline="always")
def _e(code, prm, lo, hi, u, wlo, whi, slo, shi):
    """Both corners of eq. (10) at once, ``slo = d(lo, u, wlo, hi, whi)`` and
    ``shi = d(hi, u, whi, lo, wlo)``, sharing the ranges of sin and cos: for ordered
    arguments the tight decompositions of the two corners are the minimum and maximum of
    the same range, and the product decomposition the minimum and maximum of the same
    four products (the operations of ``System.d`` in :mod:`safemm.systems`, so the same
    floating-point results: ``tests/test_reach.py`` compares both backends)."""
    if code == CAR:
        l_f, l_r = prm[0], prm[1]
        beta = math.atan(l_r / (l_f + l_r) * math.tan(u[1]))
        a = lo[2] + beta
        b = hi[2] + beta
        cmin, cmax = _cos_range(a, b)
        smin, smax = _sin_range(a, b)
        v0, v1 = lo[3], hi[3]
        p1, p2, p3, p4 = v0 * cmin, v1 * cmin, v0 * cmax, v1 * cmax
        slo[0] = min(min(p1, p2), min(p3, p4))
        shi[0] = max(max(p1, p2), max(p3, p4))
        p1, p2, p3, p4 = v0 * smin, v1 * smin, v0 * smax, v1 * smax
        slo[1] = min(min(p1, p2), min(p3, p4))
        shi[1] = max(max(p1, p2), max(p3, p4))
        c = math.sin(beta) / l_r
        if c >= 0.0:
            slo[2] = c * v0
            shi[2] = c * v1
        else:
            slo[2] = c * v1
            shi[2] = c * v0
        q1 = (1.0 - whi[0]) * u[0]
        q2 = (1.0 - wlo[0]) * u[0]
        slo[3] = min(q1, q2)
        shi[3] = max(q1, q2)
    else:
        a_g = prm[0]
        smin, smax = _sin_range(lo[4], hi[4])
        cmin, cmax = _cos_range(lo[4], hi[4])
        u1 = u[0]
        slo[0] = lo[1]
        shi[0] = hi[1]
        slo[1] = -max(u1 * smax, u1 * smin) + wlo[0]
        shi[1] = -min(u1 * smin, u1 * smax) + whi[0]
        slo[2] = lo[3]
        shi[2] = hi[3]
        slo[3] = min(u1 * cmin, u1 * cmax) - a_g + wlo[1]
        shi[3] = max(u1 * cmax, u1 * cmin) - a_g + whi[1]
        slo[4] = lo[5]
        shi[4] = hi[5]
        slo[5] = u[1]
        shi[5] = u[1]


@njit(cache=True, error_model="numpy", inline="always")
def _bound2(origin, top, cell, cells, tmin, tmax, flo, fhi, zlo, zhi, wlo, whi, a, b, kk):
    """Cell-table query of :class:`safemm.tables.TabulatedBound` (2-D layout; a 1-D table
    is passed with a dummy second axis of one cell)."""
    p = flo.shape[0]
    for i in range(2):
        if not (zlo[i] >= origin[i] and zhi[i] <= top[i]):
            for k in range(p):
                wlo[k] = flo[k]
                whi[k] = fhi[k]
            return
    for i in range(2):
        x0 = int(math.floor((zlo[i] - origin[i]) / cell[i] - 1e-9))
        x1 = int(math.floor((zhi[i] - origin[i]) / cell[i] + 1e-9))
        x0 = min(max(x0, 0), cells[i] - 1)
        x1 = min(max(x1, 0), cells[i] - 1)
        if x1 < x0:
            x1 = x0
        k = _LOG2[x1 - x0 + 1]
        a[i] = x0
        b[i] = x1 - (1 << k) + 1
        kk[i] = k
    kx, ky = kk[0], kk[1]
    for k in range(p):
        wlo[k] = min(
            min(tmin[kx, ky, a[0], a[1], k], tmin[kx, ky, b[0], a[1], k]),
            min(tmin[kx, ky, a[0], b[1], k], tmin[kx, ky, b[0], b[1], k]),
        )
        whi[k] = max(
            max(tmax[kx, ky, a[0], a[1], k], tmax[kx, ky, b[0], a[1], k]),
            max(tmax[kx, ky, a[0], b[1], k], tmax[kx, ky, b[0], b[1], k]),
        )


@njit(cache=True, error_model="numpy", inline="always")
def _emb(code, prm, gpi, tab1, tab2, lo, hi, u, res, slo, shi, zlo, zhi, wlo, whi, ib):
    origin, top, cell, cells, flo, fhi = tab1
    tmin1, tmax1 = tab2
    zlo[1] = 0.0
    zhi[1] = 0.0
    for i in range(gpi.shape[0]):
        zlo[i] = lo[gpi[i]]
        zhi[i] = hi[gpi[i]]
    _bound2(origin, top, cell, cells, tmin1, tmax1, flo, fhi, zlo, zhi, wlo, whi,
            ib[0], ib[1], ib[2])
    _e(code, prm, lo, hi, u, wlo, whi, slo, shi)  # eq. (10), both corners
    for i in range(lo.shape[0]):
        slo[i] -= res[i]
        shi[i] += res[i]


@njit(cache=True, error_model="numpy", inline="always")
def _fail_from(s, j, out_lo, out_hi, enc_lo, enc_hi, cert):
    """Sequence ``s`` failed to certify sub-step ``j``: flagged, and its boxes from there
    on (nodes ``j + 1 ..``, enclosures ``j ..``) are ``[-inf, inf]``."""
    cert[s] = False
    for jj in range(j, enc_lo.shape[1]):
        for i in range(enc_lo.shape[2]):
            out_lo[s, jj + 1, i] = -np.inf
            out_hi[s, jj + 1, i] = np.inf
            enc_lo[s, jj, i] = -np.inf
            enc_hi[s, jj, i] = np.inf


@njit(cache=True, error_model="numpy")
def _one(s, code, prm, gpi, tab1, tab2, x0lo, x0hi, U, S, tau, res, max_iter, guess_pad,
         contractions, out_lo, out_hi, enc_lo, enc_hi, cert):
    """Certified rollout of sequence ``s`` (the frozen-slope step of safemm.reach)."""
    D = U.shape[1]
    n = x0lo.shape[0]
    p = tab1[4].shape[0]
    slo = np.empty(n)
    shi = np.empty(n)
    elo = np.empty(n)
    ehi = np.empty(n)
    clo = np.empty(n)
    chi = np.empty(n)
    zlo = np.empty(2)
    zhi = np.empty(2)
    wlo = np.empty(p)
    whi = np.empty(p)
    ib = np.empty((3, 2), np.int64)
    for i in range(n):
        out_lo[s, 0, i] = x0lo[i]
        out_hi[s, 0, i] = x0hi[i]
    cert[s] = True
    for j in range(D * S):
        u = U[s, j // S]
        lo0 = out_lo[s, j]
        hi0 = out_hi[s, j]
        if j == 0:
            # slopes at the start box seed the first guess; later sub-steps reuse the
            # slopes verified on the previous enclosure
            _emb(code, prm, gpi, tab1, tab2, lo0, hi0, u, res, slo, shi, zlo, zhi, wlo, whi, ib)
        for i in range(n):
            a = lo0[i] + tau * min(slo[i], 0.0)
            b = hi0[i] + tau * max(shi[i], 0.0)
            pad = guess_pad * (b - a) + 1e-9 * (1.0 + abs(a) + abs(b))
            elo[i] = a - pad
            ehi[i] = b + pad
        ok = False
        for _ in range(max_iter):
            _emb(code, prm, gpi, tab1, tab2, elo, ehi, u, res, slo, shi, zlo, zhi, wlo, whi, ib)
            ok = True
            for i in range(n):
                clo[i] = lo0[i] + tau * min(slo[i], 0.0)
                chi[i] = hi0[i] + tau * max(shi[i], 0.0)
                if not (clo[i] >= elo[i] and chi[i] <= ehi[i]):
                    ok = False
            if ok:
                break
            for i in range(n):
                nlo = min(elo[i], clo[i])
                nhi = max(ehi[i], chi[i])
                pad = 0.2 * (nhi - nlo) + 1e-9 * (1.0 + abs(nlo) + abs(nhi))
                if clo[i] < elo[i]:
                    elo[i] = nlo - pad
                if chi[i] > ehi[i]:
                    ehi[i] = nhi + pad
        if ok:
            for _ in range(contractions):
                # re-evaluate on the verified candidate (inclusion monotone: it verifies)
                for i in range(n):
                    elo[i] = clo[i]
                    ehi[i] = chi[i]
                _emb(code, prm, gpi, tab1, tab2, elo, ehi, u, res, slo, shi, zlo, zhi, wlo, whi, ib)
                for i in range(n):
                    clo[i] = lo0[i] + tau * min(slo[i], 0.0)
                    chi[i] = hi0[i] + tau * max(shi[i], 0.0)
                    if not (clo[i] >= elo[i] and chi[i] <= ehi[i]):
                        ok = False
                if not ok:
                    break
        if not ok:
            _fail_from(s, j, out_lo, out_hi, enc_lo, enc_hi, cert)
            return
        for i in range(n):
            out_lo[s, j + 1, i] = lo0[i] + tau * slo[i]
            out_hi[s, j + 1, i] = hi0[i] + tau * shi[i]
            enc_lo[s, j, i] = clo[i]
            enc_hi[s, j, i] = chi[i]


@njit(cache=True, error_model="numpy", parallel=True)
def _rollout(code, prm, gpi, tab1, tab2, x0lo, x0hi, U, S, tau, res, max_iter, guess_pad,
             contractions, out_lo, out_hi, enc_lo, enc_hi, cert):
    for s in prange(U.shape[0]):
        _one(s, code, prm, gpi, tab1, tab2, x0lo, x0hi, U, S, tau, res, max_iter, guess_pad,
             contractions, out_lo, out_hi, enc_lo, enc_hi, cert)


BLOCK = 32
"""Lanes (candidate sequences) per block of the structure-of-arrays rollout."""

SOA_MIN_LANES = 8
"""A last partial block with fewer sequences than this runs one sequence at a time (the
block's cost is that of :data:`BLOCK` sequences; the per-sequence kernel measured about
three times slower per sequence, ``benchmarks/bench_reach.py``)."""

LAYOUT = "soa"
"""Default layout of :func:`run`: ``"soa"`` (blocks of :data:`BLOCK` sequences, the loop
over sequences innermost) or ``"aos"`` (one sequence at a time, :func:`_one`)."""


@njit(cache=True, error_model="numpy", inline="always")
def _bound_soa(q, origin, top, cell, cells, tmin, tmax, flo, fhi, zlo, zhi, wlo, whi, ia, ib,
               ik, inb):
    """:func:`_bound2` for every lane of a block (``zlo``, ``zhi``: ``(2, BLOCK)``, the
    first ``q`` rows used). Lanes outside the table's domain (including non-finite boxes)
    get the fallback; their indices are computed from the origin so that no NaN or
    infinity reaches ``floor``. For a 1-D table the dummy axis (one cell over [0, 0]) is
    not queried: its indices are 0, as :func:`_bound2` finds them."""
    p = flo.shape[0]
    for lane in range(BLOCK):
        inb[lane] = True
        ia[1, lane] = 0
        ib[1, lane] = 0
        ik[1, lane] = 0
    for i in range(q):
        o = origin[i]
        t = top[i]
        c = cell[i]
        last = cells[i] - 1
        for lane in range(BLOCK):
            good = (zlo[i, lane] >= o) & (zhi[i, lane] <= t)
            inb[lane] = inb[lane] & good
            zl = zlo[i, lane] if good else o
            zh = zhi[i, lane] if good else o
            x0 = int(math.floor((zl - o) / c - 1e-9))
            x1 = int(math.floor((zh - o) / c + 1e-9))
            x0 = min(max(x0, 0), last)
            x1 = min(max(x1, 0), last)
            x1 = max(x1, x0)
            k = _LOG2[x1 - x0 + 1]
            ia[i, lane] = x0
            ib[i, lane] = x1 - (1 << k) + 1
            ik[i, lane] = k
    for k in range(p):
        for lane in range(BLOCK):
            kx = ik[0, lane]
            ky = ik[1, lane]
            a0 = ia[0, lane]
            a1 = ia[1, lane]
            b0 = ib[0, lane]
            b1 = ib[1, lane]
            vlo = min(
                min(tmin[kx, ky, a0, a1, k], tmin[kx, ky, b0, a1, k]),
                min(tmin[kx, ky, a0, b1, k], tmin[kx, ky, b0, b1, k]),
            )
            vhi = max(
                max(tmax[kx, ky, a0, a1, k], tmax[kx, ky, b0, a1, k]),
                max(tmax[kx, ky, a0, b1, k], tmax[kx, ky, b0, b1, k]),
            )
            wlo[k, lane] = vlo if inb[lane] else flo[k]
            whi[k, lane] = vhi if inb[lane] else fhi[k]


@njit(cache=True, error_model="numpy", inline="always")
def _pre_car(prm, A, seq, d, ub, aux):
    """Input-only terms of the car, once per input: ``beta`` of eq. (14) and
    ``sin(beta) / l_r`` (the expressions of :func:`_e`)."""
    l_f, l_r = prm[0], prm[1]
    for lane in range(BLOCK):
        bt = math.atan(l_r / (l_f + l_r) * math.tan(ub[1, lane]))
        aux[0, lane] = bt
        aux[1, lane] = math.sin(bt) / l_r


@njit(cache=True, error_model="numpy", inline="always")
def _pre_none(prm, A, seq, d, ub, aux):
    """No input-only terms."""
    return


@njit(cache=True, error_model="numpy", inline="always")
def _emb_car(prm, lo, hi, ub, aux, wlo, whi, res, slo, shi):
    """Eq. (16) at both corners for every lane of a block, the operations of :func:`_e`
    per lane (``aux``: ``beta`` and ``sin(beta) / l_r`` from :func:`_pre_car`)."""
    for lane in range(BLOCK):
        a = lo[2, lane] + aux[0, lane]
        b = hi[2, lane] + aux[0, lane]
        ca = math.cos(a)
        cbb = math.cos(b)
        sa = math.sin(a)
        sb = math.sin(b)
        cmin = -1.0 if _has(a, b, math.pi) else min(ca, cbb)
        cmax = 1.0 if _has(a, b, 0.0) else max(ca, cbb)
        smin = -1.0 if _has(a, b, -_HALF_PI) else min(sa, sb)
        smax = 1.0 if _has(a, b, _HALF_PI) else max(sa, sb)
        v0 = lo[3, lane]
        v1 = hi[3, lane]
        p1, p2, p3, p4 = v0 * cmin, v1 * cmin, v0 * cmax, v1 * cmax
        slo[0, lane] = min(min(p1, p2), min(p3, p4)) - res[0]
        shi[0, lane] = max(max(p1, p2), max(p3, p4)) + res[0]
        p1, p2, p3, p4 = v0 * smin, v1 * smin, v0 * smax, v1 * smax
        slo[1, lane] = min(min(p1, p2), min(p3, p4)) - res[1]
        shi[1, lane] = max(max(p1, p2), max(p3, p4)) + res[1]
        c = aux[1, lane]
        cv0 = c * v0
        cv1 = c * v1
        pos = c >= 0.0
        slo[2, lane] = (cv0 if pos else cv1) - res[2]
        shi[2, lane] = (cv1 if pos else cv0) + res[2]
        u0 = ub[0, lane]
        q1 = (1.0 - whi[0, lane]) * u0
        q2 = (1.0 - wlo[0, lane]) * u0
        slo[3, lane] = min(q1, q2) - res[3]
        shi[3, lane] = max(q1, q2) + res[3]


@njit(cache=True, error_model="numpy", inline="always")
def _emb_quad(prm, lo, hi, ub, aux, wlo, whi, res, slo, shi):
    """Eq. (24) at both corners for every lane of a block (the operations of :func:`_e`)."""
    a_g = prm[0]
    for lane in range(BLOCK):
        a = lo[4, lane]
        b = hi[4, lane]
        ca = math.cos(a)
        cbb = math.cos(b)
        sa = math.sin(a)
        sb = math.sin(b)
        smin = -1.0 if _has(a, b, -_HALF_PI) else min(sa, sb)
        smax = 1.0 if _has(a, b, _HALF_PI) else max(sa, sb)
        cmin = -1.0 if _has(a, b, math.pi) else min(ca, cbb)
        cmax = 1.0 if _has(a, b, 0.0) else max(ca, cbb)
        u1 = ub[0, lane]
        slo[0, lane] = lo[1, lane] - res[0]
        shi[0, lane] = hi[1, lane] + res[0]
        slo[1, lane] = (-max(u1 * smax, u1 * smin) + wlo[0, lane]) - res[1]
        shi[1, lane] = (-min(u1 * smin, u1 * smax) + whi[0, lane]) + res[1]
        slo[2, lane] = lo[3, lane] - res[2]
        shi[2, lane] = hi[3, lane] + res[2]
        slo[3, lane] = (min(u1 * cmin, u1 * cmax) - a_g + wlo[1, lane]) - res[3]
        shi[3, lane] = (max(u1 * cmax, u1 * cmin) - a_g + whi[1, lane]) + res[3]
        slo[4, lane] = lo[5, lane] - res[4]
        shi[4, lane] = hi[5, lane] + res[4]
        slo[5, lane] = ub[1, lane] - res[5]
        shi[5, lane] = ub[1, lane] + res[5]


def make_block(emb, pre, naux, scored=False, inline=False, *, tag: str):
    """The structure-of-arrays certified rollout of one block, for an embedding.

    ``emb(prm, lo, hi, ub, aux, wlo, whi, res, slo, shi)`` writes both corners of eq. (10)
    for every lane of a block, the slopes ``slo, shi`` (``(n, BLOCK)``, residual
    included) on the boxes ``[lo, hi]`` under the inputs ``ub`` (``(m, BLOCK)``) and the
    table's bounds ``[wlo, whi]`` (``(p, BLOCK)``); ``pre(prm, A, seq, d, ub, aux)`` fills
    the ``naux`` rows of ``aux`` (``(naux, BLOCK)``) with terms that depend on the inputs
    only, once per control step ``d`` of the lanes' sequences ``seq`` (``A``: data of
    the caller's choosing). Everything else, the table query, the enclosure iteration,
    the contractions and the failure handling (a NaN slope never verifies, as in
    :mod:`safemm.reach`), is this skeleton's, shared by the
    hand-written kernels (:func:`_emb_car`, :func:`_emb_quad`) and the ones generated
    from a declared system's graph (:mod:`safemm.codegen`).

    ``tag`` names the block's compiled functions apart from every other block's (one tag
    per embedding and ``scored``; see the end of this function).

    Returns the compiled ``block(s0, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res,
    max_iter, guess_pad, contractions, out_lo, out_hi, enc_lo, enc_hi, cert, spec, viol,
    cost, cen)``. The block is not cached by itself: it lives in the cache of the parallel
    driver that calls it (``_rollout_soa``, ``_rollout_scored``, a generated module's
    ``rollout``). Every block is a closure of the same function, so numba would keep them
    all in one cache index, which processes that compile different blocks at the same time
    (a campaign's workers on a cold cache) can overwrite with each other's entries. Seen
    while the blocks were cached: after the Ray campaign test had compiled them in two
    workers, the car's rollout in the test process gave boxes that failed the per-sequence
    kernel's and the plant's checks.

    ``inline`` inlines the slopes (table query and ``emb``) at each of their three call
    sites in the block: about 25 % faster rollouts and about three times the compile time
    (measured: 3.9 against 4.8 us per quadrotor sequence scored, a generated car kernel's
    test 77 against 22 s cold). The hand-written kernels, compiled once into the cache,
    inline; the generated ones, compiled for every new graph, do not.

    With ``scored`` (a compile-time switch) the block writes no tube: it scores each
    sequence as it goes, the operations of :func:`_score` in the same order (so the same
    violation and cost bit for bit), and writes ``viol``, ``cost``, ``cert`` and, when
    ``cen`` has a row per sequence, the centres of the boxes at the control-step ends
    (``(N, D + 1, n)``, what eq. (22)'s information cost reads). ``spec`` is the scoring
    problem, ``(t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt)`` as
    :func:`_score` takes it. Without ``scored`` those four are ignored (pass
    :func:`_unscored`'s). The tubes of the candidates the planner keeps are rolled out again
    by the plain block, which gives the same boxes (each lane's arithmetic does not
    depend on the other lanes of its block)."""

    @njit(error_model="numpy", inline="always" if inline else "never")
    def slopes(prm, gpi, tab1, tab2, lo, hi, ub, aux, res, slo, shi, zlo, zhi, wlo, whi, ia,
               ib, ik, inb):
        origin, top, cell, cells, flo, fhi = tab1
        tmin1, tmax1 = tab2
        for i in range(gpi.shape[0]):
            g = gpi[i]
            for lane in range(BLOCK):
                zlo[i, lane] = lo[g, lane]
                zhi[i, lane] = hi[g, lane]
        _bound_soa(gpi.shape[0], origin, top, cell, cells, tmin1, tmax1, flo, fhi, zlo, zhi,
                   wlo, whi, ia, ib, ik, inb)
        emb(prm, lo, hi, ub, aux, wlo, whi, res, slo, shi)

    plain = not scored  # both constants of the compiled block: numba prunes the other branch

    @njit(error_model="numpy")
    def node(spec, lo, hi, fin, cst, cen, s0, lanes, d, n):
        """Cost of eq. (21) or the altitude cost at the control-step end ``d`` (boxes
        ``lo, hi``; ``fin``: lanes whose tube is still finite), the operations of
        :func:`_score`; the centres into ``cen`` when it has rows."""
        t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt = spec
        if mode == 0:  # eq. (21)
            acc = np.zeros(BLOCK)
            for ii in range(dims.shape[0]):
                i = dims[ii]
                for lane in range(BLOCK):
                    a = lo[i, lane] if fin[lane] else -np.inf
                    b = hi[i, lane] if fin[lane] else np.inf
                    e = 0.5 * (a + b) - centre[i]
                    acc[lane] += e * e
            for lane in range(BLOCK):
                cst[lane] += math.sqrt(acc[lane])
        else:  # altitude explore cost
            for lane in range(BLOCK):
                a = lo[alt, lane] if fin[lane] else -np.inf
                b = hi[alt, lane] if fin[lane] else np.inf
                cst[lane] -= 0.5 * (a + b)
        if cen.shape[0] > 0:
            for lane in range(lanes):
                for i in range(n):
                    a = lo[i, lane] if fin[lane] else -np.inf
                    b = hi[i, lane] if fin[lane] else np.inf
                    cen[s0 + lane, d, i] = 0.5 * (a + b)

    @njit(error_model="numpy")
    def path(spec, lo, hi, fin, tot, depth, worst, n):
        """Adds the depth of the worst overlap of the path box ``[lo, hi]`` (``(-inf,
        inf)`` where ``fin`` is false) with an unsafe box to ``tot``, as :func:`_score`."""
        t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt = spec
        for lane in range(BLOCK):
            worst[lane] = -np.inf
        for k in range(u_lo.shape[0]):
            for lane in range(BLOCK):
                depth[lane] = np.inf
            for i in range(n):
                if u_w[k, i] < np.inf:
                    sc = u_w[k, i] if u_w[k, i] > 0 else 1.0
                    ul = u_lo[k, i]
                    uh = u_hi[k, i]
                    for lane in range(BLOCK):
                        a = lo[i, lane] if fin[lane] else -np.inf
                        b = hi[i, lane] if fin[lane] else np.inf
                        dd = min(b - ul, uh - a) / sc
                        depth[lane] = dd if dd < depth[lane] else depth[lane]
            for lane in range(BLOCK):
                hit = depth[lane] + 1e-3
                deeper = (depth[lane] >= 0) & (hit > worst[lane])
                worst[lane] = hit if deeper else worst[lane]
        for lane in range(BLOCK):
            tot[lane] = tot[lane] + worst[lane] if worst[lane] > 0 else tot[lane]

    @njit(error_model="numpy")
    def block(s0, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res, max_iter, guess_pad,
              contractions, out_lo, out_hi, enc_lo, enc_hi, cert, spec, viol, cost, cen):
        """Certified rollout of sequences ``s0 .. s0 + BLOCK - 1`` at once: :func:`_one`
        per lane, with the lane loop innermost and per-lane masks in place of its
        branches. A lane that has verified keeps its enclosure, so re-evaluating it while
        other lanes iterate gives the same slopes; a lane that fails is frozen at its last
        box (with zero slopes) so that it only ever evaluates finite boxes. Lanes past the
        last sequence repeat it and are not written."""
        N, D, m = U.shape
        n = x0lo.shape[0]
        p = tab1[4].shape[0]
        lanes = min(BLOCK, N - s0)
        xlo = np.empty((n, BLOCK))
        xhi = np.empty((n, BLOCK))
        slo = np.empty((n, BLOCK))
        shi = np.empty((n, BLOCK))
        elo = np.empty((n, BLOCK))
        ehi = np.empty((n, BLOCK))
        clo = np.empty((n, BLOCK))
        chi = np.empty((n, BLOCK))
        zlo = np.empty((2, BLOCK))
        zhi = np.empty((2, BLOCK))
        wlo = np.empty((p, BLOCK))
        whi = np.empty((p, BLOCK))
        ia = np.empty((2, BLOCK), np.int64)
        ib = np.empty((2, BLOCK), np.int64)
        ik = np.empty((2, BLOCK), np.int64)
        inb = np.empty(BLOCK, np.bool_)
        ub = np.empty((m, BLOCK))
        aux = np.zeros((naux, BLOCK))
        alive = np.empty(BLOCK, np.bool_)
        ok = np.empty(BLOCK, np.bool_)
        seq = np.empty(BLOCK, np.int64)
        for lane in range(BLOCK):
            seq[lane] = s0 + min(lane, lanes - 1)
            alive[lane] = True
            for i in range(n):
                xlo[i, lane] = x0lo[i]
                xhi[i, lane] = x0hi[i]
        for lane in range(lanes):
            s = s0 + lane
            cert[s] = True
            if plain:
                for i in range(n):
                    out_lo[s, 0, i] = x0lo[i]
                    out_hi[s, 0, i] = x0hi[i]
        if scored:
            tot = np.zeros(BLOCK)
            cst = np.zeros(BLOCK)
            depth = np.empty(BLOCK)
            worst = np.empty(BLOCK)
            fin = np.empty(BLOCK, np.bool_)
            node(spec, xlo, xhi, alive, cst, cen, s0, lanes, 0, n)
        for j in range(D * S):
            if j % S == 0:
                d = j // S
                for k in range(m):
                    for lane in range(BLOCK):
                        ub[k, lane] = U[seq[lane], d, k]
                pre(prm, A, seq, d, ub, aux)
            if j == 0:
                slopes(prm, gpi, tab1, tab2, xlo, xhi, ub, aux, res, slo, shi, zlo, zhi, wlo,
                       whi, ia, ib, ik, inb)
            for i in range(n):
                for lane in range(BLOCK):
                    live = alive[lane]
                    sl = slo[i, lane] if live else 0.0
                    sh = shi[i, lane] if live else 0.0
                    a = xlo[i, lane] + tau * min(sl, 0.0)
                    b = xhi[i, lane] + tau * max(sh, 0.0)
                    pad = guess_pad * (b - a) + 1e-9 * (1.0 + abs(a) + abs(b))
                    elo[i, lane] = a - pad
                    ehi[i, lane] = b + pad
            for _ in range(max_iter):
                slopes(prm, gpi, tab1, tab2, elo, ehi, ub, aux, res, slo, shi, zlo, zhi, wlo,
                       whi, ia, ib, ik, inb)
                for lane in range(BLOCK):
                    ok[lane] = True
                for i in range(n):
                    for lane in range(BLOCK):
                        c_lo = xlo[i, lane] + tau * min(slo[i, lane], 0.0)
                        c_hi = xhi[i, lane] + tau * max(shi[i, lane], 0.0)
                        clo[i, lane] = c_lo
                        chi[i, lane] = c_hi
                        ok[lane] = ok[lane] & (c_lo >= elo[i, lane]) & (c_hi <= ehi[i, lane])
                left = 0
                for lane in range(BLOCK):
                    left += alive[lane] & (not ok[lane])
                if left == 0:
                    break
                # a verified lane has no component to widen, so only live lanes need a mask
                for i in range(n):
                    for lane in range(BLOCK):
                        e_lo = elo[i, lane]
                        e_hi = ehi[i, lane]
                        c_lo = clo[i, lane]
                        c_hi = chi[i, lane]
                        nlo = min(e_lo, c_lo)
                        nhi = max(e_hi, c_hi)
                        pad = 0.2 * (nhi - nlo) + 1e-9 * (1.0 + abs(nlo) + abs(nhi))
                        live = alive[lane]
                        elo[i, lane] = nlo - pad if (c_lo < e_lo) & live else e_lo
                        ehi[i, lane] = nhi + pad if (c_hi > e_hi) & live else e_hi
            for _ in range(contractions):
                for i in range(n):
                    for lane in range(BLOCK):
                        good = ok[lane]
                        elo[i, lane] = clo[i, lane] if good else xlo[i, lane]
                        ehi[i, lane] = chi[i, lane] if good else xhi[i, lane]
                slopes(prm, gpi, tab1, tab2, elo, ehi, ub, aux, res, slo, shi, zlo, zhi, wlo,
                       whi, ia, ib, ik, inb)
                for i in range(n):
                    for lane in range(BLOCK):
                        c_lo = xlo[i, lane] + tau * min(slo[i, lane], 0.0)
                        c_hi = xhi[i, lane] + tau * max(shi[i, lane], 0.0)
                        clo[i, lane] = c_lo
                        chi[i, lane] = c_hi
                        ok[lane] = ok[lane] & (c_lo >= elo[i, lane]) & (c_hi <= ehi[i, lane])
            if scored:
                for lane in range(BLOCK):
                    fin[lane] = alive[lane] & ok[lane]
                path(spec, clo, chi, fin, tot, depth, worst, n)
            if plain:
                for lane in range(lanes):
                    if not alive[lane]:
                        continue
                    s = s0 + lane
                    if ok[lane]:
                        for i in range(n):
                            out_lo[s, j + 1, i] = xlo[i, lane] + tau * slo[i, lane]
                            out_hi[s, j + 1, i] = xhi[i, lane] + tau * shi[i, lane]
                            enc_lo[s, j, i] = clo[i, lane]
                            enc_hi[s, j, i] = chi[i, lane]
                    else:
                        _fail_from(s, j, out_lo, out_hi, enc_lo, enc_hi, cert)
            for i in range(n):
                for lane in range(BLOCK):
                    step = alive[lane] & ok[lane]
                    xlo[i, lane] = xlo[i, lane] + tau * slo[i, lane] if step else xlo[i, lane]
                    xhi[i, lane] = xhi[i, lane] + tau * shi[i, lane] if step else xhi[i, lane]
            for lane in range(BLOCK):
                alive[lane] = alive[lane] & ok[lane]
            if scored:
                if (j + 1) % S == 0:
                    node(spec, xlo, xhi, alive, cst, cen, s0, lanes, (j + 1) // S, n)
        if scored:
            t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt = spec
            for lane in range(lanes):
                v = 0.0
                for i in range(n):
                    if t_w[i] < np.inf:
                        w = t_w[i] if t_w[i] > 0 else 1.0
                        a = xlo[i, lane] if alive[lane] else -np.inf
                        b = xhi[i, lane] if alive[lane] else np.inf
                        v += (max(t_lo[i] - a, 0.0) + max(b - t_hi[i], 0.0)) / w
                if not (v < 1e300):
                    v = 1e6
                t = tot[lane]
                if not (t < 1e300):
                    t = 1e6
                v += t
                if not alive[lane]:
                    v += 1e6
                viol[s0 + lane] = v
                cost[s0 + lane] = cst[lane]
                cert[s0 + lane] = alive[lane]

    # numba names a compiled function by its qualified name and a per-process counter, so
    # the closures of two blocks compiled in different processes can get the same symbol;
    # a process that loads both drivers from the cache then links one block's calls to
    # the other's code (seen: a 4-state generated kernel ran a 2-state one's embedding and
    # left two states of every box at 0). The tag makes every block's symbols its own.
    for fn in (slopes, node, path, block):
        fn.py_func.__qualname__ = f"{fn.py_func.__qualname__}_{tag}"
    return block


_block_car = make_block(_emb_car, _pre_car, 2, inline=True, tag="car")
_block_quad = make_block(_emb_quad, _pre_none, 0, inline=True, tag="quad")
_block_car_scored = make_block(_emb_car, _pre_car, 2, scored=True, inline=True, tag="car_scored")
_block_quad_scored = make_block(_emb_quad, _pre_none, 0, scored=True, inline=True,
                                tag="quad_scored")


@njit(cache=True, error_model="numpy", inline="always")
def _unscored():
    """The scoring arguments of an unscored block (:func:`make_block`): empty arrays."""
    z1 = np.zeros(0)
    z2 = np.zeros((0, 0))
    spec = (z1, z1, z1, z2, z2, z2, z1, np.zeros(0, np.int64), 0, 0)
    return spec, z1, z1, np.zeros((0, 0, 0))


@njit(cache=True, error_model="numpy", parallel=True)
def _rollout_soa(code, prm, gpi, tab1, tab2, x0lo, x0hi, U, S, tau, res, max_iter, guess_pad,
                 contractions, out_lo, out_hi, enc_lo, enc_hi, cert, min_lanes):
    """Blocks of :data:`BLOCK` sequences; a last partial block of fewer than ``min_lanes``
    sequences goes through :func:`_one` instead (a block costs the same however few of
    its lanes are used). Both give the same boxes."""
    N = U.shape[0]
    nb = N // BLOCK
    rest = N - nb * BLOCK
    if rest >= min_lanes:
        nb += 1
        rest = 0
    A = np.zeros((1, 1, 1))
    spec, viol, cost, cen = _unscored()
    for t in prange(nb + rest):
        if t < nb:
            if code == CAR:
                _block_car(t * BLOCK, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res,
                           max_iter, guess_pad, contractions, out_lo, out_hi, enc_lo, enc_hi,
                           cert, spec, viol, cost, cen)
            else:
                _block_quad(t * BLOCK, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res,
                            max_iter, guess_pad, contractions, out_lo, out_hi, enc_lo, enc_hi,
                            cert, spec, viol, cost, cen)
        else:
            _one(nb * BLOCK + t - nb, code, prm, gpi, tab1, tab2, x0lo, x0hi, U, S, tau, res,
                 max_iter, guess_pad, contractions, out_lo, out_hi, enc_lo, enc_hi, cert)


LAYOUTS = {"aos": _rollout, "soa": _rollout_soa}


@njit(cache=True, error_model="numpy", parallel=True)
def _rollout_scored(code, prm, gpi, tab1, tab2, x0lo, x0hi, U, S, tau, res, max_iter,
                    guess_pad, contractions, cert, spec, viol, cost, cen):
    """Scored blocks (:func:`make_block` with ``scored``): every block, a partial last one
    included, since no tube is written for it."""
    A = np.zeros((1, 1, 1))
    none = np.zeros((0, 0, 0))
    for t in prange((U.shape[0] + BLOCK - 1) // BLOCK):
        if code == CAR:
            _block_car_scored(t * BLOCK, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res,
                              max_iter, guess_pad, contractions, none, none, none, none, cert,
                              spec, viol, cost, cen)
        else:
            _block_quad_scored(t * BLOCK, prm, gpi, tab1, tab2, A, x0lo, x0hi, U, S, tau, res,
                               max_iter, guess_pad, contractions, none, none, none, none, cert,
                               spec, viol, cost, cen)


def run_scored(code, prm, gp_inputs, table, x0lo, x0hi, U, substeps, tau, residual, max_iter,
               guess_pad, contractions, spec, centres=False):
    """The certified rollout of :func:`run` fused with the planner's scoring: returns
    ``viol, cost, certified, cen`` without writing any tube.

    ``spec = (t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt)`` is the problem
    :func:`_score` scores; ``viol`` and ``cost`` are the values :func:`_score` gives on the
    tube of :func:`run` (the same operations in the same order, ``tests/test_kernels_soa.py``
    compares them bit for bit). ``cen`` holds the centres of the boxes at the control-step
    ends, ``(N, D + 1, n)``, when ``centres`` (else an empty array)."""
    N, D = U.shape[0], U.shape[1]
    n = x0lo.shape[0]
    t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, mode, alt = spec
    spec = (np.asarray(t_lo, np.float64), np.asarray(t_hi, np.float64),
            np.asarray(t_w, np.float64), np.asarray(u_lo, np.float64).reshape(-1, n),
            np.asarray(u_hi, np.float64).reshape(-1, n),
            np.asarray(u_w, np.float64).reshape(-1, n), np.asarray(centre, np.float64),
            np.asarray(dims, np.int64), int(mode), int(alt))
    viol = np.empty(N)
    cost = np.empty(N)
    cert = np.empty(N, dtype=np.bool_)
    cen = np.empty((N, D + 1, n)) if centres else np.empty((0, 0, 0))
    tab1, tab2 = table_args(table)
    _rollout_scored(
        code, np.asarray(prm, dtype=np.float64), np.asarray(gp_inputs, dtype=np.int64), tab1,
        tab2, x0lo, x0hi, np.ascontiguousarray(U, dtype=np.float64), int(substeps),
        float(tau), residual, int(max_iter), float(guess_pad), int(contractions), cert, spec,
        viol, cost, cen,
    )
    return viol, cost, cert, cen


def table_args(table):
    """The cell table of a :class:`safemm.tables.TabulatedBound` as the kernels read it:
    ``(origin, top, cell, cells, fallback_lo, fallback_hi)`` and ``(tmin, tmax)`` in the
    2-D layout (a 1-D table gets a dummy second axis)."""
    if table.q == 1:
        # dummy second axis: one cell over [0, 0] that the query always hits
        tab1 = (
            np.array([table.origin[0], 0.0]),
            np.array([table.top[0], 0.0]),
            np.array([table.cell[0], 1.0]),
            np.array([table.cells[0], 1], dtype=np.int64),
            table.fallback_lo,
            table.fallback_hi,
        )
        tab2 = (table.tmin[:, None, :, None, :], table.tmax[:, None, :, None, :])
    else:
        tab1 = (
            table.origin,
            table.top,
            table.cell,
            table.cells.astype(np.int64),
            table.fallback_lo,
            table.fallback_hi,
        )
        tab2 = (table.tmin, table.tmax)
    return tab1, tab2


def outputs(N: int, K: int, n: int):
    """The arrays a rollout of ``N`` sequences over ``K`` sub-steps of an ``n``-state
    system fills: ``lo, hi`` ``(N, K + 1, n)``, ``enc_lo, enc_hi`` ``(N, K, n)`` and the
    certified flags ``(N,)``."""
    return (np.empty((N, K + 1, n)), np.empty((N, K + 1, n)), np.empty((N, K, n)),
            np.empty((N, K, n)), np.empty(N, dtype=np.bool_))


def run(code, prm, gp_inputs, table, x0lo, x0hi, U, substeps, tau, residual, max_iter,
        guess_pad, contractions, layout=None):
    """Run the compiled certified rollout; returns ``lo, hi, enc_lo, enc_hi, certified``.

    ``layout`` is ``"soa"`` or ``"aos"`` (default :data:`LAYOUT`); both give the same
    boxes bit for bit (``tests/test_kernels_soa.py``)."""
    layout = LAYOUT if layout is None else layout
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; use 'soa' or 'aos'")
    out_lo, out_hi, enc_lo, enc_hi, cert = outputs(U.shape[0], U.shape[1] * substeps,
                                                   x0lo.shape[0])
    tab1, tab2 = table_args(table)
    extra = (int(SOA_MIN_LANES),) if layout == "soa" else ()
    LAYOUTS[layout](
        code,
        np.asarray(prm, dtype=np.float64),
        np.asarray(gp_inputs, dtype=np.int64),
        tab1,
        tab2,
        x0lo,
        x0hi,
        np.ascontiguousarray(U, dtype=np.float64),
        int(substeps),
        float(tau),
        residual,
        int(max_iter),
        float(guess_pad),
        int(contractions),
        out_lo,
        out_hi,
        enc_lo,
        enc_hi,
        cert,
        *extra,
    )
    return out_lo, out_hi, enc_lo, enc_hi, cert


@njit(cache=True, error_model="numpy", parallel=True)
def _score(lo, hi, plo, phi, cert, t_lo, t_hi, t_w, u_lo, u_hi, u_w, centre, dims, S, mode,
           alt, viol, cost):
    """Constraint violation and cost of every rolled-out sequence (twin of
    ``Planner.violation`` and the goal / altitude branches of ``Planner.objective``)."""
    N, K1, n = lo.shape
    nu = u_lo.shape[0]
    for s in prange(N):
        v = 0.0
        for i in range(n):
            if t_w[i] < np.inf:
                w = t_w[i] if t_w[i] > 0 else 1.0
                v += (max(t_lo[i] - lo[s, K1 - 1, i], 0.0) + max(hi[s, K1 - 1, i] - t_hi[i], 0.0)) / w
        if not (v < 1e300):
            v = 1e6
        tot = 0.0
        for j in range(plo.shape[1]):
            worst = -np.inf
            for k in range(nu):
                depth = np.inf
                for i in range(n):
                    if u_w[k, i] < np.inf:
                        sc = u_w[k, i] if u_w[k, i] > 0 else 1.0
                        d = min(phi[s, j, i] - u_lo[k, i], u_hi[k, i] - plo[s, j, i]) / sc
                        if d < depth:
                            depth = d
                if depth >= 0:
                    hit = depth + 1e-3
                    if hit > worst:
                        worst = hit
            if worst > 0:
                tot += worst
        if not (tot < 1e300):
            tot = 1e6
        v += tot
        if not cert[s]:
            v += 1e6
        viol[s] = v
        c = 0.0
        for d in range(0, K1, S):
            if mode == 0:  # eq. (21)
                acc = 0.0
                for ii in range(dims.shape[0]):
                    i = dims[ii]
                    e = 0.5 * (lo[s, d, i] + hi[s, d, i]) - centre[i]
                    acc += e * e
                c += math.sqrt(acc)
            else:  # altitude explore cost
                c -= 0.5 * (lo[s, d, alt] + hi[s, d, alt])
        cost[s] = c
