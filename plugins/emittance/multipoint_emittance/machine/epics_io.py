"""Logged Channel Access reads, writes and subscriptions through pyepics, with a dry-run switch.

Every ``get`` and ``put`` goes to the event sink (see :mod:`.events`) with a timestamp, whether it worked
or not, and so does every update of a subscription (:meth:`EpicsIO.subscribe`) when the caller takes it. In
dry-run mode a ``put`` is logged with ``"skipped": "dry-run"`` and nothing is sent.

pyepics pitfalls handled here: ``get`` returns ``None`` for a PV that does not answer (raised as
:class:`PVDisconnected`), a put timeout returns -1 instead of raising, and a put reported as done may have
been refused or clipped by the server, which is why callers read the setpoint back.
"""

from __future__ import annotations

import queue
import time
from typing import Any

import numpy as np

from .errors import PVDisconnected
from .events import EventSink, summarise


class EpicsIO:
    """Channel Access access to a set of PVs, every operation logged.

    Args:
        sink: receives one event dict per operation.
        dry_run: log puts without making them.
        connection_timeout: seconds to wait for a PV to connect.
        put_timeout: seconds to wait for a put to complete.
    """

    def __init__(
        self, sink: EventSink, dry_run: bool = False, connection_timeout: float = 5.0, put_timeout: float = 5.0
    ):
        from .extras import require

        self._epics = require("epics")  # deferred: libca reads the EPICS_CA_* environment at its first use
        self.sink = sink
        self.dry_run = dry_run
        self.connection_timeout = connection_timeout
        self.put_timeout = put_timeout
        self._pvs: dict[str, Any] = {}

    def _pv(self, name: str):
        pv = self._pvs.get(name)
        if pv is None:
            # No monitors: every read goes to the server, so a readback is never a stale cached value.
            pv = self._epics.PV(name, auto_monitor=False, connection_timeout=self.connection_timeout)
            self._pvs[name] = pv
        return pv

    def connect(self, names: list[str], timeout: float | None = None) -> list[str]:
        """Create and connect channels for ``names`` (in parallel); return those that did not connect."""
        pvs = [self._pv(n) for n in names]
        deadline = time.monotonic() + (timeout if timeout is not None else self.connection_timeout)
        missing = []
        for name, pv in zip(names, pvs):
            if not pv.wait_for_connection(timeout=max(0.0, deadline - time.monotonic())):
                missing.append(name)
        return missing

    def _log(self, op: str, name: str, value: Any, ok: bool, **extra: Any) -> None:
        event = {"t": time.time(), "op": op, "pv": name, "value": summarise(value), "ok": ok}
        event.update(extra)
        self.sink(event)

    def get(self, name: str, timeout: float | None = None, as_array: bool = False, as_string: bool = False) -> Any:
        """Read ``name`` from the server (never from a cache).

        Returns a Python scalar, a numpy array when ``as_array``, or the value as a string when ``as_string``
        (for an enum record, its state string, not its index).

        Raises:
            PVDisconnected: not connected, or no answer within ``timeout`` (default: the connection timeout).
        """
        pv = self._pv(name)
        t = timeout if timeout is not None else self.connection_timeout
        value = None
        if pv.connected or pv.wait_for_connection(timeout=t):
            value = pv.get(timeout=t, use_monitor=False, as_numpy=as_array, as_string=as_string)
        if value is None:
            self._log("get", name, None, False, error="no answer")
            raise PVDisconnected(name)
        if as_string:
            value = str(value)
        elif as_array:
            value = np.atleast_1d(np.asarray(value))
        elif isinstance(value, np.ndarray) and value.size == 1:
            value = value.item()
        self._log("get", name, value, True)
        return value

    def get_float(self, name: str, timeout: float | None = None) -> float:
        """Read ``name`` as a float; see :meth:`get`."""
        return float(self.get(name, timeout=timeout))

    def put(self, name: str, value: float | int | str, wait: bool = True) -> None:
        """Write ``value`` to ``name`` (waiting for completion if ``wait``), or only log it in dry-run.

        The caller must verify the effect (read the setpoint back): success here only means the server
        answered.

        Raises:
            PVDisconnected: not connected, or the put timed out.
        """
        if self.dry_run:
            self._log("put", name, value, True, skipped="dry-run")
            return
        pv = self._pv(name)
        if not (pv.connected or pv.wait_for_connection(timeout=self.connection_timeout)):
            self._log("put", name, value, False, error="not connected")
            raise PVDisconnected(name, "is not connected; nothing written")
        status = pv.put(value, wait=wait, timeout=self.put_timeout)
        if wait and status != 1:
            # pyepics returns -1 on a put timeout rather than raising.
            self._log("put", name, value, False, error=f"put returned {status}")
            raise PVDisconnected(name, f"put did not complete within {self.put_timeout} s")
        self._log("put", name, value, True)

    def subscribe(self, name: str) -> Subscription:
        """Subscribe to the updates of ``name`` (a Channel Access monitor) and wait for the first one.

        The server sends the PV's current value first, then every change in the order they happen, so a state
        that lasts less than any poll interval is still seen. The first update is taken (and logged) here, as
        ``Subscription.first``, so every update :meth:`Subscription.next` gives is a change made since this
        call. Close the subscription when done (it is a context manager).

        Raises:
            PVDisconnected: not connected, or no first update within the connection timeout.
        """
        sub = Subscription(self, name)
        try:
            if not sub.pv.wait_for_connection(timeout=self.connection_timeout):
                self._log("monitor", name, None, False, error="not connected")
                raise PVDisconnected(name, "is not connected; no subscription")
            first = sub.next(self.connection_timeout)
            if first is None:
                self._log("monitor", name, None, False, error="no first update")
                raise PVDisconnected(name, f"sent no monitor update within {self.connection_timeout} s")
        except BaseException:
            sub.close()
            raise
        sub.first = first
        return sub

    def disconnect(self) -> None:
        """Drop this object's channels (pyepics keeps its own global cache of connections)."""
        for pv in self._pvs.values():
            pv.disconnect()
        self._pvs.clear()


_LOST = object()  # queued by the connection callback when the channel goes away


class Subscription:
    """The updates the server sends for one PV (see :meth:`EpicsIO.subscribe`), queued in arrival order.

    pyepics calls back from its own thread; the updates wait in a queue until :meth:`next` takes them, and each
    one taken is logged then (``"op": "monitor"``, with ``"received"``: the time it arrived).
    """

    def __init__(self, io: EpicsIO, name: str):
        self.io, self.name = io, name
        self.first: Any = None
        self._updates: queue.SimpleQueue = queue.SimpleQueue()
        # A PV object of its own: pyepics shares the channel with the unmonitored one that get() uses.
        self.pv = io._epics.PV(
            name,
            auto_monitor=True,
            callback=self._on_update,
            connection_callback=self._on_connection,
            connection_timeout=io.connection_timeout,
        )

    def _on_update(self, value: Any = None, **_: Any) -> None:
        self._updates.put((time.time(), value))

    def _on_connection(self, conn: bool = True, **_: Any) -> None:
        if not conn:
            self._updates.put((time.time(), _LOST))

    def next(self, timeout: float) -> Any:
        """The next update's value, waiting up to ``timeout`` seconds (0: only one already queued); ``None``
        when none came.

        Raises:
            PVDisconnected: the channel was lost (the updates after a reconnection would not say what was missed).
        """
        try:
            received, value = self._updates.get(timeout=timeout) if timeout > 0 else self._updates.get_nowait()
        except queue.Empty:
            return None
        if value is _LOST:
            self.io._log("monitor", self.name, None, False, error="disconnected", received=received)
            raise PVDisconnected(self.name, "disconnected while subscribed")
        if isinstance(value, np.ndarray) and value.size == 1:
            value = value.item()
        self.io._log("monitor", self.name, value, True, received=received)
        return value

    def close(self) -> None:
        """End the subscription (the channel stays, for the unmonitored reads)."""
        self.pv.disconnect()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
