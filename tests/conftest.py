"""Shared fixtures."""

import os

# MuJoCo picks its GL backend at its first import: offscreen EGL for every test, whichever
# module imports mujoco first (the package sets the same default, but only when it is
# imported before mujoco)
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import rerun as rr


@pytest.fixture
def strict_rerun():
    """rerun's strict mode for the test: silent logging warnings become errors."""
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)
