"""How the objective is shown to people: scaled, named, with its unit; records keep the problem's units."""

import math

import pytest

from multipoint import ObjectiveDisplay
from multipoint.contract.registry import make_problem


def test_format_scales_the_value_and_appends_the_unit():
    show = ObjectiveDisplay("emittance", "µm", 1e6)
    assert show.value(4.567e-7) == pytest.approx(0.4567)
    assert show.format(4.567e-7, 1.77e-8) == "0.4567 ± 0.0177 µm"
    assert show.format(4.51461e-7, 1.234e-8, 6, 3) == "0.451461 ± 0.0123 µm"
    assert show.format(float("nan")) == "nan µm"
    assert show.label == "emittance [µm]"
    assert ObjectiveDisplay().format(0.4, 0.05) == "0.4 ± 0.05"  # the default: no unit, no scaling
    assert ObjectiveDisplay().label == "objective"


def test_the_description_round_trips_and_old_records_get_the_default():
    show = ObjectiveDisplay("width", "mm", 1e3)
    assert ObjectiveDisplay.from_description(show.describe()) == show
    assert ObjectiveDisplay.from_description(None) == ObjectiveDisplay()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(scale=0.0), "ObjectiveDisplay.scale: 0.0, expected a finite number > 0"),
        (dict(scale=math.inf), "ObjectiveDisplay.scale: inf"),
        (dict(name=" "), "ObjectiveDisplay.name: empty"),
    ],
)
def test_bad_display_names_the_field_and_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        ObjectiveDisplay(**kwargs)


def test_emittance_reads_in_micrometres_and_the_toys_keep_the_default():
    problem = make_problem("emittance-lcls-sim")
    described = problem.describe()["objective_display"]
    assert described["name"] == "emittance" and described["unit"] == "µm"
    opt = problem.optimum.value  # normalised emittance in m rad; 1 µm = 1e-6 m rad
    assert problem.objective_display.format(opt) == f"{opt * 1e6:.4g} µm"
    assert make_problem("toy-parabola").describe()["objective_display"] == ObjectiveDisplay().describe()
