"""Threads joined by latest-value slots, and the latency bookkeeping that goes with them.

A collision avoider wants the newest depth map, never a backlog: a `LatestSlot` holds one
value and a newer `put` replaces an unread older one (the drop is counted). Each stage runs
in its own `StageThread`, takes the newest input, applies its one verb, stamps and puts its
output. numpy, OpenCV and onnxruntime release the GIL in their heavy calls, so the stages
overlap on a multi-core companion computer.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

log = logging.getLogger(__name__)

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """One-value mailbox: `put` overwrites, `get` waits for a value newer than the last read."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._cond = threading.Condition()
        self._value: T | None = None
        self._version = 0
        self._read_version = 0
        self.dropped = 0
        self.closed = False

    def put(self, value: T) -> None:
        with self._cond:
            if self._version != self._read_version:
                self.dropped += 1
            self._value = value
            self._version += 1
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None) -> T | None:
        """The newest unread value, or None on timeout or close."""
        with self._cond:
            ok = self._cond.wait_for(lambda: self._version != self._read_version or self.closed,
                                     timeout=timeout_s)
            if not ok or self._version == self._read_version:
                return None
            self._read_version = self._version
            return self._value

    def peek(self) -> T | None:
        """The newest value, read or not, without waiting."""
        with self._cond:
            return self._value

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


@dataclass
class LatencyStats:
    """Per-stage durations and capture-to-send latencies, in milliseconds."""

    samples_ms: dict[str, list[float]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, name: str, ms: float) -> None:
        with self._lock:
            self.samples_ms.setdefault(name, []).append(float(ms))

    @contextmanager
    def timed(self, name: str) -> Iterator[None]:
        """Record the duration of the enclosed work (not the waiting around it)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, (time.perf_counter() - t0) * 1e3)

    def summary(self) -> dict[str, dict[str, float]]:
        with self._lock:
            out = {}
            for name, xs in self.samples_ms.items():
                a = np.asarray(xs)
                out[name] = {"p50": round(float(np.percentile(a, 50)), 3),
                             "p99": round(float(np.percentile(a, 99)), 3),
                             "n": int(a.size)}
            return out


class StageThread(threading.Thread):
    """Runs `step()` until stopped; a step that raises is logged and the loop goes on, so one
    bad input never takes the companion down. Steps time their own work (`LatencyStats.timed`)
    so that waiting for input or for the next tick is not counted as work."""

    def __init__(self, name: str, step: Callable[[], Any], stop: threading.Event) -> None:
        super().__init__(name=name, daemon=True)
        self._step = step
        self._stop_event = stop
        self.errors = 0

    def run(self) -> None:
        while not self._stop_event.is_set():
            try:
                self._step()
            except Exception:  # noqa: BLE001 - a stage must survive any single bad input
                self.errors += 1
                log.exception("stage %s failed on one input; continuing", self.name)


class NewsOrTick:
    """Wakes as soon as `slot` holds a value newer than the last read, and otherwise on a fixed
    tick every 1 / rate_hz (so a stage still runs when its input stalls). Waking on news takes
    the tick's wait out of the latency: a stage that only ticked added half a period on average."""

    def __init__(self, slot: LatestSlot, rate_hz: float, stop: threading.Event) -> None:
        self.period_s = 1.0 / rate_hz
        self._slot = slot
        self._next = time.monotonic() + self.period_s
        self._stop = stop

    def wait(self) -> bool:
        """True to run the stage now; False once stopped."""
        delay = self._next - time.monotonic()
        if delay > 0 and self._slot.get(timeout_s=delay) is not None:
            return not self._stop.is_set()  # news: run now, keep the tick schedule
        now = time.monotonic()
        self._next = self._next + self.period_s if now - self._next < self.period_s else now + self.period_s
        return not self._stop.is_set()


class RateLimiter:
    """Sleeps so that successive `wait()` calls are `period_s` apart (no drift build-up)."""

    def __init__(self, rate_hz: float, stop: threading.Event) -> None:
        self.period_s = 1.0 / rate_hz
        self._next = time.monotonic()
        self._stop = stop

    def wait(self) -> bool:
        self._next += self.period_s
        delay = self._next - time.monotonic()
        if delay < -self.period_s:  # fell far behind: resynchronise instead of bursting
            self._next = time.monotonic()
            delay = 0.0
        if delay > 0:
            self._stop.wait(delay)
        return not self._stop.is_set()
