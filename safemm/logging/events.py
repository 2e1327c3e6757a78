"""What a step says in the text log, and how loudly: shared by the rerun and the MCAP
logger so that both show the same lines at the same levels.

Levels: :data:`INFO`, :data:`WARNING`, :data:`ERROR`. The loop's events (strings in
``StepRecord.events``) are classified by their prefix: ``"UNSAFE:"`` is an error,
``"BAND:"`` (an observation outside the GP band the planner used) and
``"containment violated"`` are warnings, the rest are information. A record whose flags
say more than its events (``unsafe_hit``, ``band_violation``, ``contained``) gets the
missing line generated, so that every unsafe entry, band violation and containment miss
is in the log exactly once.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from safemm.records import StepRecord

__all__ = [
    "INFO",
    "WARNING",
    "ERROR",
    "LogLine",
    "event_level",
    "step_log_lines",
    "summary_level",
    "summary_safe",
    "MODE_LABELS",
]

INFO, WARNING, ERROR = "info", "warning", "error"

UNSAFE_PREFIX = "UNSAFE:"
BAND_PREFIX = "BAND:"
CONTAINMENT_PREFIX = "containment violated"

MODE_LABELS = {
    "goal": "goal plan",
    "explore": "explore plan",
    "fallback": "fallback: shifted plan + safety action",
}
"""Label of each mode's plan in the scene (rerun and Foxglove)."""


class LogLine(NamedTuple):
    """One line of the text log of a step."""

    level: str
    """:data:`INFO`, :data:`WARNING` or :data:`ERROR`."""
    kind: str
    """``"mode"`` for a mode change, ``"event"`` otherwise (rerun logs them apart)."""
    text: str


def event_level(event: str) -> str:
    """Level of one of the loop's event strings (by its prefix)."""
    if not isinstance(event, str):
        raise TypeError(f"an event must be a string, got {type(event).__name__}: {event!r}")
    if event.startswith(UNSAFE_PREFIX):
        return ERROR
    if event.startswith(BAND_PREFIX) or event.startswith(CONTAINMENT_PREFIX):
        return WARNING
    return INFO


def _excess_text(excess) -> str:
    if excess is None:
        return ""
    e = np.atleast_1d(np.asarray(excess, dtype=float))
    if e.size == 0:
        return ""
    return " by " + ", ".join(f"{v:.3g}" for v in e)


def step_log_lines(record: StepRecord, previous_mode: str | None) -> list[LogLine]:
    """The log lines of ``record`` given the mode of the step before (None at the start).

    Every line starts with ``k=<step>: ``.
    """
    k = record.k
    out: list[LogLine] = []
    change = f"mode {previous_mode} -> {record.mode}"
    if record.mode != previous_mode:
        level = WARNING if record.mode == "fallback" else INFO
        text = f"k={k}: {change}"
        if record.mode == "fallback":
            text += f" ({MODE_LABELS['fallback']})"
        out.append(LogLine(level, "mode", text))
    events = [ev for ev in record.events if ev != change]  # the loop may report it too
    for ev in events:
        out.append(LogLine(event_level(ev), "event", f"k={k}: {ev}"))
    if record.band_violation and not any(ev.startswith(BAND_PREFIX) for ev in events):
        out.append(LogLine(WARNING, "event", f"k={k}: {BAND_PREFIX} the observation lay outside the "
                                             f"GP band the planner used{_excess_text(record.band_excess)}"))
    if not record.contained and not any(ev.startswith(CONTAINMENT_PREFIX) for ev in events):
        out.append(LogLine(WARNING, "event", f"k={k}: {CONTAINMENT_PREFIX}: next state outside its predicted box"))
    if record.unsafe_hit and not any(ev.startswith(UNSAFE_PREFIX) for ev in events):
        out.append(LogLine(ERROR, "event", f"k={k}: {UNSAFE_PREFIX} the plant entered an unsafe box"))
    return out


def summary_level(summary: dict) -> str:
    """Level of the "run ended" line: error for an unsafe run, warning for an
    interrupted one or one with band violations, else information."""
    if not summary_safe(summary):
        return ERROR
    if summary.get("interrupted") or (summary.get("band_violations") or 0) > 0:
        return WARNING
    return INFO


def summary_safe(summary: dict) -> bool:
    """Whether a run summary says the run was safe: its ``safe`` key, else no unsafe
    entry (``unsafe_entries``, or ``unsafe_hits`` of older rebuilt summaries)."""
    if "safe" in summary and summary["safe"] is not None:
        return bool(summary["safe"])
    for key in ("unsafe_entries", "unsafe_hits"):
        if summary.get(key) is not None:
            return int(summary[key]) == 0
    return True
