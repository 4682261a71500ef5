"""The event log: every read and write the adapter makes, with a timestamp, for the run record.

An event is a dict ``{"t": unix time (s), "op": "put" | "get" | "monitor", "pv": str, "value": ..., "ok": bool}``,
with optional ``"error"`` (why it failed) and ``"skipped"`` (``"dry-run"`` for a put that was not made). A
``"monitor"`` event is an update the server sent on a subscription (the wire scan's support PV), logged when the
adapter takes it, with ``"received"``: the unix time it arrived. Array values are summarised (length, min, max,
mean) rather than stored whole.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

EventSink = Callable[[dict[str, Any]], None]


def summarise(value: Any) -> Any:
    """A JSON-friendly form of a PV value: scalars as is, arrays as a small summary, non-finite as strings."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    arr = np.asarray(value)
    if arr.ndim == 0:
        return summarise(arr.item())
    if arr.size == 0:
        return {"len": 0}
    if not np.issubdtype(arr.dtype, np.number):
        return {"len": int(arr.size)}
    if arr.size <= 4:
        return [summarise(v) for v in arr.tolist()]
    return {"len": int(arr.size), "min": float(arr.min()), "max": float(arr.max()), "mean": float(arr.mean())}


class JsonlEventLog:
    """Appends each event as one JSON line to ``path`` (thread-safe, flushed per line)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._file = self.path.open("a", encoding="utf-8")

    def __call__(self, event: dict[str, Any]) -> None:
        line = json.dumps(event, default=str)
        with self._lock:
            self._file.write(line + "\n")
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            self._file.close()


class MemoryEventLog:
    """Keeps events in a list (``events``); handy for a run record that stores them itself."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def __call__(self, event: dict[str, Any]) -> None:
        self.events.append(event)


def make_sink(log: EventSink | str | Path | None) -> EventSink:
    """An event sink from a callable, a JSON-lines file path, or ``None`` (events are dropped)."""
    if log is None:
        return lambda event: None
    if isinstance(log, (str, Path)):
        return JsonlEventLog(log)
    if not callable(log):
        raise TypeError(f"event log={log!r}: expected a callable taking a dict, a file path, or None")
    return log
