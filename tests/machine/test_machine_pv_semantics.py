"""PV semantics from public sources: enum beam-state records read by their strings, the wire scan through
PyEmittance's support PV, the record types the simulated IOC serves, and the refusal of unverified PVs.

Oracles: the public procedures (SLAC-ML/Badger-Plugins ``environments/lcls/__init__.py`` compares
``PC_RATE`` / ``BEAMPMSV`` as strings; slaclab/PyEmittance ``pyemittance/wire_io.py`` writes 1 to
``SIOC:SYS0:ML01:AO020``, sees 2 while the scan runs and 0 when done; the adapter sees them on a subscription),
the Channel Access field types a client sees, and the IOC's record of every put.
"""

from __future__ import annotations

import logging

import pytest
import torch
from ioc_helpers import _with_pv, client_config, fast_config, no_beam
from multipoint_emittance.machine.adapter import MachineAdapter
from multipoint_emittance.machine.config import ConfigError, load_machine_config
from multipoint_emittance.machine.errors import MachineUnsafe
from multipoint_emittance.machine.events import MemoryEventLog

ROW = torch.tensor([[0.47, 0.004, -0.003]], dtype=torch.float64), torch.tensor([-3.0], dtype=torch.float64)


def _info(pv: str) -> tuple[str, int]:
    """(Channel Access field type, element count) as a client sees them."""
    return _with_pv(pv, lambda p: (p.type, p.count))


def test_served_records_have_the_real_types(lcls_server):
    cfg = client_config(lcls_server)
    b, wire, otr = cfg.beam_state, cfg.diagnostics["WS02"], cfg.diagnostics["OTR2"]
    assert "enum" in _info(b.rate.pv)[0] and "enum" in _info(b.permit.pv)[0]
    enum_strings = _with_pv(b.rate.pv, lambda p: (p.get_ctrlvars() or {}).get("enum_strs"))
    assert "120 Hz" in enum_strings and "0 Hz" in enum_strings
    assert "double" in _info(wire.scan_pv)[0]  # an ao record (matlab support PVs are SIOC:SYS0:ML01:AOnnn)
    assert "double" in _info(wire.x_rms_pv)[0] and "double" in _info(wire.y_rms_pv)[0]
    kind, count = _info(otr.image_pv)
    assert (
        "long" in kind or "int" in kind
    ) and count == cfg.simulation.image_width * cfg.simulation.image_height  # waveform


def test_enum_states_are_read_as_strings_not_indices(lcls_server):
    """With no beam PC_RATE is '0 Hz', the enum's index 1: a numeric read (1 >= 1 Hz) took that for beam."""
    cfg = client_config(lcls_server)
    with no_beam(cfg):
        index = _with_pv(cfg.beam_state.rate.pv, lambda p: p.get(use_monitor=False))
        state = _with_pv(cfg.beam_state.rate.pv, lambda p: p.get(use_monitor=False, as_string=True))
        assert (index, state) == (1, "0 Hz")
        with MachineAdapter(cfg) as machine:
            out = machine.beam_sizes(*ROW)
    assert out.reasons[0].startswith("no beam: IOC:BSY0:MP01:PC_RATE='0 Hz' (rate)")


def test_wire_scan_follows_the_pyemittance_procedure(lcls_server):
    cfg = client_config(lcls_server)
    wire = cfg.diagnostics["WS02"]
    events = MemoryEventLog()
    n_puts = len(lcls_server.puts())
    with MachineAdapter(cfg, event_log=events) as machine:
        out = machine.beam_sizes(*ROW)
    assert out.reasons == [None] and torch.isfinite(out.sigma).all()
    scan = [e for e in events.events if e["pv"] == wire.scan_pv]
    # subscribed first (the current value, idle), then the request, then what the support PV showed after it
    assert [(e["op"], e["value"]) for e in scan[:2]] == [("monitor", wire.idle_value), ("put", wire.request_value)]
    assert all(e["op"] in ("monitor", "get") for e in scan[2:])
    seen = [e["value"] for e in scan[2:]]
    running = seen.index(wire.running_value)  # the scan was seen running, then idle again
    assert wire.idle_value in seen[running:]
    last_idle = max(i for i, e in enumerate(events.events) if e["pv"] == wire.scan_pv)
    size_reads = [i for i, e in enumerate(events.events) if e["pv"] in (wire.x_rms_pv, wire.y_rms_pv)]
    assert len(size_reads) == 2 and min(size_reads) > last_idle  # sizes read only after the scan is done
    puts = [p["pv"] for p in lcls_server.puts()[n_puts:]]
    assert puts.count(wire.scan_pv) == 1 and wire.abort_pv not in puts


def test_a_live_run_refuses_unverified_pvs_unless_overridden(lcls_ioc, caplog):
    cfg = fast_config("lcls").with_diagnostic("OTR2")
    unverified = cfg.unverified_pvs()
    assert unverified == [
        "OTRS:IN20:571:Image:ArraySize0_RBV",
        "OTRS:IN20:571:Image:ArraySize1_RBV",
        "OTRS:IN20:571:Image:ArrayCounter_RBV",
        "OTRS:IN20:571:BACKGROUND",
    ]
    n_puts = len(lcls_ioc.puts())
    with pytest.raises(MachineUnsafe, match="live run refused: .*" + ", ".join(unverified) + ".*allow_unverified_pvs"):
        MachineAdapter(cfg).open()
    assert lcls_ioc.puts()[n_puts:] == []
    with caplog.at_level(logging.WARNING), MachineAdapter(cfg, dry_run=True) as machine:
        out = machine.beam_sizes(*ROW)
    assert out.reasons[0].startswith("dry-run") and all(pv in caplog.text for pv in unverified)
    with MachineAdapter(cfg, allow_unverified_pvs=True) as machine:
        assert machine.beam_sizes(*ROW).reasons == [None]


def test_machine_problem_refuses_before_connecting_and_takes_the_override():
    from multipoint_emittance.machine.problems import make_lcls_machine

    with pytest.raises(MachineUnsafe, match="OTRS:IN20:571:Image:ArrayCounter_RBV"):
        make_lcls_machine(diagnostic="OTR2", dry_run=False)  # no IOC needed: refused before any connection
    with pytest.raises(ValueError, match="option 'allow_unverified_pvs' = 'yes': .*boolean"):
        make_lcls_machine(diagnostic="OTR2", dry_run=False, allow_unverified_pvs="yes")


def test_every_pv_carries_its_source_or_verified_false(tmp_path):
    import yaml
    from multipoint_emittance.machine.config import CONFIG_DIR

    for machine in ("lcls", "facet2"):
        cfg = load_machine_config(machine)
        assert set(cfg.pv_sources) == set(cfg.all_pvs())
        assert all(s.source or not s.verified for s in cfg.pv_sources.values())
    assert load_machine_config("facet2").scan_quad.bounds == (-8.5, -2.0)  # PyEmittance's FACET_nominal limits
    data = yaml.safe_load((CONFIG_DIR / "lcls.yaml").read_text())
    del data["pv_sources"]["WIRE:IN20:561:XRMS"]
    data["pv_sources"]["SIOC:SYS0:ML01:AO020"] = {"note": "no source"}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="a verified PV needs its public source"):
        load_machine_config(path)
    data["pv_sources"]["SIOC:SYS0:ML01:AO020"] = {"verified": False}
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"pv_sources: no entry for \['WIRE:IN20:561:XRMS'\]"):
        load_machine_config(path)
