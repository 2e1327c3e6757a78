"""Golden outputs of safemm.gp.GPLearner, to check that a refactor changes nothing, bit
for bit (issue 20's GPLearner split was checked so: 3,189 arrays, 0 differing).

    python benchmarks/gp_golden.py after.npz                     # this checkout's safemm.gp
    python benchmarks/gp_golden.py before.npz OLD/safemm/gp.py   # a file of another commit
    python benchmarks/gp_golden.py --compare before.npz after.npz

``OLD`` is a worktree of the commit before (``git worktree add /tmp/old HEAD~1``); the
file is loaded as a module of its own, with its imports from the installed package.
"""

from __future__ import annotations

import importlib.util
import sys
import zlib

import numpy as np
from threadpoolctl import threadpool_limits


def load(path):
    if path is None:
        import safemm.gp as mod
        return mod
    spec = importlib.util.spec_from_file_location("gp_golden_orig", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gp_golden_orig"] = mod
    spec.loader.exec_module(mod)
    return mod


def truth(z, p):
    s = np.sin(z.sum(1) * 0.7) + 0.3 * np.cos(z[:, 0] * 1.3)
    return np.stack([s * (o + 1) + 0.1 * o for o in range(p)], -1)


def boxes(rng, dlo, dhi, nb):
    q = dlo.size
    span = dhi - dlo
    c = rng.uniform(dlo - 0.2 * span, dhi + 0.2 * span, (nb, q))
    w = rng.uniform(0, 0.3, (nb, q)) * span * rng.choice([0.0, 0.01, 1.0], (nb, q))
    lo, hi = c - w, c + w
    inside = rng.uniform(size=nb) < 0.5  # half clipped to the domain
    lo[inside] = np.clip(lo[inside], dlo, dhi)
    hi[inside] = np.clip(hi[inside], dlo, dhi)
    lo[-4:] = dlo  # whole domain and exact domain edges
    hi[-4:] = dhi
    lo[-3, 0] = -np.inf
    hi[-2, -1] = np.inf
    lo[-1] = -np.inf
    hi[-1] = np.inf
    return lo, hi


PRIVATE = {  # old name on GPLearner -> new place (after the split)
    "_hlo": lambda gp: gp._envelope.hlo,
    "_hhi": lambda gp: gp._envelope.hhi,
    "_tmin": lambda gp: gp._envelope.tmin,
    "_tmax": lambda gp: gp._envelope.tmax,
    "_dlo": lambda gp: gp._grid.dlo,
    "_dhi": lambda gp: gp._grid.dhi,
    "_cells": lambda gp: gp._grid.cells,
    "_posterior": lambda gp: gp._factor.posterior,
}


def priv(gp, name):
    if "_factor" in vars(gp):
        return PRIVATE[name](gp)
    return getattr(gp, name)


def record(out, key, gp, rng, mod):
    dlo, dhi = np.asarray(priv(gp, "_dlo")), np.asarray(priv(gp, "_dhi"))
    q = dlo.size
    span = dhi - dlo
    z = rng.uniform(dlo - 0.3 * span, dhi + 0.3 * span, (57, q))
    m, s = gp.predict(z)
    out[f"{key}/predict_mean"] = m
    out[f"{key}/predict_sd"] = s
    m, s = gp.predict(z[:5])  # the small-batch path
    out[f"{key}/predict5_mean"] = m
    out[f"{key}/predict5_sd"] = s
    m, s = gp.predict(z.reshape(3, 19, q))
    out[f"{key}/predict3d_mean"] = m
    out[f"{key}/predict3d_sd"] = s
    bl, bh = gp.band(z)
    out[f"{key}/band_lo"] = bl
    out[f"{key}/band_hi"] = bh
    lo, hi = boxes(rng, dlo, dhi, 80)
    for mode in (None, "certified", "reference"):
        wl, wh = gp.box_bounds(lo, hi, mode=mode)
        out[f"{key}/box_{mode}_lo"] = wl
        out[f"{key}/box_{mode}_hi"] = wh
    wl, wh = gp.box_bounds(lo.reshape(4, 20, q), hi.reshape(4, 20, q))
    out[f"{key}/box_batch_lo"] = wl
    out[f"{key}/box_batch_hi"] = wh
    wl, wh = gp.box_bounds(lo[0], hi[0])
    out[f"{key}/box_single_lo"] = wl
    out[f"{key}/box_single_hi"] = wh
    ncell = np.asarray(priv(gp, "_cells"))
    for i, cells in enumerate((ncell, 2 * ncell, 3 * ncell, ncell + 1, int(ncell[0]))):
        r = gp.cell_bounds(dlo, dhi, cells)
        out[f"{key}/cell_bounds{i}_none"] = np.array(r is None)
        if r is not None:
            out[f"{key}/cell_bounds{i}_lo"] = r[0]
            out[f"{key}/cell_bounds{i}_hi"] = r[1]
    r = gp.cell_bounds(dlo - 1.0, dhi, ncell)
    out[f"{key}/cell_bounds_off_none"] = np.array(r is None)
    for gc in (None, 7, 25):
        snap = gp.snapshot() if gc is None else gp.snapshot(gc)
        for f in ("grid", "mean", "sd", "z_obs", "w_obs"):
            out[f"{key}/snap{gc}_{f}"] = np.asarray(getattr(snap, f))
        out[f"{key}/snap{gc}_grid_shape"] = np.asarray(snap.grid_shape)
        out[f"{key}/snap{gc}_beta"] = np.asarray(snap.beta)
        out[f"{key}/snap{gc}_truth_none"] = np.array(snap.truth is None)
    for a in ("margin_", "fallback_", "rkhs_norm_", "revision_", "n_obs_", "n_skipped_",
              "n_dropped_", "n_seen_", "Z_", "W_", "interpolation_error_",
              "covering_radius_", "grid_shape_", "sigma_f_", "length_scale_"):
        out[f"{key}/{a}"] = np.asarray(getattr(gp, a))
    for a in ("_hlo", "_hhi", "_tmin", "_tmax", "_dlo", "_dhi", "_cells"):
        out[f"{key}/{a}"] = np.asarray(priv(gp, a))
    pm, ps = priv(gp, "_posterior")(np.ascontiguousarray(z))
    out[f"{key}/_posterior_mean"] = pm
    out[f"{key}/_posterior_sd"] = ps
    # error messages
    msgs = []
    for bad in ((hi[:3], lo[:3]), (np.full((2, q), np.nan), np.zeros((2, q)))):
        try:
            gp.box_bounds(*bad)
            msgs.append("no error")
        except ValueError as exc:
            msgs.append(str(exc))
    out[f"{key}/errors"] = np.array(msgs)


def error_messages(mod):
    base = dict(sigma_f=1.0, length_scale=1.0, sigma_n=0.1, domain_lo=0.0, domain_hi=1.0)
    Z, W = np.linspace(0, 1, 5)[:, None], np.zeros(5)
    tries = [
        (dict(sigma_f=-1.0), Z, W), (dict(sigma_n=True), Z, W), (dict(beta=np.nan), Z, W),
        (dict(domain_lo=[0.0, 1.0]), Z, W), (dict(domain_hi=np.inf), Z, W),
        (dict(domain_lo=2.0), Z, W), (dict(length_scale=[1.0, 2.0]), Z, W),
        (dict(length_scale=0.0), Z, W), (dict(cells=0), Z, W), (dict(cells=2.5), Z, W),
        (dict(domain_lo=[0, 0, 0], domain_hi=[1, 1, 1], length_scale=1.0), np.zeros((2, 3)),
         np.zeros(2)),
        (dict(mode="x"), Z, W), (dict(reference_points=1), Z, W),
        (dict(fit_hyperparameters=1), Z, W), (dict(max_obs=0), Z, W),
        (dict(novelty=-1.0), Z, W), (dict(max_obs=3), Z, W), ({}, Z[:, [0, 0]], W),
        ({}, Z, np.zeros(4)), ({}, Z[:0], W[:0]), ({}, np.full((5, 1), np.nan), W),
        (dict(sigma_n=1e-12), np.zeros((5, 1)), W),
    ]
    msgs = []
    for kw, z, w in tries:
        try:
            mod.GPLearner(**{**base, **kw}).fit(z, w)
            msgs.append("no error")
        except Exception as exc:
            msgs.append(f"{type(exc).__name__}: {exc}")
    gp = mod.GPLearner(**base).fit(Z, W)
    for z, w in ((np.zeros(2), 0.0), (0.5, np.zeros((1, 2))), (np.zeros((2, 1)), np.zeros((2, 3))),
                 (0.5, np.zeros(3))):
        try:
            gp.update(z, w)
            msgs.append("no error")
        except Exception as exc:
            msgs.append(f"{type(exc).__name__}: {exc}")
    for call in (lambda: mod.GPLearner(**base).predict(Z), lambda: gp.predict(np.zeros(2)),
                 lambda: gp.box_bounds(Z, Z, mode="x"), lambda: gp.box_bounds(Z[:, [0, 0]], Z[:, [0, 0]]),
                 lambda: gp.snapshot(1), lambda: gp.snapshot(2.0)):
        try:
            call()
            msgs.append("no error")
        except Exception as exc:
            msgs.append(f"{type(exc).__name__}: {exc}")
    return msgs


CASES = [
    # name, params, n_fit, n_updates, batch
    ("q1p1_cert", dict(sigma_f=2.0, length_scale=1.5, sigma_n=0.05, domain_lo=-3.0,
                       domain_hi=7.0, max_obs=12), 6, 90, False),
    ("q1p2_ref", dict(sigma_f=1.0, length_scale=[0.8], sigma_n=0.02, domain_lo=[-2.0],
                      domain_hi=[4.0], cells=37, mode="reference", max_obs=15,
                      reference_points=5), 8, 80, True),
    ("q1p1_nonov", dict(sigma_f=0.5, length_scale=2.0, sigma_n=0.1, domain_lo=0.0,
                        domain_hi=10.0, cells=50, max_obs=9, novelty=None, beta=2.0),
     3, 60, False),
    ("q1p1_nomax", dict(sigma_f=0.5, length_scale=2.0, sigma_n=0.1, domain_lo=0.0,
                        domain_hi=10.0, cells=50, max_obs=None), 3, 50, False),
    ("q2p1_cert", dict(sigma_f=0.3, length_scale=[1.0, 2.0], sigma_n=0.01,
                       domain_lo=[-3.0, -2.0], domain_hi=[3.0, 4.0], cells=[12, 9],
                       max_obs=20), 10, 90, False),
    ("q2p2_ref", dict(sigma_f=1.5, length_scale=1.2, sigma_n=0.03, domain_lo=[0.0, 0.0],
                      domain_hi=[5.0, 5.0], mode="reference", max_obs=18), 12, 70, True),
    ("q2p2_cert", dict(sigma_f=1.5, length_scale=1.2, sigma_n=0.03, domain_lo=[0.0, 0.0],
                       domain_hi=[5.0, 5.0], cells=10, max_obs=25, beta=4.0), 5, 80, False),
]


def run(path, out_path):
    mod = load(path)
    out = {}
    with threadpool_limits(1):
        for name, params, n_fit, n_up, batch in CASES:
            rng = np.random.default_rng(zlib.crc32(name.encode()))
            q = np.atleast_1d(params["domain_lo"]).size
            p = 2 if "p2" in name else 1
            dlo = np.atleast_1d(np.asarray(params["domain_lo"], float))
            dhi = np.atleast_1d(np.asarray(params["domain_hi"], float))
            Z = rng.uniform(dlo, dhi, (n_fit, q))
            W = truth(Z, p) + 0.01 * rng.standard_normal((n_fit, p))
            gp = mod.GPLearner(**params, fit_hyperparameters=False)
            if "nomax" in name:
                gp.update(Z, W)  # update without prior data is fit
            else:
                gp.fit(Z, W if p > 1 else W[:, 0])
            record(out, f"{name}/fit", gp, rng, mod)
            zs = []
            for i in range(n_up):
                kind = rng.uniform()
                if kind < 0.3 and zs:  # repeat an old point: a skip candidate
                    z = zs[rng.integers(len(zs))] + 1e-4 * rng.standard_normal(q)
                else:
                    z = rng.uniform(dlo - 0.1 * (dhi - dlo), dhi + 0.1 * (dhi - dlo), q)
                zs.append(z)
                w = truth(z[None], p)[0] + 0.01 * rng.standard_normal(p)
                if batch and i % 10 == 9:
                    zb = rng.uniform(dlo, dhi, (4, q))
                    wb = truth(zb, p) + 0.01 * rng.standard_normal((4, p))
                    gp.update(zb, wb)
                else:
                    gp.update(z, w)
                for a in ("revision_", "n_obs_", "n_skipped_", "n_dropped_", "n_seen_",
                          "margin_", "fallback_", "rkhs_norm_"):
                    out.setdefault(f"{name}/trace_{a}", []).append(np.asarray(getattr(gp, a)))
                if i % 23 == 22:
                    record(out, f"{name}/u{i}", gp, rng, mod)
            record(out, f"{name}/end", gp, rng, mod)
            # a refit on the kept data
            gp2 = mod.GPLearner(**params).fit(np.array(gp.Z_), np.array(gp.W_))
            record(out, f"{name}/refit", gp2, rng, mod)
        out["errors"] = np.array(error_messages(mod))
    out = {k: (np.stack(v) if isinstance(v, list) else v) for k, v in out.items()}
    np.savez(out_path, **out)
    print(f"saved {len(out)} arrays to {out_path}")


def compare(a_path, b_path):
    a = np.load(a_path)
    b = np.load(b_path)
    ka, kb = set(a.files), set(b.files)
    bad = sorted(ka ^ kb)
    for k in sorted(ka & kb):
        x, y = a[k], b[k]
        if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y):
            bad.append(k)
    print(f"{len(ka & kb)} common arrays, {len(ka ^ kb)} missing on one side, "
          f"{len(bad)} differing")
    for k in bad[:20]:
        print("  DIFF", k)
    return not bad


if __name__ == "__main__":
    if sys.argv[1] == "--compare":
        sys.exit(0 if compare(sys.argv[2], sys.argv[3]) else 1)
    run(sys.argv[2] if len(sys.argv) > 2 else None, sys.argv[1])
