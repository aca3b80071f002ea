"""A live stream read as it comes: the newest item only, the ones the reader was too slow for dropped.

A camera delivers framesets at its own rate (30 per second for a RealSense) whether or not the run
keeps up. `LiveFeed` reads the stream in a background thread into a one-item buffer; `take()` hands
out the newest item not yet taken, waiting for one when there is none. Items replaced in the buffer
before anyone took them are dropped and counted: when tracking and mapping take longer than a frame
interval, the run processes the latest view instead of falling further and further behind.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Generic, TypeVar

__all__ = ["LiveFeed", "StreamEnded"]

T = TypeVar("T")


class StreamEnded(Exception):
    """The stream stopped (ended, failed, or gave nothing for the timeout) before the next item."""


class LiveFeed(Generic[T]):
    """The newest item of `stream`, read by a background thread (module docstring).

    stream: the live source's iterator (its `finally` releases the device: it is closed by `close`
    from the reading thread); timeout_s: the longest wait for a new item in `take`.
    """

    def __init__(self, stream: Iterator[T], timeout_s: float) -> None:
        self._stream = stream
        self._timeout_s = timeout_s
        self._cond = threading.Condition()
        self._latest: T | None = None
        self._received = 0  # items the stream delivered
        self._taken = 0  # of which handed out by take()
        self._last_taken = 0  # the `_received` count of the item taken last
        self._dropped = 0
        self._ended = False
        self._error: BaseException | None = None
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._read, name="live-feed", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for item in self._stream:
                if self._closing.is_set():  # what comes after close() is not counted
                    break
                with self._cond:
                    if self._received > self._last_taken:
                        self._dropped += 1  # the buffered item was never taken
                    self._latest = item
                    self._received += 1
                    self._cond.notify_all()
        except BaseException as e:  # handed to the reader, at its next take()
            self._error = e
        finally:
            close = getattr(self._stream, "close", None)
            if close is not None:
                close()
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def take(self) -> T:
        """The newest item not taken yet, waiting up to the timeout for one; raises StreamEnded
        when the stream ended or failed first (the failure as its cause)."""
        with self._cond:
            fresh = self._cond.wait_for(
                lambda: self._received > self._last_taken or self._ended, self._timeout_s
            )
            if self._received > self._last_taken:
                self._last_taken = self._received
                self._taken += 1
                return self._latest
            if self._error is not None:
                raise StreamEnded(f"the stream failed: {self._error}") from self._error
            if not fresh:
                raise StreamEnded(f"no new frame for {self._timeout_s:g} s")
            raise StreamEnded("the stream ended")

    def stats(self) -> dict[str, int]:
        """Items received from the stream, taken by the run, and dropped unread."""
        with self._cond:
            return {"received": self._received, "taken": self._taken, "dropped": self._dropped}

    def close(self) -> None:
        """Stop reading and counting (the reading thread closes the stream at its next item)."""
        self._closing.set()
