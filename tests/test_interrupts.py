"""Ctrl-C and SIGTERM reach the closed loop between steps (safemm.interrupts.StepBoundary),
even when the code that was running at the signal swallows the exception."""

from __future__ import annotations

import json
import signal
import threading

import pytest
from mcap.reader import make_reader

from safemm.interrupts import StepBoundary
from safemm.logging import McapLogger
from safemm.loop import run_scenario
from safemm.scenario import load_scenario


@pytest.fixture(autouse=True)
def _ctrl_c_raises():
    """Ctrl-C's Python handler, also where the tests run with SIGINT ignored (a
    background job of a non-interactive shell)."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def test_a_signal_inside_the_boundary_is_raised_at_the_check():
    with StepBoundary() as gate:
        signal.raise_signal(signal.SIGINT)
        assert gate.pending
        with pytest.raises(KeyboardInterrupt):
            gate.check()
        assert not gate.pending
        gate.check()  # nothing left
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_second_signal_before_the_check_raises_at_once():
    with StepBoundary() as gate:
        signal.raise_signal(signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
        assert not gate.pending


def test_a_signal_left_pending_at_the_end_is_raised_on_exit():
    with pytest.raises(KeyboardInterrupt):
        with StepBoundary():
            signal.raise_signal(signal.SIGINT)


def test_default_dispositions_and_other_threads_are_left_alone():
    before = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        with StepBoundary():
            assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
            assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
        seen = []

        def worker():
            with StepBoundary():
                seen.append(signal.getsignal(signal.SIGINT))

        t = threading.Thread(target=worker)
        t.start()
        t.join()
        assert seen == [signal.default_int_handler]
    finally:
        signal.signal(signal.SIGTERM, before)


class _Swallower:
    """A logger whose step, at ``k == at``, receives ``sig`` inside code that catches
    every exception: what a native library's callback did to ``safemm run``'s SIGTERM
    (the run kept flying after it, 1 in about 12 tries with a live Foxglove server)."""

    def __init__(self, sig: int, at: int) -> None:
        self.sig, self.at, self.steps, self.ended = sig, at, [], None

    def begin(self, info, gp) -> None:
        pass

    def log_step(self, record, gp) -> None:
        self.steps.append(record.k)
        if record.k == self.at:
            try:
                signal.raise_signal(self.sig)
                sum(range(10))  # the handler runs by here at the latest
            except BaseException:
                pass

    def end(self, summary) -> None:
        self.ended = summary


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_swallowed_signal_still_stops_the_mujoco_run_at_the_next_step(tmp_path, sig):
    from safemm.cli import _install_sigterm, _Terminated

    previous = _install_sigterm()  # safemm run's SIGTERM: raised once, then ignored
    try:
        probe = _Swallower(sig, at=2)
        mcap = tmp_path / "run.mcap"
        with pytest.raises(_Terminated if sig == signal.SIGTERM else KeyboardInterrupt):
            run_scenario(load_scenario("quad"), loggers=[McapLogger(mcap, frames=False), probe],
                         steps=40, progress=False)
    finally:
        signal.signal(signal.SIGTERM, previous[0])
    assert probe.steps == [0, 1, 2]
    assert probe.ended["interrupted"] is True and probe.ended["steps"] == 3
    with open(mcap, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["summary"]["interrupted"]) is True
    assert json.loads(meta["summary"]["steps"]) == 3
