"""Helpers of the machine tests: a real simulated IOC (a subprocess) on a free loopback port.

Two servers serve the same simulation: ``caproto`` (pure Python, :mod:`multipoint_emittance.machine.ioc_cli`)
and ``softioc`` (an EPICS base IOC through pythonSoftIOC, :mod:`multipoint_emittance.machine.softioc_ioc`;
the ``softioc`` extra). The EPICS base IOC cannot serve a motor record's field (the LCLS wire abort
``WIRE:IN20:561:MOTR.STOP``): it is started without it, and :func:`client_config` leaves it out of the
clients' configuration.

pyepics reads the EPICS_CA_* environment when its CA context is created, so each IOC start sets the
client environment for the new port and resets the pyepics context (``epics.ca.clear_cache``). IOCs are
stopped by their own pid. A module of its own (not the conftest) so that tests import it by a unique
name whichever test directories pytest collects together.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from multipoint_emittance.machine import ca_env
from multipoint_emittance.machine.config import MachineConfig, _merge, load_machine_config

# Tiny waits so that the suite is fast; the logic is the same as with the real machine's seconds.
# The analytic beam is the tests' oracle (a test that wants the simulator passes --backend simulator).
WIRE_SCAN_S = 0.05  # s a simulated wire scan runs
FAST_IOC_ARGS = [
    "--backend",
    "analytic",
    "--ramp-delay",
    "0.01",
    "--ramp-rate",
    "200",
    "--wire-scan-time",
    str(WIRE_SCAN_S),
    "--frame-period",
    "0.02",
]
FAST_OVERRIDES = {
    "timing": {
        "settle_s": 0.0,
        "magnet_timeout_s": 1.0,
        "poll_s": 0.01,
        "connection_timeout_s": 1.0,
        "put_timeout_s": 2.0,
    },
    "beam_state": {"wait_s": 0.1, "poll_s": 0.02},
}

SERVERS = ("caproto", "softioc")
_MODULES = {"caproto": "multipoint_emittance.machine.ioc_cli", "softioc": "multipoint_emittance.machine.softioc_ioc"}


@dataclass
class Ioc:
    """A running simulated IOC: its machine, port, process, put record and server (``caproto`` or ``softioc``)."""

    machine: str
    port: int
    repeater_port: int
    proc: subprocess.Popen
    put_log: Path
    server: str = "caproto"

    def puts(self) -> list[dict]:
        """Every put the IOC has received so far, in order."""
        if not self.put_log.exists():
            return []
        return [json.loads(line) for line in self.put_log.read_text().splitlines() if line.strip()]


def fast_config(machine: str, **extra) -> MachineConfig:
    """The bundled configuration with the test timings (``extra`` merged on top)."""
    over = {k: dict(v) for k, v in FAST_OVERRIDES.items()}
    over["diagnostics"] = {
        name: {"scan_timeout_s": 2.0, "start_timeout_s": 1.0, "after_scan_s": 0.0, "poll_s": 0.01}
        if d.type == "wire"
        else {"frame_timeout_s": 1.0, "poll_s": 0.01}
        for name, d in load_machine_config(machine).diagnostics.items()
    }
    return load_machine_config(machine, _merge(over, extra))


def softioc_omitted(machine: str) -> list[str]:
    """PVs of ``machine`` an EPICS base IOC cannot serve: fields of non-base records (a wire's ``MOTR.STOP``)."""
    cfg = load_machine_config(machine)
    return [d.abort_pv for d in cfg.diagnostics.values() if d.type == "wire" and d.abort_pv and "." in d.abort_pv]


def client_config(ioc: Ioc, **extra) -> MachineConfig:
    """:func:`fast_config` for a client of ``ioc``: without the PVs its server does not serve."""
    cfg = fast_config(ioc.machine, **extra)
    if ioc.server != "softioc":
        return cfg
    omitted = set(softioc_omitted(ioc.machine))
    data = cfg.model_dump()
    for d in data["diagnostics"].values():
        if d.get("abort_pv") in omitted:
            d["abort_pv"] = None
    data["pv_sources"] = {pv: src for pv, src in data["pv_sources"].items() if pv not in omitted}
    return MachineConfig.model_validate(data)


def use_ioc(ioc: Ioc) -> None:
    """Point the test's CA client at ``ioc`` (when several run at once; a fresh pyepics context if it moves)."""
    if os.environ.get("EPICS_CA_SERVER_PORT") != str(ioc.port):
        ca_env.apply(ca_env.client_env(ioc.port, ioc.repeater_port))
        _reset_pyepics()


def _reset_pyepics() -> None:
    import epics

    epics.ca.clear_cache()


def start_ioc(machine: str, tmp: Path, *args: str, server: str = "caproto") -> Ioc:
    """Start the ``server``'s IOC (:data:`SERVERS`) for ``machine`` and wait for its READY line."""
    port, repeater = ca_env.free_port(), ca_env.free_port()
    put_log = tmp / f"puts-{machine}-{port}.jsonl"
    omit = [a for pv in softioc_omitted(machine) for a in ("--omit-pv", pv)] if server == "softioc" else []
    cmd = [
        sys.executable,
        "-m",
        _MODULES[server],
        "--machine",
        machine,
        "--port",
        str(port),
        "--repeater-port",
        str(repeater),
        "--put-log",
        str(put_log),
        "--seed",
        "1",
        *FAST_IOC_ARGS,
        *omit,
        *args,
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    line = proc.stdout.readline()  # blocks until READY or exit
    if not line.startswith("READY"):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"IOC did not start: {line!r} (exit {proc.poll()})")
    ioc = Ioc(machine, port, repeater, proc, put_log, server)
    _active.append(ioc)
    ca_env.apply(ca_env.client_env(port, repeater))
    _reset_pyepics()
    return ioc


def stop_ioc(ioc: Ioc) -> None:
    """Stop the IOC by its pid; point the client back at the IOC started before it (fresh pyepics context)."""
    ioc.proc.terminate()
    try:
        ioc.proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        ioc.proc.kill()
        ioc.proc.wait()
    ioc.proc.stdout.close()
    _active.remove(ioc)
    if _active:
        ca_env.apply(ca_env.client_env(_active[-1].port, _active[-1].repeater_port))
    _reset_pyepics()


_active: list[Ioc] = []  # running IOCs, most recent last; the client talks to the last one


def _with_pv(name: str, action):
    # A PV of our own, disconnected at once: pyepics must not hold subscriptions across its context resets.
    import epics

    pv = epics.PV(name, auto_monitor=False)
    try:
        assert pv.wait_for_connection(timeout=2.0), name
        return action(pv)
    finally:
        pv.disconnect()


def caput(pv: str, value) -> None:
    """A test-side put (e.g. a fault switch), waited for and checked."""
    assert _with_pv(pv, lambda p: p.put(value, wait=True, timeout=2.0)) == 1, pv


def caget(pv: str):
    """A fresh read (no monitor cache)."""
    value = _with_pv(pv, lambda p: p.get(timeout=2.0, use_monitor=False))
    assert value is not None, pv
    return value


def settled(read, expected, polls: int = 400):
    """``read()`` once it returns ``expected``, or its last value after ``polls`` fresh reads.

    A fault switch's put returns when the record has processed; the IOC applies the fault's effects on its own
    event loop afterwards, so a test reads until they are there (a bounded count of reads, not a time).
    """
    value = read()
    for _ in range(polls):
        if value == expected:
            break
        value = read()
    return value


def _state(pv: str) -> str:
    return _with_pv(pv, lambda p: p.get(use_monitor=False, as_string=True))


@contextmanager
def no_beam(cfg: MachineConfig, fault_prefix: str = "SIM:LCLS:FAULT:") -> Iterator[None]:
    """The NO_BEAM fault on inside the block: its effect on the beam-state records (rate, permit) is served before
    the block starts and gone again after it ends (the IOC applies it on its event loop after the switch's put
    returns, so a client could otherwise read the old state)."""
    checks = [c for c in (cfg.beam_state.rate, cfg.beam_state.permit) if c is not None]

    def beam() -> list[bool]:
        return [_state(c.pv) in c.accepted for c in checks]

    caput(fault_prefix + "NO_BEAM", 1)
    try:
        assert settled(beam, [False] * len(checks)) == [False] * len(checks), "a beam state survived NO_BEAM=1"
        yield
    finally:
        caput(fault_prefix + "NO_BEAM", 0)
        assert settled(beam, [True] * len(checks)) == [True] * len(checks), "no beam after NO_BEAM=0"
