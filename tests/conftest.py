"""Shared fixtures."""

import pytest
import rerun as rr


@pytest.fixture
def strict_rerun():
    """rerun's strict mode for the test: silent logging warnings become errors."""
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)
