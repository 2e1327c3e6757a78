"""Interrupts delivered between steps.

Python runs a signal handler in the main thread between two bytecodes, wherever that
thread is, and the exception the handler raises (Ctrl-C's ``KeyboardInterrupt``, ``safemm
run``'s SIGTERM) starts from there. Raised inside a library call that catches it (a
callback of a native extension that reports the error and carries on), it is lost: the
run goes on, and a run whose handler raises only once (SIGTERM) can then no longer be
stopped. Seen: a CI run's ``safemm run`` of the MuJoCo quadrotor with a live Foxglove
server kept flying after SIGTERM, and so did 1 of 12 such runs on the 2-core machine
(their stacks after the signal: stepping on, no exception); ``tests/test_interrupts.py``
drives the case with a logger that swallows the exception.

:class:`StepBoundary` defers the handlers' exceptions to points the caller chooses (the
closed loop checks between steps and between a step's stages): a signal records itself,
:meth:`StepBoundary.check` raises it. A second signal of the same kind before that check
raises at once (the user insists; the loggers are still closed by the loop's ``finally``).
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

DEFERRED = (signal.SIGINT, signal.SIGTERM)
"""The signals whose Python handlers :class:`StepBoundary` defers."""


class StepBoundary:
    """Context manager: while inside, the Python handlers of :data:`DEFERRED` run at
    :meth:`check` instead of where the signal arrives.

    Only handlers set from Python are deferred (``signal.default_int_handler`` for
    Ctrl-C, ``safemm run``'s SIGTERM handler); a default or ignored disposition is left
    alone (SIGTERM's default ends the process, which defers nothing). Outside the main
    thread, where handlers cannot be set, it does nothing. The previous handlers are
    restored on exit; a signal recorded and not yet raised when the block ends is raised
    then (no stop request is lost).
    """

    def __init__(self) -> None:
        self._saved: dict[int, object] = {}
        self._pending: list[tuple[int, FrameType | None]] = []

    def __enter__(self) -> StepBoundary:
        if threading.current_thread() is not threading.main_thread():
            return self
        for sig in DEFERRED:
            old = signal.getsignal(sig)
            if callable(old):
                self._saved[sig] = old
                signal.signal(sig, self._record)
        return self

    def _record(self, signum: int, frame: FrameType | None) -> None:
        if any(s == signum for s, _ in self._pending):
            self._pending.clear()
            self._saved[signum](signum, frame)  # asked twice: at once
            return
        self._pending.append((signum, frame))

    @property
    def pending(self) -> bool:
        """Whether a signal waits for the next :meth:`check`."""
        return bool(self._pending)

    def check(self) -> None:
        """Run the first recorded signal's handler here (it raises, as a rule)."""
        if self._pending:
            signum, frame = self._pending[0]
            self._pending.clear()
            self._saved[signum](signum, frame)

    def __exit__(self, exc_type, exc, tb) -> None:
        for sig, old in self._saved.items():
            signal.signal(sig, old)
        try:
            if exc_type is None:
                self.check()  # the restored handler, now in force
        finally:
            self._saved, self._pending = {}, []
