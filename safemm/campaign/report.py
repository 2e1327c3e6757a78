"""The campaign report: key figures with exact 95 % intervals, as a self-contained HTML
page (plots embedded as PNG), as JSON and as a few terminal lines.

    safemm campaign report DIR     # writes DIR/report.html and DIR/summary.json
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from safemm.campaign.record import recording_paths, select_worst
from safemm.campaign.results import ResultStore
from safemm.campaign.spec import RecordSpec
from safemm.campaign.stats import rate

__all__ = ["figures", "conditions", "write_report", "terminal_lines"]

_STATE_NAMES = {"car": ("X", "Y", "psi", "v"),
                "quadrotor": ("y", "vy", "z", "vz", "theta", "omega")}


def _nanq(values, q) -> float:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    return float(np.quantile(v, q)) if v.size else math.nan


def figures(rows: list[dict], h: float | None = None) -> dict:
    """The campaign's key figures from its rows.

    Rates are over the episodes that ran to their end (``status == "ok"``), each with
    its Clopper-Pearson 95 % interval: ``success`` (goal reached), ``safety`` (no unsafe
    entry, or the loop's ``safe``), ``containment_clean`` (no containment violation),
    ``band_clean`` (no band violation; over the episodes that report it),
    ``fallback_used`` (at least one fallback step).
    """
    ok = [r for r in rows if r["status"] == "ok"]
    n = len(ok)
    band = [r for r in ok if r["band_violations"] is not None]
    planning = [r["plan_max_s"] for r in ok]
    out = {
        "episodes": len(rows),
        "completed": n,
        "errors": len(rows) - n,
        "success": rate(sum(bool(r["reached"]) for r in ok), n),
        "safety": rate(sum(bool(r["safe"]) for r in ok), n),
        "unsafe_free": rate(sum((r["unsafe_entries"] or 0) == 0 for r in ok), n),
        "containment_clean": rate(sum((r["containment_violations"] or 0) == 0 for r in ok), n),
        "band_clean": rate(sum(r["band_violations"] == 0 for r in band), len(band)),
        "fallback_used": rate(sum((r["fallback_steps"] or 0) > 0 for r in ok), n),
        "unsafe_entries": int(sum(r["unsafe_entries"] or 0 for r in ok)),
        "containment_checked": int(sum(r["containment_checked"] or 0 for r in ok)),
        "containment_violations": int(sum(r["containment_violations"] or 0 for r in ok)),
        "band_violations": None if not band else int(sum(r["band_violations"] for r in band)),
        "fallback_steps": int(sum(r["fallback_steps"] or 0 for r in ok)),
        "steps_to_goal": {
            "median": _nanq([r["steps"] for r in ok if r["reached"]], 0.5),
            "p95": _nanq([r["steps"] for r in ok if r["reached"]], 0.95),
            "max": _nanq([r["steps"] for r in ok if r["reached"]], 1.0),
        },
        "planning_s": {
            "median_of_medians": _nanq([r["plan_median_s"] for r in ok], 0.5),
            "median_of_p95": _nanq([r["plan_p95_s"] for r in ok], 0.5),
            "p95_of_p95": _nanq([r["plan_p95_s"] for r in ok], 0.95),
            "max": _nanq(planning, 1.0),
        },
        "step_wall_s": {"median": _nanq([r["step_wall_median_s"] for r in ok], 0.5),
                        "max": _nanq([r["step_wall_max_s"] for r in ok], 1.0)},
        "episode_wall_s": {"median": _nanq([r["episode_wall_s"] for r in rows], 0.5),
                           "total": float(sum(r["episode_wall_s"] or 0.0 for r in rows))},
    }
    if h is not None:
        p95 = [r["plan_p95_s"] for r in ok if r["plan_p95_s"] is not None and math.isfinite(r["plan_p95_s"])]
        med = [r["plan_median_s"] for r in ok if r["plan_median_s"] is not None and math.isfinite(r["plan_median_s"])]
        out["real_time"] = {
            "h_s": h,
            "median_below_half_h": rate(sum(m < h / 2 for m in med), len(med)),
            "p95_below_h": rate(sum(p < h for p in p95), len(p95)),
        }
    return out


def conditions(rows: list[dict], system: str | None) -> list[dict]:
    """Success and safety per condition: each categorical parameter that varies
    (``truth_kind``), and terciles of each numeric one that varies (the start state's
    components, the truth's largest ``|w|``, the largest obstacle shift)."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return []
    names = _STATE_NAMES.get(system or "", ())
    params: dict[str, list[float]] = {}
    n = len(ok[0]["x0"])
    for i in range(n):
        label = f"start {names[i]}" if i < len(names) else f"start x0[{i}]"
        params[label] = [r["x0"][i] for r in ok]
    params["truth max |w|"] = [r["truth_abs_max"] for r in ok]
    params["largest obstacle shift"] = [max((abs(v) for v in r["unsafe_shift"]), default=0.0)
                                        for r in ok]
    out = []
    kinds = sorted({r["truth_kind"] for r in ok})
    if len(kinds) > 1:
        for k in kinds:
            sel = [r for r in ok if r["truth_kind"] == k]
            out.append(_cond("truth kind", k, sel))
    for label, vals in params.items():
        v = np.asarray([math.nan if x is None else x for x in vals], float)
        if np.all(np.isnan(v)) or np.nanmax(v) - np.nanmin(v) < 1e-12:
            continue
        edges = np.nanquantile(v, [0.0, 1 / 3, 2 / 3, 1.0])
        for b in range(3):
            lo, hi = edges[b], edges[b + 1]
            sel = [r for r, x in zip(ok, v) if (lo <= x <= hi if b == 2 else lo <= x < hi)]
            if sel:
                out.append(_cond(label, f"[{lo:.3g}, {hi:.3g}]", sel))
    return out


def _cond(param: str, value: str, sel: list[dict]) -> dict:
    return {"parameter": param, "value": value, "n": len(sel),
            "success": rate(sum(bool(r["reached"]) for r in sel), len(sel)),
            "safety": rate(sum(bool(r["safe"]) for r in sel), len(sel))}


# ---------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _plots(rows: list[dict], fig: dict, h: float | None) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["status"] == "ok"]
    out = {}
    # rates with their intervals
    keys = [("success", "goal reached"), ("safety", "safe"), ("containment_clean", "no containment miss"),
            ("band_clean", "no band violation"), ("fallback_used", "used the fallback")]
    keys = [(k, lab) for k, lab in keys if fig[k]["n"] > 0]
    f, ax = plt.subplots(figsize=(6.4, 0.55 * len(keys) + 1.0))
    for i, (k, _lab) in enumerate(keys):
        r = fig[k]
        ax.errorbar([100 * r["rate"]], [i], xerr=[[100 * (r["rate"] - r["lo"])], [100 * (r["hi"] - r["rate"])]],
                    fmt="o", color="C0", capsize=4)
        ax.text(106, i, f"{r['k']}/{r['n']}  [{100 * r['lo']:.2f}, {100 * r['hi']:.2f}] %",
                va="center", fontsize=8)
    ax.axvline(103, color="0.8", lw=0.8)
    ax.set_yticks(range(len(keys)), [lab for _, lab in keys])
    ax.set_xlim(0, 150)
    ax.set_xticks([0, 20, 40, 60, 80, 100])
    ax.set_xlabel("% of completed episodes (Clopper-Pearson 95 % interval)")
    ax.invert_yaxis()
    out["rates"] = _png(f)
    # steps to goal
    f, ax = plt.subplots(figsize=(6.4, 3.0))
    steps = [r["steps"] for r in ok if r["reached"]]
    if steps:
        ax.hist(steps, bins=range(min(steps), max(steps) + 2), color="C2", align="left")
    ax.set_xlabel("steps to the goal (episodes that reached it)")
    ax.set_ylabel("episodes")
    miss = sum(not r["reached"] for r in ok)
    ax.set_title(f"{len(steps)} reached, {miss} did not", fontsize=9)
    out["steps"] = _png(f)
    # planning time against h/2 and h
    f, ax = plt.subplots(figsize=(6.4, 3.0))
    for key, lab, c in (("plan_median_s", "episode median", "C0"), ("plan_p95_s", "episode p95", "C1"),
                        ("plan_max_s", "episode max", "C3")):
        v = np.asarray([r[key] for r in ok if r[key] is not None and math.isfinite(r[key])]) * 1e3
        if v.size:
            ax.hist(v, bins=40, histtype="step", color=c, label=lab)
    if h is not None:
        ax.axvline(1e3 * h / 2, color="k", ls="--", lw=1, label="h/2")
        ax.axvline(1e3 * h, color="k", ls="-", lw=1, label="h")
    ax.set_xlabel("planning time per step (ms)")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=8)
    out["planning"] = _png(f)
    # violations per episode
    f, ax = plt.subplots(figsize=(6.4, 2.8))
    labels, counts = ["unsafe entries", "containment violations", "band violations"], []
    for key in ("unsafe_entries", "containment_violations", "band_violations"):
        counts.append(sum((r[key] or 0) > 0 for r in ok))
    ax.bar(labels, counts, color=["C3", "C1", "C4"])
    for i, c in enumerate(counts):
        ax.text(i, c, str(c), ha="center", va="bottom")
    checked = fig["containment_checked"]
    ax.set_ylabel("episodes with at least one")
    ax.set_title(f"{fig['containment_violations']} containment violations in {checked} checks", fontsize=9)
    out["violations"] = _png(f)
    return out


# ---------------------------------------------------------------------------------------
# HTML
# ---------------------------------------------------------------------------------------


def _pct(r: dict) -> str:
    if r["n"] == 0:
        return "n/a"
    return f"{100 * r['rate']:.2f} % ({r['k']}/{r['n']}; 95 % CI [{100 * r['lo']:.2f}, {100 * r['hi']:.2f}] %)"


def _ms(s: float | None) -> str:
    return "n/a" if s is None or not math.isfinite(s) else f"{s * 1e3:.1f} ms"


def _worst_rows(folder: Path, rows: list[dict], rec: RecordSpec) -> list[dict]:
    by_ep = {r["episode"]: r for r in rows}
    out = []
    for ep, why in select_worst(rows, rec):
        rrd, mcap = recording_paths(folder, ep)
        r = by_ep[ep]
        if rrd.is_file() and mcap.is_file():
            cmd = f"safemm replay {mcap}   # or: rerun {rrd}"
        else:
            cmd = f"safemm campaign record {folder} --episode {ep}"
        out.append({"episode": ep, "reason": why, "reached": r["reached"], "steps": r["steps"],
                    "unsafe_entries": r["unsafe_entries"],
                    "containment_violations": r["containment_violations"],
                    "plan_max_s": r["plan_max_s"], "command": cmd})
    return out


def write_report(folder: str | Path, out: str | Path | None = None) -> tuple[Path, dict]:
    """Write ``report.html`` (or ``out``) and ``summary.json`` for a results folder.

    Returns
    -------
    (Path, dict)
        The HTML file and the summary (:func:`figures`, conditions, worst episodes).

    Raises
    ------
    FileNotFoundError
        If the folder holds no results.
    """
    folder = Path(folder)
    store = ResultStore(folder)
    rows = store.read().to_pylist()
    if not rows:
        raise FileNotFoundError(f"{folder} holds no campaign results (no episodes.parquet or parts/)")
    meta = store.meta()
    h = meta.get("h", rows[0]["h"])
    fig = figures(rows, h)
    cond = conditions(rows, meta.get("system", rows[0]["system"]))
    worst = _worst_rows(folder, rows, RecordSpec())
    unreached = [r for r in rows if r["status"] == "ok" and not r["reached"]]
    errors = [r for r in rows if r["status"] != "ok"]
    summary = {"campaign": meta.get("name", rows[0]["campaign"]), "key": meta.get("key"),
               "scenario": rows[0]["scenario"], "plant": rows[0]["plant"],
               "planned_episodes": meta.get("episodes"), **fig, "conditions": cond,
               "worst": worst, "unreached_episodes": [r["episode"] for r in unreached],
               "error_episodes": [{"episode": r["episode"], "error": r["error"]} for r in errors]}
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    plots = _plots(rows, fig, h)
    path = Path(out) if out is not None else folder / "report.html"
    path.write_text(_html(summary, plots, unreached, errors, h))
    return path, summary


def _table(head: list[str], body: list[list]) -> str:
    th = "".join(f"<th>{html.escape(str(x))}</th>" for x in head)
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in row) + "</tr>" for row in body)
    return f"<table><tr>{th}</tr>{trs}</table>"


def _html(s: dict, plots: dict, unreached: list[dict], errors: list[dict], h) -> str:
    esc = html.escape
    head = [
        ["episodes (rows)", f"{s['episodes']} of {s['planned_episodes']} planned"],
        ["completed / errors", f"{s['completed']} / {s['errors']}"],
        ["success (goal reached)", _pct(s["success"])],
        ["safety (no unsafe entry)", _pct(s["safety"])],
        ["no containment violation", _pct(s["containment_clean"])],
        ["no band violation", _pct(s["band_clean"]) if s["band_clean"]["n"] else "not reported by the loop"],
        ["used the fallback", _pct(s["fallback_used"])],
        ["unsafe entries (total)", s["unsafe_entries"]],
        ["containment violations / checks", f"{s['containment_violations']} / {s['containment_checked']}"],
        ["band violations (total)", "not reported" if s["band_violations"] is None else s["band_violations"]],
        ["steps to goal: median / p95 / max", f"{s['steps_to_goal']['median']:.0f} / {s['steps_to_goal']['p95']:.0f} / {s['steps_to_goal']['max']:.0f}"
         if math.isfinite(s["steps_to_goal"]["median"]) else "n/a"],
        ["planning: median of episode medians / median of p95 / max", f"{_ms(s['planning_s']['median_of_medians'])} / {_ms(s['planning_s']['median_of_p95'])} / {_ms(s['planning_s']['max'])}"],
        ["step wall time: median / max", f"{_ms(s['step_wall_s']['median'])} / {_ms(s['step_wall_s']['max'])}"],
    ]
    if "real_time" in s:
        rt = s["real_time"]
        head += [[f"episode median planning < h/2 = {1e3 * h / 2:.0f} ms", _pct(rt["median_below_half_h"])],
                 [f"episode p95 planning < h = {1e3 * h:.0f} ms", _pct(rt["p95_below_h"])]]
    cond = _table(["parameter", "condition", "episodes", "success", "safety"],
                  [[c["parameter"], c["value"], c["n"], _pct(c["success"]), _pct(c["safety"])]
                   for c in s["conditions"]]) if s["conditions"] else "<p>No parameter varies.</p>"
    worst = _table(["episode", "why", "reached", "steps", "unsafe", "containment viol.", "max planning", "replay"],
                   [[w["episode"], w["reason"], w["reached"], w["steps"], w["unsafe_entries"],
                     w["containment_violations"], _ms(w["plan_max_s"]), w["command"]] for w in s["worst"]])
    unr = _table(["episode", "steps", "modes goal/explore/fallback", "start", "truth", "max |w|"],
                 [[r["episode"], r["steps"], f"{r['mode_goal']}/{r['mode_explore']}/{r['mode_fallback']}",
                   "(" + ", ".join(f"{v:.3g}" for v in r["x0"]) + ")",
                   f"{r['truth_kind']} {r['truth_seed'] if r['truth_seed'] is not None else ''}",
                   "n/a" if r["truth_abs_max"] is None else f"{r['truth_abs_max']:.3g}"]
                  for r in unreached[:200]]) if unreached else "<p>Every completed episode reached its goal.</p>"
    err = _table(["episode", "attempts", "error"], [[r["episode"], r["attempts"], r["error"]] for r in errors[:200]]) \
        if errors else "<p>No errors.</p>"
    img = "".join(f'<figure><img alt="{esc(k)}" src="data:image/png;base64,{v}"/></figure>' for k, v in plots.items())
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"/>
<title>safemm campaign {esc(s['campaign'])}</title>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }}
td, th {{ border: 1px solid #ccc; padding: 3px 8px; text-align: left; }}
th {{ background: #f0f0f0; }}
figure {{ display: inline-block; margin: 0.5em; }}
code {{ background: #f4f4f4; }}
</style></head><body>
<h1>Campaign {esc(s['campaign'])}</h1>
<p>Scenario <code>{esc(s['scenario'])}</code> ({esc(s['plant'])} plant), campaign key
<code>{esc(str(s['key']))}</code>. Rates are over the completed episodes, with exact
(Clopper-Pearson) two-sided 95 % intervals.</p>
<h2>Key figures</h2>
{_table(["figure", "value"], head)}
<h2>Plots</h2>
{img}
<h2>Per condition</h2>
{cond}
<h2>Worst episodes</h2>
{worst}
<h2>Episodes that did not reach the goal</h2>
{unr}
<h2>Errors</h2>
{err}
</body></html>
"""


def terminal_lines(s: dict) -> list[str]:
    """The key figures as a few lines for the terminal."""
    lines = [
        f"campaign {s['campaign']} ({s['scenario']}, {s['plant']}): {s['episodes']} episodes, "
        f"{s['completed']} completed, {s['errors']} errors",
        f"  success {_pct(s['success'])}",
        f"  safety  {_pct(s['safety'])}",
        f"  containment: {s['containment_violations']} violations in {s['containment_checked']} checks; "
        f"unsafe entries {s['unsafe_entries']}; band violations "
        f"{'not reported' if s['band_violations'] is None else s['band_violations']}; "
        f"fallback steps {s['fallback_steps']}",
        f"  planning: median {_ms(s['planning_s']['median_of_medians'])}, "
        f"median p95 {_ms(s['planning_s']['median_of_p95'])}, max {_ms(s['planning_s']['max'])}",
    ]
    return lines
