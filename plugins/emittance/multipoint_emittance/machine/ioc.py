"""A simulated injector IOC (caproto): the machine's PVs, backed by a beam-size backend.

Served for one :class:`~.config.MachineConfig`:

- each magnet: setpoint (``BCTRL``, with ``.DRVL``/``.DRVH`` fields) clipped to the drive limits like a real
  IOC, and a readback (``BACT``) that starts ramping after ``ramp_delay_s`` at ``ramp_rate`` per second;
- beam-state PVs (rate, permit) as enum records with the simulation's state strings (``enum_states``);
- every diagnostic of the configuration: wire scanners as PyEmittance drives them (a support PV, an ao
  record: a put of ``request_value`` starts a scan, ``min(WIRE_PICKUP_S, wire_scan_s)`` later it reads
  ``running_value``, and ``wire_scan_s`` after that ``idle_value``, the sizes in; the rms sizes as ao records
  in the configured unit; the abort as a motor record's ``STOP`` field) and OTR screens (image waveform at
  ``frame_period_s``, size, counter, resolution, background image);
- fault switches (see :mod:`.faults`).

Beam sizes come from the backend at the magnets' readbacks. Every put received over Channel Access is
appended, before any check, to the put record (JSON lines ``{"t", "pv", "value"}``).
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections import UserList
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from caproto import ChannelDouble, ChannelEnum, ChannelInteger, ChannelString

from ..source import BeamSizeSource
from .backend import true_sizes
from .config import SIZE_UNITS, MachineConfig, MagnetConfig, OtrConfig, WireConfig
from .faults import Faults

RAMP_STEP_S = 0.02  # readback update period while ramping
WIRE_PICKUP_S = 0.05  # from a wire-scan request to the running state (shortened to wire_scan_s if that is less)

OnWrite = Callable[[Any], Any]


class _Hooks:
    """Mixin for caproto channels: record CA puts, let ``on_write`` transform the value, ``on_read`` act on a read."""

    pvname: str = ""
    recorder: Callable[[str, Any], None] | None = None
    on_write: OnWrite | None = None
    on_read: Callable[[Any], Any] | None = None

    async def write_from_dbr(self, data, data_type, metadata, *, flags=0):
        # Only puts from clients arrive here (the IOC's own updates call write()), before any check.
        if self.recorder is not None:
            self.recorder(self.pvname, data)
        return await super().write_from_dbr(data, data_type, metadata, flags=flags)

    async def auth_read(self, hostname, username, data_type, **kwargs):
        # Client reads only (the IOC's own bookkeeping does not come through here).
        if self.on_read is not None:
            await self.on_read(self)
        return await super().auth_read(hostname, username, data_type, **kwargs)

    async def verify_value(self, data):
        data = await super().verify_value(data)
        if self.on_write is not None:
            result = self.on_write(data)
            if asyncio.iscoroutine(result):
                result = await result
            return data if result is None else result
        return data


class HDouble(_Hooks, ChannelDouble):
    pass


class HInteger(_Hooks, ChannelInteger):
    pass


class HString(_Hooks, ChannelString):
    pass


class HEnum(_Hooks, ChannelEnum):
    pass


def _scalar(data: Any) -> Any:
    """The single value of a CA payload (a 1-element array, list or string array), decoded if bytes."""
    if isinstance(data, (list, tuple, np.ndarray, UserList)):
        data = data[0] if len(data) else None
    if isinstance(data, bytes):
        return data.decode(errors="replace")
    return data.item() if isinstance(data, np.generic) else data


def _jsonable(data: Any) -> Any:
    if isinstance(data, (list, tuple, np.ndarray, UserList)) and len(data) != 1:
        return [_scalar([x]) for x in data]
    return _scalar(data)


class SimulatedInjector:
    """The IOC's state and PV database for one machine.

    Args:
        config: machine configuration (its ``simulation`` section is required).
        backends: beam-size backend per diagnostic name (noise-free sizes in metres).
        faults: initial fault switches.
        put_log: file receiving one JSON line per put received.
        seed: of the noise generator (images, wire errors, readbacks).
    """

    def __init__(
        self,
        config: MachineConfig,
        backends: dict[str, BeamSizeSource],
        faults: Faults | None = None,
        put_log: str | Path | None = None,
        seed: int = 0,
    ):
        if config.simulation is None:
            raise ValueError(f"machine {config.name!r} has no 'simulation' section: cannot serve it")
        self.config = config
        self.sim = config.simulation
        self.backends = backends
        self.faults = faults or Faults()
        self.rng = np.random.default_rng(seed)
        self._put_file = open(put_log, "a", encoding="utf-8") if put_log else None
        self.pvdb: dict[str, Any] = {}
        self._hidden: dict[str, Any] = {}
        self._ramps: dict[str, asyncio.Task] = {}
        self._wire_tasks: dict[str, asyncio.Task] = {}
        self.context: Any = None
        self._sizes_key: tuple | None = None
        self._sizes = (math.nan, math.nan)
        self._build()

    # -- PV database -------------------------------------------------------------------------------------

    def _add(self, name: str, channel: Any, on_write: OnWrite | None = None) -> Any:
        channel.pvname = name
        channel.recorder = self._record
        channel.on_write = on_write
        self.pvdb[name] = channel
        return channel

    def _build(self) -> None:
        sim = self.sim
        self.setpoint: dict[str, float] = {}
        for m in self.config.magnets:
            self._add_magnet(m)
        for check in (self.config.beam_state.rate, self.config.beam_state.permit):
            if check is not None:
                states = sim.enum_states[check.pv]
                self._add(check.pv, HEnum(value=check.accepted[0], enum_strings=states))
        for name, diag in self.config.diagnostics.items():
            if isinstance(diag, WireConfig):
                self._add_wire(name, diag)
            else:
                self._add_otr(name, diag)
        for field in Faults.names():
            value = getattr(self.faults, field)
            pv = Faults.pv_name(sim.fault_prefix, field)
            cls = {str: HString, int: HInteger, float: HDouble}[type(value)]
            self._add(pv, cls(value=value), on_write=self._fault_setter(field))

    def _add_magnet(self, m: MagnetConfig) -> None:
        start = self.sim.initial[m.name]
        lo, hi = self.sim.drive_limits[m.name]
        self.setpoint[m.name] = start
        drvl = self._add(m.drive_limit_pvs[0], HDouble(value=lo, units=m.units))
        drvh = self._add(m.drive_limit_pvs[1], HDouble(value=hi, units=m.units))
        self._add(m.readback_pv, HDouble(value=start, units=m.units, precision=5))

        def on_setpoint(data: Any, m=m, drvl=drvl, drvh=drvh) -> float:
            # Like a real ao record: clip to the drive limits, then the power supply follows.
            value = float(_scalar(data))
            if drvl.value != drvh.value:
                value = min(max(value, drvl.value), drvh.value)
            self.setpoint[m.name] = value
            self._start_ramp(m)
            return value

        self._add(m.setpoint_pv, HDouble(value=start, units=m.units, precision=5), on_write=on_setpoint)

    def _add_wire(self, name: str, w: WireConfig) -> None:
        for pv in (w.x_rms_pv, w.y_rms_pv):
            self._add(pv, HDouble(value=0.0, units=w.size_unit, precision=2))
        self._add(w.scan_pv, HDouble(value=w.idle_value), on_write=lambda v, n=name, w=w: self._wire_request(n, w, v))
        if w.abort_pv:
            self._add(w.abort_pv, HInteger(value=0), on_write=lambda v, n=name, w=w: self._wire_abort(n, w, v))

    def _add_otr(self, name: str, o: OtrConfig) -> None:
        sim = self.sim
        h, w = sim.image_height, sim.image_width
        yy, xx = np.mgrid[0:h, 0:w]
        # A fixed pedestal with a gentle gradient: what the background subtraction must remove.
        background = sim.image_background * (1.0 + 0.2 * xx / w - 0.1 * yy / h)
        self._backgrounds = getattr(self, "_backgrounds", {})
        self._backgrounds[name] = background
        flat = self._flatten(background, o.order)
        image = self._add(o.image_pv, HInteger(value=np.rint(flat).astype(np.int32), max_length=h * w))
        image.on_read = lambda ch, o=o: self._maybe_corrupt(ch, o)
        if o.background_pv:
            self._add(o.background_pv, HInteger(value=np.rint(flat).astype(np.int32), max_length=h * w))
        self._add(o.width_pv, HInteger(value=w))
        self._add(o.height_pv, HInteger(value=h))
        self._add(o.counter_pv, HInteger(value=0))
        self._add(o.resolution_pv, HDouble(value=sim.resolution_um, units="um"))

    @staticmethod
    def _flatten(image: np.ndarray, order: str) -> np.ndarray:
        return image.ravel() if order == "C" else image.T.ravel()

    def _fault_setter(self, field: str) -> OnWrite:
        def setter(data: Any) -> None:
            value = _scalar(data)
            old = self.faults.disconnect
            setattr(self.faults, field, type(getattr(self.faults, field))(value))
            if field == "disconnect":
                return self._set_disconnect(old, self.faults.disconnect)
            if field == "no_beam":
                self._apply_beam_state()
            return None

        return setter

    def _ch(self, name: str) -> Any:
        """A channel by PV name, served or disconnected: the simulated hardware goes on either way."""
        return self.pvdb[name] if name in self.pvdb else self._hidden[name]

    # -- put record ----------------------------------------------------------------------------------------

    def _record(self, pvname: str, data: Any) -> None:
        if self._put_file is not None:
            self._put_file.write(json.dumps({"t": time.time(), "pv": pvname, "value": _jsonable(data)}) + "\n")
            self._put_file.flush()

    # -- magnets ---------------------------------------------------------------------------------------------

    def _is_stuck(self, m: MagnetConfig) -> bool:
        return self.faults.stuck in (m.name, m.setpoint_pv)

    def _start_ramp(self, m: MagnetConfig) -> None:
        task = self._ramps.pop(m.name, None)
        if task is not None:
            task.cancel()
        self._ramps[m.name] = asyncio.get_running_loop().create_task(self._ramp(m))

    async def _ramp(self, m: MagnetConfig) -> None:
        sim = self.sim
        await asyncio.sleep(sim.ramp_delay_s)
        if self._is_stuck(m):
            return
        readback = self._ch(m.readback_pv)
        value = float(readback.value)
        target = self.setpoint[m.name]
        step = sim.ramp_rate * RAMP_STEP_S
        while abs(target - value) > step:
            value += math.copysign(step, target - value)
            await readback.write(value)
            await asyncio.sleep(RAMP_STEP_S)
        noise = self.rng.normal(0.0, sim.readback_noise) if sim.readback_noise > 0 else 0.0
        await readback.write(target + noise)

    def readbacks(self) -> tuple[list[float], float]:
        """Control readbacks (in ``config.controls`` order) and the scan-quad readback, machine units."""
        return (
            [float(self._ch(m.readback_pv).value) for m in self.config.controls],
            float(self._ch(self.config.scan_quad.readback_pv).value),
        )

    def beam_on(self) -> bool:
        return not self.faults.no_beam

    def sizes(self, diagnostic: str) -> tuple[float, float]:
        """Noise-free rms sizes (m) at ``diagnostic`` for the current readbacks."""
        controls, q = self.readbacks()
        key = (diagnostic, *controls, q)
        # Every camera frame asks; the answer changes only when a readback does.
        if self._sizes_key != key:
            self._sizes_key, self._sizes = key, true_sizes(self.backends[diagnostic], controls, q)
        return self._sizes

    async def _apply_beam_state_async(self) -> None:
        on = self.beam_on()
        for check in (self.config.beam_state.rate, self.config.beam_state.permit):
            if check is not None:
                await self._ch(check.pv).write(check.accepted[0] if on else self.config.no_beam_state(check))

    def _apply_beam_state(self) -> None:
        asyncio.get_running_loop().create_task(self._apply_beam_state_async())

    # -- wire scanner ----------------------------------------------------------------------------------------

    def _wire_request(self, name: str, w: WireConfig, data: Any) -> float:
        value = float(_scalar(data))
        running = self._wire_tasks.get(name)
        if running is not None and not running.done():
            return w.running_value  # a scan in progress ignores new requests
        if value == w.request_value and not self.faults.wire_no_start:
            self._wire_tasks[name] = asyncio.get_running_loop().create_task(self._wire_scan(name, w))
        return value

    def _wire_abort(self, name: str, w: WireConfig, data: Any) -> None:
        task = self._wire_tasks.get(name)
        if _scalar(data) and task is not None and not task.done():
            task.cancel()
            asyncio.get_running_loop().create_task(self._ch(w.scan_pv).write(w.idle_value))

    async def _wire_scan(self, name: str, w: WireConfig) -> None:
        scan = self._ch(w.scan_pv)
        await asyncio.sleep(min(WIRE_PICKUP_S, self.sim.wire_scan_s))  # the support script picks the request up
        await scan.write(w.running_value)
        await asyncio.sleep(self.sim.wire_scan_s + self.faults.wire_delay)
        scale = SIZE_UNITS[w.size_unit]
        measured = np.full(2, np.nan)
        if self.beam_on():
            sigma = np.array(self.sizes(name))
            measured = sigma * (1 + self.sim.wire_noise * self.rng.standard_normal(2))
        for pv, v in ((w.x_rms_pv, measured[0]), (w.y_rms_pv, measured[1])):
            await self._ch(pv).write(float(v / scale))
        self._wire_tasks.pop(name, None)  # done: the support PV accepts its idle value (and new requests)
        await scan.write(w.idle_value)

    # -- OTR screens -----------------------------------------------------------------------------------------

    async def _maybe_corrupt(self, channel: Any, o: OtrConfig) -> None:
        """Fault: the next ``corrupt_images`` client reads of an image get garbage (deterministic per read)."""
        if not self.faults.corrupt_images:
            return
        if self.faults.corrupt_images > 0:
            self.faults.corrupt_images -= 1
        # A readout glitch: uniform garbage over the full range of a 12-bit camera.
        garbage = self.rng.uniform(0, 4095, size=self.sim.image_height * self.sim.image_width)
        await channel.write(np.rint(garbage).astype(np.int32))

    def frame(self, diagnostic: str) -> np.ndarray:
        """One camera frame ``(height, width)`` in counts for ``diagnostic`` at the current readbacks."""
        sim = self.sim
        h, w = sim.image_height, sim.image_width
        image = self._backgrounds[diagnostic] + self.rng.normal(0.0, sim.image_noise, size=(h, w))
        if self.beam_on():
            sx, sy = (s / (sim.resolution_um * 1e-6) for s in self.sizes(diagnostic))
            if math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0:
                x = np.arange(w) - (0.5 * w + 1.3)
                y = np.arange(h) - (0.5 * h - 2.1)
                image = image + sim.image_amplitude * np.outer(
                    np.exp(-0.5 * (y / sy) ** 2), np.exp(-0.5 * (x / sx) ** 2)
                )
        return np.clip(image, 0, 4095)

    async def _camera_loop(self, name: str, o: OtrConfig) -> None:
        while True:
            await asyncio.sleep(self.sim.frame_period_s)
            flat = self._flatten(self.frame(name), o.order)
            await self._ch(o.image_pv).write(np.rint(flat).astype(np.int32))
            counter = self._ch(o.counter_pv)
            await counter.write(counter.value + 1)

    # -- disconnecting a PV --------------------------------------------------------------------------------

    async def _set_disconnect(self, old: str, new: str) -> None:
        if old and old in self._hidden:
            self.pvdb[old] = self._hidden.pop(old)
        if new and new in self.pvdb:
            self._hidden[new] = self.pvdb.pop(new)
            # Tell connected clients the channel is gone; searches now go unanswered.
            for circuit in list(getattr(self.context, "circuits", ())):
                for chan in list(circuit.circuit.channels.values()):
                    if chan.name == new:
                        await circuit.send(chan.disconnect())

    # -- running ---------------------------------------------------------------------------------------------

    async def startup(self) -> None:
        """Start the background tasks (cameras, initial fault state)."""
        for name, diag in self.config.diagnostics.items():
            if isinstance(diag, OtrConfig):
                asyncio.get_running_loop().create_task(self._camera_loop(name, diag))
        await self._apply_beam_state_async()
        if self.faults.disconnect:
            await self._set_disconnect("", self.faults.disconnect)

    async def serve(self, interfaces: list[str], on_ready: Callable[[int], None] | None = None) -> None:
        """Serve the PVs on ``interfaces`` until cancelled; ``on_ready(port)`` once listening."""
        from caproto.asyncio.server import Context

        self.context = Context(self.pvdb, interfaces)

        async def hook(async_lib) -> None:
            await self.startup()
            if on_ready is not None:
                on_ready(self.context.port)

        try:
            await self.context.run(startup_hook=hook)
        finally:
            if self._put_file is not None:
                self._put_file.close()
