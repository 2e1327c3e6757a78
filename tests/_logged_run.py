"""A real run of a scenario with both loggers, under test patches, for the tests that
drive a safety path on the plants (tests/test_hover_loop.py, tests/test_station_steps.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import rerun as rr

from safemm.logging import McapLogger, RerunLogger, default_blueprint
from safemm.loop import SafeController, run_scenario


def run_logged(scn, rrd: Path, mcap: Path, steps: int, patches, recording: str):
    """Run ``scn`` for ``steps`` steps onto ``rrd`` and ``mcap`` with ``patches``
    (``(object, attribute, value)`` triples for ``monkeypatch.setattr``) in force; returns ``(summary, step
    records, the action of every controller decision)``."""
    records: list = []
    laws: list = []
    real_step = SafeController.step

    def step(self, *a, **kw):
        dec = real_step(self, *a, **kw)
        laws.append(dec.action)
        return dec

    def loggers(info, gp0):
        rec = rr.RecordingStream(recording)
        rec.save(str(rrd), default_blueprint=default_blueprint(info, gp0))
        return [RerunLogger(rec), McapLogger(mcap)]

    with pytest.MonkeyPatch.context() as mp:
        for obj, attr, value in patches:
            mp.setattr(obj, attr, value)
        mp.setattr(SafeController, "step", step)
        summary = run_scenario(scn, loggers=loggers, steps=steps, progress=False,
                               on_step=records.append)
    return summary, records, laws
