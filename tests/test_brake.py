"""Brake certificates only where they hold (issue 21, ``safemm.brake``): the car's brake
certificate assumes the car's model, so a system laid out otherwise is refused, and the
refusal is shown necessary by a Monte Carlo oracle that the unchecked certificate fails."""

import casadi as ca
import numpy as np
import pytest

import safemm.brake as brake_mod
from safemm.box import Box
from safemm.brake import brake_refusal, car_layout
from safemm.certify import ReturnCertifier
from safemm.declare import declare, declare_car
from safemm.reach import IntervalBound
from safemm.safety import Brake
from safemm.systems import KinematicBicycle

H = 0.2
U = Box([-3.0, -0.5], [3.0, 0.5])


def rover():
    """A rover laid out (v, psi, X, Y), unlike the car's (X, Y, psi, v)."""
    return declare(
        "rover", states={"v": "m/s", "psi": "rad", "X": "m", "Y": "m"},
        inputs={"a": "m/s^2", "r": "rad/s"}, unknowns={"k": ("1", ("X", "Y"))},
        input_box=(U.lo, U.hi),
        f=lambda x, u, w: [(1 - w[0]) * u[0], u[1], x[0] * ca.cos(x[1]), x[0] * ca.sin(x[1])],
    )


class OwnBrake:
    """A user's step-held action with a stopping bound (not the proved one)."""

    hold = "step"

    def __call__(self, x):
        return np.array([-np.clip(x[0] / H, -3, 3), 0.0])

    def stopping(self, v_max, w_lo, w_hi, residual=None):
        return np.array([v_max, 0.0])


def test_the_car_layout_is_recognised_symbolically():
    assert car_layout(KinematicBicycle())
    assert car_layout(declare_car())
    assert not car_layout(rover())
    # the car's model written differently is refused (conservative, not unsound)
    other = declare("car2", states={"X": "m", "Y": "m", "psi": "rad", "v": "m/s"},
                    inputs={"a": "m/s^2", "delta": "rad"}, unknowns={"g": ("1", ("X", "Y"))},
                    input_box=(U.lo, U.hi),
                    f=lambda x, u, w: [x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]),
                                       0.0 * x[3] + u[1], u[0] - w[0] * u[0] + 0.5 * u[1]])
    assert not car_layout(other)
    assert brake_refusal(declare_car(), Brake(H, U)) is None


def test_a_rover_laid_out_otherwise_is_refused_in_one_line():
    with pytest.raises(ValueError, match="the brake certificate assumes the car's model") as e:
        ReturnCertifier(rover(), Brake(H, U), (), Box(np.full(4, -9.0), np.full(4, 9.0)))
    assert "\n" not in str(e.value) and "controller = 'auto-brake'" in str(e.value)
    with pytest.raises(ValueError, match="OwnBrake with a 'stopping' bound is not certified"):
        ReturnCertifier(KinematicBicycle(), OwnBrake(), (), Box(np.full(4, -9.0), np.full(4, 9.0)))


def test_the_unchecked_certificate_would_fail_the_monte_carlo_oracle(monkeypatch):
    """With the check bypassed the rover gets a 'certificate' whose region the rover's
    own trajectories under the brake leave: the refusal above is needed."""
    monkeypatch.setattr(brake_mod, "brake_refusal", lambda system, safety: None)
    system, brake = rover(), Brake(H, U)
    bound = IntervalBound(np.array([0.0]), np.array([0.2]))
    cert = ReturnCertifier(system, brake, (), Box(np.full(4, -50.0), np.full(4, 50.0)))
    lo, hi = np.array([1.8, 0.0, 0.0, -0.05]), np.array([2.0, 0.1, 0.1, 0.05])
    c = cert.certify(bound, lo[None], hi[None])[0]
    assert c.certified  # what the unchecked certifier claimed
    rng = np.random.default_rng(0)
    escapes = 0
    for _ in range(200):
        x = rng.uniform(lo, hi)
        k = rng.uniform(0.0, 0.2)
        for _ in range(20):
            u = brake(x)
            for _ in range(20):  # Euler at h / 20
                x = x + H / 20 * system.f(x, u, np.array([k]))
            if np.any(x < c.final.lo - 1e-9) or np.any(x > c.final.hi + 1e-9):
                escapes += 1
                break
    assert escapes > 0
