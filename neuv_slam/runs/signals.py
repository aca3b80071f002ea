"""SIGINT and SIGTERM as a request to stop between two steps (frames, refinement iterations)."""

from __future__ import annotations

import logging
import signal
import threading

__all__ = ["StopFlag"]

log = logging.getLogger("neuv_slam")


class StopFlag:
    """While entered, SIGINT (Ctrl-C) and SIGTERM set `signal_name` instead of raising in the
    middle of an update; the run checks it between steps. A second signal aborts at once
    (KeyboardInterrupt). Off the main thread (where handlers cannot be set) it only holds None."""

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._old: dict = {}

    @property
    def set(self) -> bool:
        return self.signal_name is not None

    def __call__(self) -> bool:
        return self.set

    def clear(self) -> None:
        """Forget the request once it is served (a live run's Ctrl-C ends its input only)."""
        self.signal_name = None

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is not threading.main_thread():
            return self

        def handler(signum, frame):
            if self.set:
                raise KeyboardInterrupt
            self.signal_name = signal.Signals(signum).name
            log.warning(
                "%s: stopping after this step, then writing outputs and a checkpoint",
                self.signal_name,
            )

        self._old = {s: signal.signal(s, handler) for s in self._SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
