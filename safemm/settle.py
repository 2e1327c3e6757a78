"""Stopping regions of a brake on a declared model (:class:`~safemm.autobrake.BrakeLaw`).

A brake drives the velocity-like states ``v`` to 0 and leaves the position-like states
``p`` free, so its closed loop ``x' = G(x, w) = f(x, pi(x), w)`` has a rest *set* (every
``p`` with ``v = 0``), not an equilibrium: no box around one point is forward invariant,
and a held-input tube under a smooth ``f`` never closes (the speed decays, the positions
creep for ever). The certificate bounds the creep instead.

Rest is checked at design (:func:`safemm.autobrake.rest_refusal`): ``G(p, 0, w) = 0`` for
every ``p`` and every ``w``, symbolically, or, for a field casadi does not simplify to 0
there (a saturation), in interval arithmetic over each region below. So along the
segment from ``(p, 0)`` to ``(p, v)``

    G(p, v, w) = [int_0^1 dG/dv (p, theta v, w) dtheta] v                    (mean value)

exactly, with the integral inside the interval Jacobian of ``G`` over any box holding the
segment (and every ``w`` of the GP band over it). In the brake's coordinates
``z_s = T_v v`` let ``sigma = max_i |z_s,i| / s_i`` (the scale of the state in the
contracting box ``|z_s| <= sigma s``). Over a *shell* of scales ``sigma in [rho_{k+1},
rho_k]`` (``rho_k = rho_0 q^k``, ``rho_0`` the box's own scale) with the Jacobian ``J``
enclosed over the region ``R_k = P(D) x {|z_s| <= rho_{k-LAG} s}`` (``rho_0`` for the first
:data:`LAG` shells):

- on the face ``z_s,i = sigma s_i`` of the current box,
  ``z_s,i' <= (M s)_i sigma + e_i sigma`` with ``M`` the Metzler upper bound of
  ``T_v J_vv T_v^-1`` (diagonal upper ends, off-diagonal magnitudes) and ``e`` the
  sample-and-hold error (below), so ``d sigma / dt <= -lambda_k sigma`` with
  ``lambda_k = -max_i ((M s)_i + e_i) / s_i``, which must be positive;
- the positions move at ``|p'| <= N_k sigma``, ``N_k = |J_pv| |T_v^-1| s`` plus the
  sampling error's share, so the shell adds at most ``N_k (rho_k - rho_{k+1}) /
  lambda_k`` to them (``int sigma dt <= -int d sigma / lambda_k``); below the last shell
  the tail adds ``N_K rho_K / lambda_K``;
- a braking that saturates slows at a rate rather than in proportion (the Jacobian's
  slope of a saturated input is 0), so each shell also tries the field's own range on the
  faces of its box: ``z_s,c' <= -mu_k s_c`` there (with the sampling error) gives
  ``d sigma / dt <= -mu_k`` and ``int sigma dt <= rho_k (rho_k - rho_{k+1}) / mu_k``;
  the shell takes the smaller bound.

The drifts summed, ``D``, must be at most the drift the regions ``P(D) = [p_lo - D, p_hi +
D]`` assumed (a fixed point, found by growing ``D``). Every future state then lies in one
of the boxes ``P(D_{<=k}) x {|z_s| <= rho_k s}`` (its positions moved at most the drift of
the shells passed), which must avoid every unsafe box. As for the car's brake, the
stopped system is its own terminal set: the regions need not lie in the safe box
``X_s``, which a brake does not return to.

The plant samples the law every ``dt = sample_dt``: ``|f(x, pi(x_k)) - f(x, pi(x))| <=
S sup |x'|`` (``S = dt |df/du| |dpi/dx|``, :meth:`~safemm.certify.ReturnCertifier.
_sampling_gain`), ``sup |x'| <= (I - S)^-1 A sigma_max`` with ``A = |J_xv| |T_v^-1| s``,
and ``sigma_max``, the largest scale since the sample, is at most ``gamma sigma`` with
``gamma = 1 / (1 - dt beta)``, ``beta`` the largest rate of ``sigma`` per
``sigma_max``. Shell ``k`` encloses its Jacobian over scales up to ``rho_{k-LAG} =
rho_k / q^LAG`` so that ``gamma <= q^-LAG`` keeps the sample's state inside it (the first
shells' regions reach ``rho_0``, which the sample's state never exceeds).

Assumptions: the unknown function lies inside the bound's band (as everywhere), and the
plant follows ``f`` exactly (a model-error bound acts at rest, so a brake with a
``residual`` is refused).
"""

from __future__ import annotations

import numpy as np

from safemm.interval import DUAL_OPS, variables
from safemm.reach import intersects_any

__all__ = ["settle", "Q", "SHELLS"]

Q = 0.6
"""Ratio of successive shells' scales."""
LAG = 2
"""Shells between a shell and the scale its Jacobian is enclosed to: the sample's state
may lie up to ``Q ** -LAG`` (2.8) times farther out than the state."""
SHELLS = 30
"""Shells before the tail (``Q ** SHELLS`` is ``2e-7``)."""
ROUNDS = 10
"""Rounds of the drift's fixed point before a box is refused."""
GROW = 1.5
"""Factor on the drift found when a round's assumption was too small."""
TINY = 1e-12
"""Smallest scale of a box (a box at rest still gets shells)."""
PAD = 1e-9
"""Relative margin on the contraction rate (rounding is not directed)."""
MU_SHARE = 0.5
"""A shell whose proportional rate is below this share of its box's best also tries the
faces' own fall (module docstring): where a saturated input's slope has dropped."""


def _metzler_up(c, r):
    """Upper Metzler bound of the interval matrices ``c +- r`` (``(N, k, k)``): the upper
    end on the diagonal, the largest magnitude off it."""
    out = np.abs(c) + r
    k = c.shape[-1]
    idx = np.arange(k)
    out[:, idx, idx] = c[:, idx, idx] + r[:, idx, idx]
    return out


def _rates(law, xlo, xhi, wlo, whi, sampling_gain, first, scale="box"):
    """Per region (``(M, n)`` boxes and their ``w`` bounds): the contraction rate
    ``lambda`` ``(M,)`` (``-inf`` where the bounds do not hold), the positions' rate
    per unit of scale ``N`` ``(M, n_p)`` and the sampling error per unit of scale on each
    coordinate ``(M, n_v)`` (a box scale; infinite for a round one). ``first``: the regions
    of the first :data:`LAG` shells (their sample's state lies in them; later shells need
    ``gamma <= Q ** -LAG``).
    ``scale``: ``"box"`` or ``"round"`` (module docstring)."""
    if scale == "round":
        return _round_rates(law, xlo, xhi, wlo, whi, sampling_gain, first)
    iv = np.flatnonzero(np.asarray(law.velocity, bool))
    t = np.asarray(law.coords, float)
    ta = np.abs(t)
    s = np.asarray(law.shape, float)
    with np.errstate(all="ignore"):
        jc, jr, jabs = _loop_jacobian(law, xlo, xhi, wlo, whi)
        m_up = _metzler_up(*_similar(t, jc, jr, iv))
        sv = np.abs(np.linalg.inv(t)) @ s  # |v| per unit of scale
        # sigma = max_i |(T v)_i| / s_i: its rate per unit of |v'|
        ok, err, drift = _sampled(law, xlo, xhi, wlo, whi, jabs, sv,
                                  lambda v: np.max((v @ ta.T) / s, axis=1), sampling_gain, first)
        err_z = err[:, iv] @ ta.T
        rate = (np.einsum("nij,j->ni", m_up, s) + err_z) / s
        lam = -np.max(rate, axis=1)
        lam = lam - PAD * (1.0 + np.max(np.abs(m_up), axis=(1, 2)))
    ok &= np.isfinite(lam) & np.all(np.isfinite(drift), axis=1)
    return np.where(ok, lam, -np.inf), drift, np.where(ok[:, None], err_z, np.inf)


def _loop_jacobian(law, xlo, xhi, wlo, whi):
    """The closed loop's interval Jacobian in the states over boxes: centre, radius and
    largest magnitude, each ``(M, n, n)``."""
    n = xlo.shape[1]
    var = variables(np.concatenate([xlo, wlo], 1), np.concatenate([xhi, whi], 1))
    out = law.closed_loop(var[:n], var[n:], DUAL_OPS)
    glo = np.stack([o.glo[:, :n] for o in out], axis=1)
    ghi = np.stack([o.ghi[:, :n] for o in out], axis=1)
    return 0.5 * (glo + ghi), 0.5 * (ghi - glo), np.maximum(np.abs(glo), np.abs(ghi))


def _similar(t, jc, jr, iv):
    """The velocity block ``J_vv`` (centre ``jc``, radius ``jr``) in coordinates
    ``z = t v``: centre ``t J_c t^-1`` and radius ``|t| J_r |t^-1|``."""
    ti = np.linalg.inv(t)
    return (np.einsum("ij,njk,kl->nil", t, jc[:, iv][:, :, iv], ti),
            np.einsum("ij,njk,kl->nil", np.abs(t), jr[:, iv][:, :, iv], np.abs(ti)))


def _sampled(law, xlo, xhi, wlo, whi, jabs, sv, rate_of, sampling_gain, first):
    """The sample-and-hold terms of a scale (module docstring) over regions: ``(ok, err,
    drift)``, ``err`` ``(M, n)`` the bound of ``|f(x, pi(x_k)) - f(x, pi(x))|`` per unit of
    scale (``gamma`` included) and ``drift`` ``(M, n_p)`` the positions' rate per unit of
    scale. ``sv``: ``|v|`` per unit of scale; ``rate_of(v)``: the scale's rate of change
    per unit of ``|v'|`` (``(M, n_v)`` -> ``(M,)``)."""
    n = xlo.shape[1]
    vel = np.asarray(law.velocity, bool)
    iv, ip = np.flatnonzero(vel), np.flatnonzero(~vel)
    a = jabs[:, :, iv] @ sv  # |G| per unit of scale (mean value from rest)
    gain = sampling_gain(xlo, xhi, wlo, whi)
    x_rate = np.linalg.solve(np.eye(n) - gain, a[..., None])[..., 0]
    ok = (np.max(np.sum(gain, axis=2), axis=1) < 1.0) & np.all(x_rate >= a - 1e-12, axis=1)
    beta = rate_of(x_rate[:, iv])
    dt = float(law.sample_dt)
    ok &= dt * beta < 1.0
    gamma = 1.0 / np.maximum(1.0 - dt * beta, 1e-300)
    ok &= first | (gamma <= Q ** -LAG)
    err = np.einsum("nij,nj->ni", gain, x_rate) * gamma[:, None]
    return ok, err, jabs[:, ip][:, :, iv] @ sv + err[:, ip]


def _round_rates(law, xlo, xhi, wlo, whi, sampling_gain, first):
    """:func:`_rates` for the round scale ``sigma = |L v|_2`` (``L`` the law's
    ``round_coords``): in ``z = L v`` the loop is ``z' = M z`` with ``M`` in ``L J_vv L^-1``
    (centre ``C`` +- radius ``R``), so ``d |z|^2 / dt <= 2 (lambda_max(sym C) + |R|_2)
    |z|^2`` (``|Delta|_2 <= |R|_2`` for ``|Delta| <= R`` elementwise); a rotation between
    the velocities is skew in ``sym C`` and costs nothing, where a box pays for it."""
    iv = np.flatnonzero(np.asarray(law.velocity, bool))
    el = np.asarray(law.round_coords, float)
    ea = np.abs(el)
    with np.errstate(all="ignore"):
        jc, jr, jabs = _loop_jacobian(law, xlo, xhi, wlo, whi)
        cz, rz = _similar(el, jc, jr, iv)
        ok = np.all(np.isfinite(cz), axis=(1, 2)) & np.all(np.isfinite(rz), axis=(1, 2))
        cz, rz = np.where(ok[:, None, None], cz, 0.0), np.where(ok[:, None, None], rz, 0.0)
        up = np.linalg.eigvalsh(0.5 * (cz + np.swapaxes(cz, 1, 2)))[:, -1] + np.linalg.norm(
            rz, 2, axis=(1, 2))
        # sigma = |L v|_2: its rate per unit of |v'| is at most ||L| |v'||_2
        fine, err, drift = _sampled(law, xlo, xhi, wlo, whi, jabs, _round_hull(el),
                                    lambda v: np.linalg.norm(v @ ea.T, axis=1), sampling_gain,
                                    first)
        ok &= fine
        lam = -(up + np.linalg.norm(err[:, iv] @ ea.T, axis=1))
        lam = lam - PAD * (1.0 + np.max(np.abs(cz) + rz, axis=(1, 2)))
    ok &= np.isfinite(lam) & np.all(np.isfinite(drift), axis=1)
    return (np.where(ok, lam, -np.inf), drift,
            np.full((len(xlo), len(iv)), np.inf))


def _round_hull(el) -> np.ndarray:
    """Half-widths of ``{v : |L v|_2 <= 1}``: ``sqrt(diag((L^T L)^-1))``."""
    ei = np.linalg.inv(el)
    return np.sqrt(np.sum(ei * ei, axis=1))


def _face_rates(law, plo, phi, rho_in, rho_out, err_z, wbound):
    """The scale's rate of fall ``mu`` on shells ``rho_in <= sigma <= rho_out`` (``(M,)``
    each, positions in ``[plo, phi]`` ``(M, n_p)``): on the face ``z_s,c = +-sigma s_c``
    the field's own range (interval arithmetic over the face's box) plus the sampling
    error ``err_z rho_out`` (``(M, n_v)``, per unit of scale) gives ``d sigma / dt <=
    -mu``: a braking that saturates falls at a rate, not in proportion. ``-inf`` where
    no face falls. ``wbound(xlo, xhi)``: the band over boxes."""
    vel = np.asarray(law.velocity, bool)
    iv, ip = np.flatnonzero(vel), np.flatnonzero(~vel)
    n, nv = len(vel), len(iv)
    t = np.asarray(law.coords, float)
    ti = np.linalg.inv(t)
    s = np.asarray(law.shape, float)
    m = len(plo)
    # the 2 n_v faces of every shell: z_c in +-[rho_in, rho_out] s_c, |z_j| <= rho_out s_j
    zlo = np.repeat((-rho_out[:, None] * s)[:, None], 2 * nv, axis=1)
    zhi = -zlo
    for c in range(nv):
        zlo[:, c, c], zhi[:, c, c] = rho_in * s[c], rho_out * s[c]
        zlo[:, nv + c, c], zhi[:, nv + c, c] = -rho_out * s[c], -rho_in * s[c]
    zc, zr = 0.5 * (zlo + zhi), 0.5 * (zhi - zlo)
    xlo = np.empty((m, 2 * nv, n))
    xhi = np.empty_like(xlo)
    xlo[:, :, ip], xhi[:, :, ip] = plo[:, None], phi[:, None]
    vc, vr = zc @ ti.T, zr @ np.abs(ti).T
    xlo[:, :, iv], xhi[:, :, iv] = vc - vr, vc + vr
    flo, fhi = xlo.reshape(-1, n), xhi.reshape(-1, n)
    wlo, whi = wbound(flo, fhi)
    var = variables(np.concatenate([flo, wlo], 1), np.concatenate([fhi, whi], 1))
    with np.errstate(all="ignore"):
        out = law.closed_loop(var[:n], var[n:], DUAL_OPS)
        glo = np.stack([np.asarray(out[k].lo, float) for k in iv], axis=1)
        ghi = np.stack([np.asarray(out[k].hi, float) for k in iv], axis=1)
        tp, tn = np.maximum(t, 0.0), np.minimum(t, 0.0)
        tg_lo = (glo @ tp.T + ghi @ tn.T).reshape(m, 2 * nv, nv)
        tg_hi = (ghi @ tp.T + glo @ tn.T).reshape(m, 2 * nv, nv)
        idx = np.arange(nv)
        e = err_z * rho_out[:, None]
        up = (-tg_hi[:, idx, idx] - e) / s  # d z_c / dt <= -mu s_c on the upper faces
        down = (tg_lo[:, nv + idx, idx] - e) / s
        mu = np.min(np.concatenate([up, down], axis=1), axis=1)
        mu = mu - PAD * (1.0 + np.max(np.abs(np.concatenate([tg_lo, tg_hi], 1)), axis=(1, 2)))
    return np.where(np.isfinite(mu), mu, -np.inf)


class _Shells:
    """The shells of every box (module docstring): their scales ``levels`` ``(N, L)``
    (``rho_0 ... rho_K``), the scale each shell's Jacobian is taken to (``rho_{k-LAG}``,
    ``rho_0`` for the first ones), their widths in scale (the tail's: ``rho_K``)."""

    def __init__(self, law, lo, hi, scale: str = "box") -> None:
        vel = np.asarray(law.velocity, bool)
        self.iv, self.ip = np.flatnonzero(vel), np.flatnonzero(~vel)
        self.scale = scale
        c, r = (0.5 * (lo + hi))[:, self.iv], (0.5 * (hi - lo))[:, self.iv]
        if scale == "round":  # sigma = |L v|_2, at most |(|L| (|c| + r))|_2 on the box
            el = np.asarray(law.round_coords, float)
            self.sv = _round_hull(el)
            rho0 = np.linalg.norm((np.abs(c) + r) @ np.abs(el).T, axis=1)
        else:  # sigma = max_i |(T v)_i| / s_i
            t = np.asarray(law.coords, float)
            s = np.asarray(law.shape, float)
            self.sv = np.abs(np.linalg.inv(t)) @ s  # |v| per unit of scale
            rho0 = np.max((np.abs(c @ t.T) + r @ np.abs(t).T) / s, axis=1)
        rho0 = np.maximum(rho0, TINY)
        self.levels = rho0[:, None] * Q ** np.arange(SHELLS + 1)
        n_lev = self.levels.shape[1]
        self.region = self.levels[:, np.maximum(np.arange(n_lev) - LAG, 0)]
        self.first = np.zeros(self.levels.shape, bool)
        self.first[:, :LAG] = True
        self.widths = np.concatenate([self.levels[:, :-1] - self.levels[:, 1:],
                                      self.levels[:, -1:]], axis=1)
        self.not_at_rest = np.zeros(len(lo), bool)

    def drift(self, law, bound, lo, hi, d, i, sampling_gain):
        """One round of the drift's fixed point for the boxes ``i`` with the positions'
        regions widened by ``d`` ``(len(i), n_p)``: the bound of ``int sigma dt`` over
        each shell ``(len(i), L)`` (``inf`` where the scale is not shown to fall) and the
        drift summed through each shell ``(len(i), L, n_p)``."""
        n = lo.shape[1]
        n_lev = self.levels.shape[1]
        xlo = np.empty((len(i), n_lev, n))
        xhi = np.empty_like(xlo)
        xlo[:, :, self.ip] = (lo[i][:, self.ip] - d)[:, None]
        xhi[:, :, self.ip] = (hi[i][:, self.ip] + d)[:, None]
        half = self.region[i][..., None] * self.sv
        xlo[:, :, self.iv], xhi[:, :, self.iv] = -half, half
        flo, fhi = xlo.reshape(-1, n), xhi.reshape(-1, n)
        gi = list(law.system.gp_inputs)
        wlo, whi = (np.asarray(v, float) for v in bound.box_bounds(flo[:, gi], fhi[:, gi]))
        lam, drift, err_z = _rates(law, flo, fhi, wlo, whi, sampling_gain,
                                   self.first[i].reshape(-1), self.scale)
        lam = lam.reshape(len(i), n_lev)
        # shells 0 .. K-1 whose rate is below MU_SHARE of the box's best may also fall at
        # a rate (a saturated brake: the Jacobian's slope drops there); the tail may not
        err_z = err_z.reshape(len(i), n_lev, -1)
        mu = np.full((len(i), n_lev), -np.inf)
        weak = lam < MU_SHARE * np.max(lam, axis=1, keepdims=True)
        weak[:, -1] = False
        weak &= self.scale == "box"  # the faces of a box
        b, k = np.nonzero(weak)
        if len(b):
            mu[b, k] = _face_rates(
                law, lo[i][b][:, self.ip] - d[b], hi[i][b][:, self.ip] + d[b],
                self.levels[i][b, k + 1], self.levels[i][b, k], err_z[b, k],
                lambda a, c: tuple(np.asarray(v, float) for v in
                                   bound.box_bounds(a[:, gi], c[:, gi])))
        if not getattr(law, "rest_symbolic", True):
            # rest proved over the region: G(p, 0, w) = 0 in interval arithmetic for every
            # position reached and every w of the band over the widest shell
            rlo, rhi = xlo[:, 0].copy(), xhi[:, 0].copy()
            rlo[:, self.iv] = rhi[:, self.iv] = 0.0
            p = wlo.shape[1]
            at_rest = _rest_proved(law, rlo, rhi, wlo.reshape(len(i), n_lev, p)[:, 0],
                                   whi.reshape(len(i), n_lev, p)[:, 0])
            self.not_at_rest[i[~at_rest]] = True
        drift = drift.reshape(len(i), n_lev, len(self.ip))
        with np.errstate(divide="ignore", invalid="ignore"):
            # int sigma dt over a shell: width / lambda, or rho_k width / mu
            per = np.minimum(np.where(lam > 0, self.widths[i] / lam, np.inf),
                             np.where(mu > 0, self.levels[i] * self.widths[i] / mu, np.inf))
            per[self.not_at_rest[i]] = np.inf
            cum = np.cumsum(drift * per[..., None], axis=1)  # inf or nan: a box refused
        return per, cum

    def regions(self, lo, hi, j, d_cum):
        """The boxes holding every future state of box ``j`` ``(L, n)``: shell ``k``'s
        positions widened by the drift through it, its velocities within ``rho_k``."""
        rlo = np.empty((self.levels.shape[1], lo.shape[1]))
        rhi = np.empty_like(rlo)
        rlo[:, self.ip] = lo[j, self.ip] - d_cum
        rhi[:, self.ip] = hi[j, self.ip] + d_cum
        rlo[:, self.iv] = -self.levels[j][:, None] * self.sv
        rhi[:, self.iv] = self.levels[j][:, None] * self.sv
        return rlo, rhi


def _rest_proved(law, xlo, xhi, wlo, whi) -> np.ndarray:
    """Per box, whether the closed loop is exactly 0 over ``[xlo, xhi]`` (velocities 0)
    and ``[wlo, whi]`` in interval arithmetic (sound: the enclosure holds the range)."""
    n = xlo.shape[1]
    var = variables(np.concatenate([xlo, wlo], 1), np.concatenate([xhi, whi], 1))
    with np.errstate(all="ignore"):
        out = law.closed_loop(var[:n], var[n:], DUAL_OPS)
    ok = np.ones(len(xlo), bool)
    for o in out:
        ok &= (np.asarray(o.lo) == 0.0) & (np.asarray(o.hi) == 0.0)
    return ok


def _sets_reason(rlo, rhi, unsafe) -> str:
    """Why the regions ``[rlo, rhi]`` are not a return set (``""`` when they are)."""
    if np.any(intersects_any(rlo, rhi, tuple(unsafe))):
        return "the brake's stopping region meets an unsafe box"
    return ""


def settle(law, bound, lo, hi, *, unsafe=None, sampling_gain, residual=None):
    """Stopping regions of the brake ``law`` from the boxes ``[lo, hi]`` (``(N, n)``)
    under ``bound`` (module docstring): with the box scale, then, for the boxes it does not
    certify and a law with ``round_coords`` (two or more velocities), the round one.

    ``sampling_gain(xlo, xhi, wlo, whi) -> (M, n, n)``: ``dt |df/du| |dpi/dx|`` over
    boxes. ``unsafe`` (boxes): the regions must avoid them (None: no set is checked, for
    a prediction).

    Returns
    -------
    list of (str, ndarray, ndarray)
        Per box the reason it is not certified (``""`` when it is) and the regions'
        corners ``(L, n)`` that hold every future state (None when not certified).
    """
    lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
    n_box = len(lo)
    if residual is not None and np.any(np.asarray(residual, float) > 0):
        why = ("a brake cannot be shown to stop under a model-error bound (planner.residual "
               "acts at rest); use controller = 'auto'")
        return [(why, None, None)] * n_box
    out = _settle(law, bound, lo, hi, "box", sampling_gain, unsafe)
    if getattr(law, "round_coords", None) is None or np.sum(law.velocity) < 2:
        return out
    again = [j for j, (why, _, _) in enumerate(out) if why]
    if again:
        got = _settle(law, bound, lo[again], hi[again], "round", sampling_gain, unsafe)
        for j, res in zip(again, got):
            if not res[0]:
                out[j] = res
    return out


def _settle(law, bound, lo, hi, scale, sampling_gain, unsafe):
    """:func:`settle` with one scale (``"box"`` or ``"round"``)."""
    n_box = len(lo)
    sh = _Shells(law, lo, hi, scale)
    d = np.zeros((n_box, len(sh.ip)))
    d_cum = np.zeros(sh.levels.shape + (len(sh.ip),))
    reason = [""] * n_box
    open_ = np.ones(n_box, bool)
    for _ in range(ROUNDS):
        i = np.flatnonzero(open_)
        if not len(i):
            break
        per, cum = sh.drift(law, bound, lo, hi, d[i], i, sampling_gain)
        stops = np.all(np.isfinite(per), axis=1)
        for j in np.flatnonzero(~stops):
            k = int(np.argmax(~np.isfinite(per[j])))
            if sh.not_at_rest[i[j]]:
                reason[i[j]] = ("the brake's rest is not proved over its stopping region: "
                                "f(p, 0, u_r, w) is not 0 there in interval arithmetic")
                continue
            reason[i[j]] = (
                f"the brake cannot be shown to stop: its closed loop does not contract at "
                f"velocity-like states up to {np.round(sh.region[i[j], k] * sh.sv, 4).tolist()} "
                "(the GP band, the sampling or the soft clip at those speeds)")
        fits = stops & np.all(cum[:, -1] <= d[i] * (1.0 + 1e-12), axis=1)
        d_cum[i[fits]] = cum[fits]
        open_[i[~stops | fits]] = False
        grow = i[stops & ~fits]
        d[grow] = np.maximum(d[grow], GROW * cum[stops & ~fits][:, -1]
                             + TINY * (1.0 + np.abs(lo[grow][:, sh.ip])))
    for j in np.flatnonzero(open_):
        reason[j] = "the brake's stopping region did not settle (its drift kept growing)"
    out = []
    for j in range(n_box):
        if not reason[j]:
            rlo, rhi = sh.regions(lo, hi, j, d_cum[j])
            reason[j] = "" if unsafe is None else _sets_reason(rlo, rhi, unsafe)
        out.append((reason[j], None, None) if reason[j] else ("", rlo, rhi))
    return out
