"""A clean stop of the training loop on SIGTERM / SIGINT (the final checkpoint and the logs are
written, then ``trulyppo_learner.run.StopRequested`` is raised)."""

from __future__ import annotations

import logging
import signal
from typing import Any

log = logging.getLogger("trulyppo.learner")


class StopSignals:
    """SIGTERM and SIGINT stop the training loop cleanly. While collecting (``interruptible``)
    the signal interrupts the wait at once (no learner state is half-updated there); during an
    update it is honoured right after it. Only the main thread can install handlers; elsewhere
    (a test's worker thread) this is inert."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._interruptible = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                old = signal.signal(sig, self._handle)
                self._old.setdefault(sig, old)
        return self

    def reinstall(self) -> None:
        """Again, after something (Ray's core worker) installed handlers of its own."""
        if self._old:
            for sig in self._old:
                signal.signal(sig, self._handle)

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def _handle(self, signum: int, _frame: Any) -> None:
        first = self.signum is None
        self.signum = signum
        if first:
            log.warning("signal %d: stopping after the current step (final checkpoint)", signum)
        if self._interruptible:
            self._interruptible = False
            raise CollectInterrupted

    def collecting(self) -> _Interruptible:
        return _Interruptible(self)


class CollectInterrupted(Exception):
    """A stop signal arrived while the loop waited for chunks."""


class _Interruptible:
    def __init__(self, owner: StopSignals) -> None:
        self.owner = owner

    def __enter__(self) -> None:
        if self.owner.signum is not None:
            raise CollectInterrupted
        self.owner._interruptible = True

    def __exit__(self, *exc: object) -> None:
        self.owner._interruptible = False
