"""Helpers of the machine tests: a real simulated IOC (caproto subprocess) on a free loopback port.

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
from dataclasses import dataclass
from pathlib import Path

from multipoint_emittance.machine import ca_env
from multipoint_emittance.machine.config import MachineConfig, _merge, load_machine_config

# Tiny waits so that the suite is fast; the logic is the same as with the real machine's seconds.
# The analytic beam is the tests' oracle (a test that wants the simulator passes --backend simulator).
WIRE_SCAN_S = 0.05  # s a simulated wire scan runs
FAST_IOC_ARGS = ["--backend", "analytic", "--ramp-delay", "0.01", "--ramp-rate", "200",
                 "--wire-scan-time", str(WIRE_SCAN_S), "--frame-period", "0.02"]
FAST_OVERRIDES = {
    "timing": {"settle_s": 0.0, "magnet_timeout_s": 1.0, "poll_s": 0.01, "connection_timeout_s": 1.0,
               "put_timeout_s": 2.0},
    "beam_state": {"wait_s": 0.1, "poll_s": 0.02},
}

@dataclass
class Ioc:
    """A running simulated IOC: its machine, port, process and put record."""

    machine: str
    port: int
    repeater_port: int
    proc: subprocess.Popen
    put_log: Path

    def puts(self) -> list[dict]:
        """Every put the IOC has received so far, in order."""
        if not self.put_log.exists():
            return []
        return [json.loads(line) for line in self.put_log.read_text().splitlines() if line.strip()]


def fast_config(machine: str, **extra) -> MachineConfig:
    """The bundled configuration with the test timings (``extra`` merged on top)."""
    over = {k: dict(v) for k, v in FAST_OVERRIDES.items()}
    over["diagnostics"] = {
        name: {"scan_timeout_s": 2.0, "start_timeout_s": 1.0, "after_scan_s": 0.0, "poll_s": 0.01} if d.type == "wire"
        else {"frame_timeout_s": 1.0, "poll_s": 0.01}
        for name, d in load_machine_config(machine).diagnostics.items()
    }
    return load_machine_config(machine, _merge(over, extra))


def _reset_pyepics() -> None:
    import epics

    epics.ca.clear_cache()


def start_ioc(machine: str, tmp: Path, *args: str) -> Ioc:
    """Start ``multipoint_emittance.machine.ioc_cli`` for ``machine`` and wait for its READY line."""
    port, repeater = ca_env.free_port(), ca_env.free_port()
    put_log = tmp / f"puts-{machine}-{port}.jsonl"
    cmd = [sys.executable, "-m", "multipoint_emittance.machine.ioc_cli", "--machine", machine, "--port", str(port),
           "--repeater-port", str(repeater), "--put-log", str(put_log), "--seed", "1", *FAST_IOC_ARGS, *args]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    line = proc.stdout.readline()  # blocks until READY or exit
    if not line.startswith("READY"):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"IOC did not start: {line!r} (exit {proc.poll()})")
    ioc = Ioc(machine, port, repeater, proc, put_log)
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
