"""Machine configuration: the bundled files load, and bad files give errors naming field, value, expectation."""

from __future__ import annotations

import pytest
import yaml
from multipoint_emittance.machine.config import CONFIG_DIR, ConfigError, available_machines, load_machine_config


def test_bundled_machines_load_with_the_reference_pv_names():
    assert available_machines() == ["facet2", "lcls"]
    lcls = load_machine_config("lcls")
    assert lcls.control_names == ("SOL1", "CQ1", "SQ1")
    assert [m.setpoint_pv for m in lcls.magnets] == [
        "SOLN:IN20:121:BCTRL",
        "QUAD:IN20:121:BCTRL",
        "QUAD:IN20:122:BCTRL",
        "QUAD:IN20:525:BCTRL",
    ]
    assert lcls.selected_diagnostic.type == "wire" and lcls.beam_state.rate.pv == "IOC:BSY0:MP01:PC_RATE"
    facet = load_machine_config("facet2")
    assert facet.scan_quad.readback_pv == "QUAD:IN10:525:BACT"
    assert facet.selected_diagnostic.type == "otr" and facet.selected_diagnostic.image_pv.startswith("PROF:IN10:571")
    assert facet.controls[0].bounds == (0.37, 0.41)


def _write(tmp_path, mutate):
    data = yaml.safe_load((CONFIG_DIR / "lcls.yaml").read_text())
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    "mutate, expected",
    [
        (
            lambda d: d["controls"][1].update(bounds=[0.02, -0.02]),
            ["controls.1.bounds", "[0.02, -0.02]", "lower < upper"],
        ),
        (
            lambda d: d["controls"][0].update(setpoint_pv="SOLN IN20"),
            ["controls.0.setpoint_pv", "'SOLN IN20'", "EPICS PV name"],
        ),
        (lambda d: d["timing"].update(settle_s=-1), ["timing.settle_s", "-1", "greater than or equal to 0"]),
        (lambda d: d.update(colour="blue"), ["colour", "'blue'", "Extra inputs are not permitted"]),
        (lambda d: d.update(diagnostic="WS99"), ["'WS99'", "expected one of ['OTR2', 'WS02']"]),
        (lambda d: d["diagnostics"]["WS02"].update(type="laser"), ["diagnostics.WS02", "'laser'", "'wire', 'otr'"]),
        (lambda d: d["scan_quad"].pop("length_m"), ["scan_quad.length_m", "missing"]),
        (lambda d: d["simulation"]["initial"].pop("Q5"), ["simulation.initial keys", "expected exactly"]),
        (lambda d: d["simulation"]["drive_limits"].update(CQ1=[-0.01, 0.01]), ["CQ1 bounds", "drive_limits"]),
        (
            lambda d: d["diagnostics"]["WS02"].update(idle_value=2),
            ["diagnostics.WS02.wire.idle_value", "got 2", "a value other than running_value=2"],
        ),
        (
            lambda d: d["diagnostics"]["WS02"].update(running_value=1),
            ["diagnostics.WS02.wire.running_value", "got 1", "a value other than request_value=1"],
        ),
    ],
)
def test_bad_files_name_field_value_and_expectation(tmp_path, mutate, expected):
    with pytest.raises(ConfigError) as err:
        load_machine_config(_write(tmp_path, mutate))
    for text in expected:
        assert text in str(err.value), str(err.value)


def test_unknown_machine_bad_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"machine='lhc': expected one of \['facet2', 'lcls'\]"):
        load_machine_config("lhc")
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_machine_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_machine_config(tmp_path / "absent.yaml")
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_machine_config(listy)


def test_overrides_are_validated_too():
    cfg = load_machine_config("lcls", {"timing": {"settle_s": 0.0}})
    assert cfg.timing.settle_s == 0.0 and cfg.timing.magnet_timeout_s == 10.0
    with pytest.raises(ConfigError, match="timing.poll_s: got 0"):
        load_machine_config("lcls", {"timing": {"poll_s": 0}})
