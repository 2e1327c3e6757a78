"""The car's brake (:class:`Brake`, also :class:`safemm.safety.Brake`) and when a step-held
brake's stopping certificate holds (issue 21).

The brake certificate of :mod:`safemm.certify` (``_certify_brake``, ``_swept``) is derived
for one model: under the brake ``(a, delta) = (sat(-v / h), 0)`` the car's eqs. (13)-(15)
become ::

    X' = v cos(psi)    Y' = v sin(psi)    psi' = 0    v' = (1 - g) a

so the heading is frozen, the speed decays geometrically (:meth:`Brake.stopping`) and the
states swept lie along the heading. Any other system, or any other object with a
``stopping`` method, would get a certificate that does not hold (a rover whose speed is
``x[0]`` and heading ``x[1]`` would be certified along the wrong axes).
:func:`brake_refusal` therefore accepts exactly

- the built-in :class:`Brake` (its type, not a subclass: the law and the bound are the
  ones proved), on
- the built-in :class:`~safemm.systems.KinematicBicycle`, or a declared system whose
  field under ``delta = 0`` *is* the model above: each component is checked structurally
  equal (casadi ``is_equal`` after ``simplify``) to the expression of the model, with the
  one unknown function entering as ``(1 - g) a``. The check is symbolic, so an accepted
  system obeys the model everywhere; a system written differently (``a - g a``) is
  refused, which is conservative, never unsound.

Everything else is refused with one line saying what to use instead: for a declared
system that can stop, ``controller = "auto-brake"`` (:mod:`safemm.autobrake`) derives a
brake and its stopping certificate from ``f`` itself (:mod:`safemm.settle`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safemm.box import Box

__all__ = ["Brake", "brake_refusal", "car_layout"]

_ALTERNATIVE = ("use controller = 'auto-brake' (a brake and its stopping certificate "
                "generated from the declared model, for systems that can stop), 'auto' (a "
                "certified station-keeping law), a feedback law (hold = 'continuous'), or "
                "[safety] certify = false")


@dataclass(frozen=True)
class Brake:
    """The car's safety action: ``a = -v / h`` saturated to ``U``, ``delta = 0``, held for
    a step. With ``delta = 0`` the heading is frozen (eq. (13), ``beta(0) = 0``) and the
    speed decays geometrically, so the car comes to rest within a stopping distance that
    :meth:`stopping` bounds."""

    h: float
    """Control step (s)."""
    input_box: Box
    """``U``."""
    hold: str = "step"

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        a = np.clip(-x[3] / self.h, self.input_box.lo[0], self.input_box.hi[0])
        return np.array([a, 0.0])

    def stopping(self, v_max: float, w_lo: float, w_hi: float, residual=None,
                 max_steps: int = 10_000) -> np.ndarray | None:
        """Sound bounds on ``|v|`` at the step ends of a brake from ``|v| <= v_max``.

        The lost share ``w = g(X, Y)`` is only known to lie in ``[w_lo, w_hi]`` along the
        way. Over a step the held ``a = sat(-v_k / h)`` gives
        ``v_{k+1} = v_k + a int_0^h (1 - w) dt``: unsaturated, ``|v_{k+1}| <= rho |v_k|``
        with ``rho = max(|w_lo|, |w_hi|)``; saturated (``|v_k| > a_max h``),
        ``|v_{k+1}| <= max(|v_k| - (1 - w_hi) a_max h, (1 - w_lo) a_max h - |v_k|)``;
        within the step ``|v| <= |v_k|`` (the speed moves linearly towards, and at most
        ``|w| |v_k|`` past, zero). ``residual`` ``(r_v, r_xy)`` is a model-error bound
        *relative to the speed* (per unit of speed: ``r_v`` m/s^2 and ``r_xy`` m/s of error
        per m/s), as measured for the MuJoCo car (``models/README.md``); it adds
        ``r_v h |v_k|`` per step.

        Returns
        -------
        ndarray or None
            ``V_0 = v_max, V_1, ...`` until ``V_k`` is below ``1e-9 v_max``, the last entry
            being the geometric tail ``V_K / (1 - rho)`` summed (so that
            ``h * sum(V)`` bounds the distance travelled); None when the brake cannot be
            shown to stop (``rho >= 1`` or ``w_hi >= 1``).
        """
        r_v = 0.0 if residual is None else float(residual[0])
        rho = max(abs(w_lo), abs(w_hi)) + r_v * self.h
        a_max = min(-self.input_box.lo[0], self.input_box.hi[0])
        if rho >= 1.0 or w_hi >= 1.0 or a_max <= 0:
            return None
        out = [float(v_max)]
        v = float(v_max)
        for _ in range(max_steps):
            if v <= 1e-9 * max(v_max, 1e-300):
                break
            if v <= a_max * self.h:
                out.append(v * rho / (1.0 - rho))  # geometric tail, summed
                return np.array(out)
            v = max(v - (1.0 - w_hi) * a_max * self.h, (1.0 - w_lo) * a_max * self.h - v, 0.0)
            v += r_v * self.h * out[-1]
            out.append(v)
        else:
            return None
        return np.array(out)


def car_layout(system) -> bool:
    """Whether ``system`` obeys the braking car's model of the module docstring."""
    from safemm.systems import KinematicBicycle

    if isinstance(system, KinematicBicycle):
        return True
    if not hasattr(system, "function") or (system.n, system.m, system.p) != (4, 2, 1):
        return False
    import casadi as ca

    x = ca.SX.sym("x", 4)
    a = ca.SX.sym("a")
    w = ca.SX.sym("w", 1)
    f = system.function(x, ca.vertcat(a, 0), w)
    model = [x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]), ca.SX(0), (1 - w[0]) * a]
    return all(ca.is_equal(ca.simplify(f[i]), ca.simplify(model[i]), 64) for i in range(4))


def brake_refusal(system, safety) -> str | None:
    """None when the brake certificate of :mod:`safemm.certify` holds for ``safety`` on
    ``system`` (module docstring), else the one-line reason and what to do instead."""
    if type(safety) is not Brake:
        return (f"a {type(safety).__name__} with a 'stopping' bound is not certified: the brake "
                "certificate is derived only for the built-in car brake (safemm.safety.Brake) "
                f"on the car's model; {_ALTERNATIVE}")
    if not car_layout(system):
        names = list(getattr(system, "state_names", ()))
        return (f"the brake certificate assumes the car's model (X' = v cos psi, Y' = v sin psi, "
                f"psi' = 0, v' = (1 - g) a with delta = 0); system {system.name!r} with states "
                f"{names} is not it; {_ALTERNATIVE}")
    return None
