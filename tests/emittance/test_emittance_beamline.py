"""Beamline configurations: bundled constants, validation messages, user-added files."""

import pytest
import yaml
from multipoint_emittance.beamline import BeamlineConfigError, available_beamlines, load_beamline

# (drift m, energy MeV, design beta, alpha) from the reference table
EXPECTED = {
    "lcls-otr2": (2.26, 135, 1.113, -0.07),
    "lcls-ws02": (2.11, 135, 1.113, 0.068),
    "lcls-otr3": (4.17, 135, 4.68, -1.80),
    "facet-ii": (2.7012, 125, 1.11, -0.098),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bundled_constants(name):
    b = load_beamline(name)
    drift, energy, beta, alpha = EXPECTED[name]
    assert b.downstream.drift_m == drift and b.energy_mev == energy and b.scan_quad.length_m == 0.108
    assert (b.design_twiss.x.beta, b.design_twiss.x.alpha) == (beta, alpha)
    o = b.optics()
    assert o.downstream["y"] == ((1.0, drift), (0.0, 1.0)) and o.energy_ev == energy * 1e6
    lo, hi = b.scan_quad.bounds_kg
    assert lo < min(b.scan_quad.rough_kg)  # bounds wider than the rough scan (public-code defect)


def test_paper_control_bounds():
    ws02 = {c.name: (c.lower, c.upper) for c in load_beamline("lcls-ws02").controls}
    assert ws02 == {"SOL1": (0.46, 0.485), "CQ1": (-0.015, 0.015), "SQ1": (-0.015, 0.015)}
    facet = {c.name: (c.lower, c.upper, c.pv) for c in load_beamline("facet-ii").controls}
    assert facet["SOL1"] == (0.37, 0.41, "SOLN:IN10:121:BCTRL")


def _write(tmp_path, name, data):
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_user_config_by_path_and_by_env(tmp_path, monkeypatch):
    data = load_beamline("lcls-otr2").model_dump(mode="json")
    data["name"] = "my-line"
    data["downstream"] = {"matrix_x": [[1.0, 3.0], [0.0, 1.0]], "matrix_y": [[1.0, 3.0], [0.0, 1.0]]}
    p = _write(tmp_path, "my-line", data)
    assert load_beamline(p).optics().downstream["x"] == ((1.0, 3.0), (0.0, 1.0))
    monkeypatch.setenv("MULTIPOINT_EMITTANCE_CONFIGS", str(tmp_path))
    assert "my-line" in available_beamlines() and load_beamline("my-line").name == "my-line"


@pytest.mark.parametrize(
    "change, expected",
    [
        (lambda d: d.update(energy_mev=-5), "energy_mev: value=-5"),
        (lambda d: d["scan_quad"].update(length_m="long"), "scan_quad.length_m: value='long'"),
        (lambda d: d.update(colour="red"), "colour: value='red': Extra inputs are not permitted"),
        (lambda d: d["scan_quad"].update(rough_kg=[-9.0, -4.0, 0.0]), "rough_kg: [-9.0] outside bounds_kg"),
        (lambda d: d.pop("screen"), "screen: missing"),
        (lambda d: d["downstream"].update(matrix_x=[[1, 2], [3, 4]]), "expected either drift_m or both"),
    ],
)
def test_errors_name_field_value_and_expectation(tmp_path, change, expected):
    data = load_beamline("lcls-otr2").model_dump(mode="json")
    change(data)
    with pytest.raises(BeamlineConfigError) as info:
        load_beamline(_write(tmp_path, "bad", data))
    assert expected in str(info.value) and "bad.yaml" in str(info.value)


def test_unknown_name():
    with pytest.raises(BeamlineConfigError, match="'nowhere': not a YAML file and not a known name"):
        load_beamline("nowhere")
