"""The simulated injector served by an EPICS base IOC (pythonSoftIOC) instead of caproto.

``python -m multipoint_emittance.machine.softioc_ioc --machine lcls --port P`` takes the options of
:mod:`.ioc_cli` and serves the same PVs with the same simulation (:class:`~.ioc.SimulatedInjector`: magnets
that ramp, the wire scan through its support PV, the OTR camera, the beam state, the faults), but as records
of a real EPICS 7 IOC running in this process (PyPI ``softioc`` 4.7.2, GitHub DiamondLightSource/
pythonSoftIOC, with EPICS base from ``epicscorelibs``), so clients meet EPICS's own Channel Access server
(RSRV) and record processing. Install it with the ``softioc`` extra (``pip install -e '.[softioc]'``).

How the PVs become records (:class:`SoftIocInjector` keeps the simulation of :mod:`.ioc` and maps each of
its channels to a record; the simulation reads ``.value`` and awaits ``.write()`` as it does on caproto):

- a PV clients write (magnet setpoints, the wire's support PV, the fault switches) is an output record
  (``ao``, ``longout``, ``stringout``, ``mbbo``); the others are input records (``ai``, ``longin``,
  ``stringin``, ``mbbi``, and ``waveform`` for images);
- a magnet's ``BCTRL.DRVL`` / ``BCTRL.DRVH`` are the ``ao`` record's own drive-limit fields, so the record
  clips an out-of-range put itself, as a real IOC does;
- the beam-state enums are ``mbbi`` records with the simulation's state strings; every state the
  configuration does not accept has MAJOR alarm severity (the simulation's choice: the LCLS records'
  severities are not public), and a wire size that is NaN (no beam) is served with INVALID severity;
- every put a client makes to an output record is appended to the put record (``--put-log``) as the
  record accepts it: after an ``ao`` record's drive-limit clipping (the caproto IOC records the value sent).

What an EPICS base IOC cannot serve here, and so is left out:

- a field that no base record type has: the wire's abort PV of the LCLS configuration is a motor record's
  ``STOP`` field (``WIRE:IN20:561:MOTR.STOP``, from slaclab/lcls-tools); the motor record is not part of
  EPICS base, and pythonSoftIOC makes only base record types, so a configuration that names such a field
  is refused with the PV named unless ``--omit-pv`` leaves it out (the tests serve the LCLS configuration
  with ``--omit-pv WIRE:IN20:561:MOTR.STOP`` and give their clients no ``abort_pv``);
- records that stop being served at run time (the ``DISCONNECT`` fault) and reads that change what they
  return (``CORRUPT_IMAGES``, a caproto read hook): their fault switches exist but refuse anything other
  than their off value, and the command line refuses them.

The IOC serves Channel Access only (no PVAccess) on the interface of ``--bind`` (127.0.0.1), with the
variables of :func:`~.ca_env.server_env`, and prints ``READY <port>`` on stdout once ``iocInit`` is done
(EPICS's own start-up messages go to stderr). SIGTERM or SIGINT stops it.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import math
import os
import sys
import threading
from typing import Any

import numpy as np

from .faults import Faults
from .ioc import HDouble, HEnum, HInteger, HString, SimulatedInjector, _scalar

UNSUPPORTED_FAULTS = ("disconnect", "corrupt_images")
"""Fault switches an EPICS base IOC cannot act on here (see the module docstring)."""


class SoftIocUnsupported(ValueError):
    """The configuration or a fault asks for something a pythonSoftIOC IOC cannot serve; the message says what."""


class _Record:
    """A channel of the simulation bound to a pythonSoftIOC record: ``.value`` and ``await .write(v)``.

    ``spec`` is the caproto channel :class:`~.ioc.SimulatedInjector` built (its class, value, units, precision,
    enum strings, length say which record to make). Writes by the simulation process the record (monitors
    are posted) and are told apart from a client's puts by the thread they come from.
    """

    def __init__(self, owner: SoftIocInjector, name: str, spec: Any, on_write: Any):
        self.owner, self.pvname, self.spec, self.on_write = owner, name, spec, on_write
        self.enum_strings = list(spec.enum_strings) if isinstance(spec, HEnum) else None
        self.record: Any = None
        self.fields: dict[str, float] = {}
        self._writer: int | None = None  # thread id of a write by the simulation now under way
        self._origins: collections.deque[bool] = collections.deque()  # per accepted put: from the simulation?
        self.on_read = None  # caproto's read hook: an EPICS record has none (CORRUPT_IMAGES is refused)

    @property
    def value(self) -> Any:
        if self.record is None:
            return self.spec.value
        v = self.record.get()
        if self.enum_strings is not None:
            return self.enum_strings[int(v)]
        return v

    def _to_record(self, value: Any) -> Any:
        if self.enum_strings is not None:
            return self.enum_strings.index(value if isinstance(value, str) else self.enum_strings[int(value)])
        if isinstance(self.spec, HString):
            return str(value)
        return value

    async def write(self, value: Any) -> None:
        kwargs = {}
        if isinstance(self.spec, HDouble) and not self.owner.is_output(self) and not math.isfinite(float(value)):
            from softioc import alarm

            kwargs = {"severity": alarm.INVALID_ALARM, "alarm": alarm.UDF_ALARM}
        self._writer = threading.get_ident()
        try:
            self.record.set(self._to_record(value), **kwargs)
        finally:
            self._writer = None

    # -- callbacks of an output record -------------------------------------------------------------------

    def validate(self, _record: Any, value: Any) -> bool:
        internal = self._writer == threading.get_ident()
        if not internal:
            shown = self.enum_strings[int(value)] if self.enum_strings is not None else value
            self.owner._record(self.pvname, [shown] if not isinstance(shown, np.ndarray) else shown)
            refusal = self.owner.refusal(self.pvname, shown)
            if refusal is not None:
                print(f"softioc: refused {self.pvname}={shown!r}: {refusal}", file=sys.stderr, flush=True)
                return False
        self._origins.append(internal)
        return True

    async def on_update(self, value: Any) -> None:
        if self._origins.popleft() or self.on_write is None:
            return
        shown = self.enum_strings[int(value)] if self.enum_strings is not None else value
        result = self.on_write(shown)
        if asyncio.iscoroutine(result):
            result = await result
        if result is not None and _scalar([result]) != _scalar([shown]):
            await self.write(result)  # the simulation changed the value (e.g. a request ignored while busy)


class _Field:
    """A field of another record (``REC.DRVL``): read and written through the record once the IOC runs."""

    def __init__(self, record: str, field: str, spec: Any):
        self.record_name, self.field, self.spec = record, field, spec
        self.pvname = f"{record}.{field}"
        self.bound: _Record | None = None
        self.on_read = None

    @property
    def value(self) -> float:
        if self.bound is None or self.bound.record is None or not self.bound.owner.running:
            return float(self.spec.value)
        return float(self.bound.record.get_field(self.field))

    async def write(self, value: Any) -> None:
        self.bound.record.set_field(self.field, str(value))


class SoftIocInjector(SimulatedInjector):
    """:class:`~.ioc.SimulatedInjector` whose PVs are records of an EPICS base IOC (pythonSoftIOC).

    Same arguments. Building it creates the records (in this process's one EPICS database: one injector per
    process); :meth:`serve_forever` starts the IOC.

    Raises:
        SoftIocUnsupported: a PV that is a field no base record has (named), or an unsupported fault set.
    """

    def __init__(self, *args: Any, omit: tuple[str, ...] = (), **kwargs: Any):
        self._specs: dict[str, _Record | _Field] = {}
        self.omit = frozenset(omit)
        self.running = False
        super().__init__(*args, **kwargs)
        unknown = sorted(self.omit - set(self._specs) - set(self._hidden))
        if unknown:
            raise SoftIocUnsupported(f"--omit-pv {unknown}: not PVs of machine {self.config.name!r}")
        for field in UNSUPPORTED_FAULTS:
            if getattr(self.faults, field):
                raise SoftIocUnsupported(
                    f"fault {field.upper()}={getattr(self.faults, field)!r}: an EPICS base IOC "
                    "cannot serve it (see multipoint_emittance.machine.softioc_ioc)"
                )
        self._create_records()

    # -- the PV database as records ----------------------------------------------------------------------

    def _add(self, name: str, channel: Any, on_write: Any = None) -> Any:
        if "." in name:
            record, field = name.rsplit(".", 1)
            proxy: _Record | _Field = _Field(record, field, channel)
        else:
            proxy = _Record(self, name, channel, on_write)
        if name in self.omit:  # left out on request: the simulation keeps it, no client reaches it
            self._hidden[name] = channel
            return channel
        self._specs[name] = proxy
        self.pvdb[name] = proxy
        return proxy

    def is_output(self, proxy: _Record) -> bool:
        return proxy.on_write is not None

    def refusal(self, pvname: str, value: Any) -> str | None:
        """Why a client's put of ``value`` to ``pvname`` is refused (None: accepted)."""
        for field in UNSUPPORTED_FAULTS:
            if pvname == Faults.pv_name(self.sim.fault_prefix, field) and _scalar([value]) != getattr(Faults(), field):
                return f"the {field.upper()} fault needs the caproto IOC (an EPICS base IOC cannot act on it)"
        return None

    def _create_records(self) -> None:
        from softioc import alarm, builder

        fields: dict[str, dict[str, float]] = collections.defaultdict(dict)
        for name, proxy in self._specs.items():
            if not isinstance(proxy, _Field):
                continue
            owner = self._specs.get(proxy.record_name)
            if not (
                isinstance(owner, _Record)
                and isinstance(owner.spec, HDouble)
                and owner.on_write is not None
                and proxy.field in ("DRVL", "DRVH")
            ):
                raise SoftIocUnsupported(
                    f"{name}: no EPICS base record served here has a field {proxy.field!r} (it is a field of a record "
                    "type outside EPICS base, e.g. a motor record's STOP); serve the machine without it (--omit-pv "
                    f"{name}) and leave it out of the clients' configuration"
                )
            proxy.bound = owner
            fields[proxy.record_name][proxy.field] = float(proxy.spec.value)
        accepted = {
            c.pv: set(c.accepted) for c in (self.config.beam_state.rate, self.config.beam_state.permit) if c is not None
        }
        for name, proxy in self._specs.items():
            if isinstance(proxy, _Record):
                proxy.record = self._make_record(builder, alarm, proxy, fields.get(name, {}), accepted.get(name))

    def _make_record(
        self, builder: Any, alarm: Any, p: _Record, fields: dict[str, float], accepted: set[str] | None
    ) -> Any:
        spec, out = p.spec, p.on_write is not None
        kw: dict[str, Any] = {}
        if out:
            kw = {"on_update": p.on_update, "validate": p.validate, "always_update": True}
        if isinstance(spec, HEnum):
            good = accepted if accepted is not None else set(p.enum_strings)
            states = [(s, alarm.NO_ALARM if s in good else alarm.MAJOR_ALARM) for s in p.enum_strings]
            make = builder.mbbOut if out else builder.mbbIn
            return make(p.pvname, *states, initial_value=p.enum_strings.index(spec.value), **kw)
        if isinstance(spec, HString):
            make = builder.stringOut if out else builder.stringIn
            return make(p.pvname, initial_value=str(spec.value), **kw)
        if isinstance(spec, HInteger):
            value = np.asarray(spec.value)
            if value.ndim > 0 and (value.size > 1 or getattr(spec, "max_length", 1) > 1):
                make = builder.WaveformOut if out else builder.WaveformIn
                return make(p.pvname, initial_value=value.astype(np.int32), length=int(spec.max_length), **kw)
            make = builder.longOut if out else builder.longIn
            return make(p.pvname, initial_value=int(_scalar(spec.value)), **kw)
        units = spec.units or None
        prec = spec.precision or None
        if out:
            return builder.aOut(
                p.pvname,
                initial_value=float(spec.value),
                EGU=units,
                PREC=prec,
                DRVL=fields.get("DRVL"),
                DRVH=fields.get("DRVH"),
                **kw,
            )
        return builder.aIn(p.pvname, initial_value=float(spec.value), EGU=units, PREC=prec)

    # -- running -----------------------------------------------------------------------------------------

    def serve_forever(self, on_ready: Any = None, port: int | None = None) -> None:
        """Load the records, start the IOC (Channel Access only), run the simulation's tasks on the dispatcher's
        event loop, call ``on_ready(port)``, and return after SIGTERM or SIGINT."""
        from softioc import asyncio_dispatcher, builder, softioc

        sys.stdout.flush()
        saved = os.dup(1)
        os.dup2(2, 1)  # EPICS prints its start-up to stdout: keep stdout for the READY line
        try:
            builder.LoadDatabase()
            dispatcher = asyncio_dispatcher.AsyncioDispatcher()
            softioc.iocInit(dispatcher, enable_pva=False)
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
        self.running = True

        async def start() -> None:
            await self.startup()

        asyncio.run_coroutine_threadsafe(start(), dispatcher.loop).result(timeout=30)
        if on_ready is not None:
            on_ready(port if port is not None else int(os.environ.get("EPICS_CA_SERVER_PORT", "5064")))
        dispatcher.wait_for_quit()
        if self._put_file is not None:
            self._put_file.close()
            self._put_file = None


def run(args: Any) -> int:
    """Entry point: like :func:`.ioc_cli.run`, serving with :class:`SoftIocInjector`."""
    from . import ca_env
    from .config import ConfigError
    from .ioc_cli import CliError, build, client_hint

    for flag, value in (
        ("--fault-disconnect", args.fault_disconnect),
        ("--fault-corrupt-images", args.fault_corrupt_images),
    ):
        if value:
            print(
                f"error: {flag}={value!r}: an EPICS base IOC cannot serve this fault; use the caproto IOC "
                "(multipoint emittance ioc)",
                file=sys.stderr,
            )
            return 2
    repeater = args.repeater_port or args.port + 1
    # before EPICS is loaded: RSRV reads these at iocInit, the IOC's own CA client at its first use
    ca_env.apply(ca_env.server_env(args.port, repeater, args.bind))
    try:
        import softioc  # noqa: F401  (the extra's presence, before building anything)
    except ImportError:
        print("error: softioc is not installed: pip install -e '.[softioc]'", file=sys.stderr)
        return 2
    try:
        injector = build(args, injector_class=functools.partial(SoftIocInjector, omit=tuple(args.omit_pv)))
    except (ConfigError, CliError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    def ready(port: int) -> None:
        print(f"READY {port}", flush=True)
        print(client_hint(port, repeater, args.bind, args.machine), file=sys.stderr, flush=True)

    injector.serve_forever(ready, args.port)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    from .ioc_cli import configure_parser

    p = configure_parser(
        argparse.ArgumentParser(
            prog="multipoint-emittance-softioc",
            description=__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
    )
    p.add_argument(
        "--omit-pv",
        action="append",
        default=[],
        metavar="PV",
        help="a PV of the configuration not to serve (one an EPICS base IOC cannot: a field of a record "
        "type outside base, e.g. WIRE:IN20:561:MOTR.STOP); repeatable",
    )
    return run(p.parse_args(argv))


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # EPICS's exit handlers and the dispatcher's thread: leave at once
