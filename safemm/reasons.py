"""Why a return was not certified, in words a user can act on (issue 21).

The certifier's reasons (:class:`~safemm.certify.ReturnCertificate`) name what failed;
:func:`kind` groups them (numbers dropped), :func:`hint` says what to change, and
:func:`fallback_kind` names why a fallback step ran with no certified return in force.
"""

from __future__ import annotations

import re

__all__ = ["kind", "hint", "start_line", "fallback_kind", "HINTS", "CERTIFY_OFF"]

HINTS = (
    ("no forward-invariant box",
     "the law holds no invariant box inside the safe box under the GP band: widen the safe "
     "box around the law's target, give initial_observations near the target (a narrower "
     "band), or lower gp.sigma_f / gp.beta"),
    ("did not reach the invariant box",
     "raise [safety] t_max, or start nearer the law's target"),
    ("meets an unsafe box",
     "the return passes an unsafe box: move [safety] target or the start away from it"),
    ("leaves the law's domain",
     "the law's inputs leave U on the way back: start nearer the target or widen the input box"),
    ("no enclosure verified",
     "lower [safety] tau (shorter sub-steps of the return tube)"),
    ("brake cannot be shown to stop",
     "the GP band lets the unknown take the brake's authority at those speeds: narrow the "
     "band (initial_observations, gp.sigma_f, gp.beta) or widen the input box"),
    ("stopping region meets an unsafe box",
     "the brake's stopping distance reaches an unsafe box: give the unsafe boxes more room "
     "or start slower"),
    ("brake", "use controller = 'auto', 'auto-brake' or a feedback law"),
    ("unbounded", "the box is unbounded: bound the safe box"),
)
"""``(fragment of a certifier reason, what to change)`` pairs, first match wins."""


def kind(reason: str) -> str:
    """``reason`` without its numbers (times, bounds): the kind it is counted under."""
    text = re.sub(r"\s*at t = [\d.]+ s", "", str(reason))
    return re.sub(r"[-+]?\d+(\.\d+)?([eE][-+]?\d+)?", "#", text).strip() or "not certified"


def hint(reason: str) -> str:
    """What to change so that a return of this ``reason`` may certify."""
    for frag, text in HINTS:
        if frag in reason:
            return text
    return "see docs/scenario_schema.md, [safety]"


CERTIFY_OFF = ("[safety] certify = false: no explore plan's return is proved; a fallback "
               "step trusts the paper's Assumption 1 (docs/limitations.md)")
"""The line a run with ``[safety] certify = false`` prints (and logs) at its start."""


def start_line(x0, reason: str) -> str:
    """The one line a run prints (and logs) when no return is certified from its start."""
    x = [round(float(v), 6) for v in x0]
    return (f"no return is certified from the start x0 = {x}: {reason}; {hint(reason)} "
            "(every fallback step is uncertified until an explore plan certifies one)")


def fallback_kind(decision, counts: dict | None, start_reason: str | None = None) -> str:
    """Why a fallback step has no certified return: the explore solve's status and the
    certifier's most frequent reason for this step's final boxes (``counts``, kind ->
    number, from :func:`kind`), else why the start was not certified (``start_reason``)."""
    tried = [r for r in getattr(decision, "tried", ()) if r.mode == "explore"]
    status = tried[-1].status if tried else "no explore solve"
    if status == "return not certified" and counts:
        top = max(counts, key=counts.get)
        return f"explore plans' returns not certified: {top}"
    if status in ("infeasible", "uncertified"):
        tail = f"; from the start: {kind(start_reason)}" if start_reason else ""
        return f"no explore plan stays within the sets (infeasible){tail}"
    if status == "return not certified":
        return "explore plans' returns not certified"
    return f"explore: {status}"
