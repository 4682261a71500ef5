"""``emittance-lcls-nn-files`` with two truths and the scan range opt-in, on networks in the published format.

Oracles: the closed form the trait network is built from (its own emittance and that emittance's minimum are
known exactly), the config's value_range, and the messages' named fields.
"""

from __future__ import annotations

import warnings

import pytest
import torch
import yaml

pytest.importorskip("lume_torch")

from multipoint_emittance.simulator import nn_truth  # noqa: E402
from multipoint_emittance.simulator import trait_network as tn  # noqa: E402
from multipoint_emittance.simulator.lume_model import ExtrapolationWarning, LumeModelError  # noqa: E402
from multipoint_emittance.simulator.problems import make_lcls_nn_files  # noqa: E402

QE04 = "QUAD:IN20:525:BCTRL"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("trait")
    tn.build_trait_network(d, seed=0, n_u=64, n_c=192, n_train=12000, n_check=100)
    return d


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(nn_truth.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(nn_truth, "ADAPTIVE_GRID", 3)  # the procedure's truth on 27 points: seconds
    return tmp_path / "cache"


def test_a_scan_range_beyond_the_value_range_is_refused_naming_input_range_and_request(files):
    with pytest.raises(
        LumeModelError,
        match=r"scan_range_kg \[-6, 0\] kG: outside the value_range "
        r"\[-7.55793, -1.08003\] kG of model input QUAD:IN20:525:BCTRL .*"
        r"allow_outside_value_range=true",
    ):
        make_lcls_nn_files(directory=files, scan_range_kg=(-6, 0))
    with pytest.raises(
        LumeModelError,
        match=r"scan_range_kg \[-9, -2\] kG: outside the setting range \[-8, 2\] kG "
        r"of scan quad Q525 in beamline 'lcls-otr2'",
    ):
        make_lcls_nn_files(directory=files, scan_range_kg=(-9, -2), allow_outside_value_range=True)
    with pytest.raises(LumeModelError, match=r"scan_range_kg=\[-2.0, -4.0\]: expected \[lower, upper\]"):
        make_lcls_nn_files(directory=files, scan_range_kg=(-2, -4))


def test_the_opt_in_scans_the_papers_range_and_names_every_input_outside_its_value_range(files):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        problem = make_lcls_nn_files(directory=files, scan_range_kg=(-6, 0), allow_outside_value_range=True)
    said = [str(w.message) for w in caught if issubclass(w.category, ExtrapolationWarning)]
    line = (
        "model input QUAD:IN20:525:BCTRL used over [-6, 0] kG, outside its value_range [-7.55793, -1.08003] kG "
        "(allow_outside_value_range): the network extrapolates there"
    )
    assert said == [line]  # the scan quad, the only input outside; once
    assert problem.describe()["lume"]["outside_value_range"] == [line]  # and in the run's record
    assert problem.domain.measurement_bounds[:, 0].tolist() == [-6.0, 0.0]
    assert problem.optics.quad_bounds_kg == (-6.0, 0.0)
    assert problem.beamline.scan_quad.rough_kg == pytest.approx((-6.0, -4.0, -2.0, 0.0))  # the paper's rough scan
    X = torch.tensor([[0.47, 0.0, 0.0, -0.5]], dtype=torch.float64)  # beyond -1.08 kG: measured, not refused
    assert torch.isfinite(problem.measure(X).values).all()


def test_a_scan_range_inside_the_value_range_needs_no_opt_in_and_says_nothing(files):
    with warnings.catch_warnings():
        warnings.simplefilter("error", ExtrapolationWarning)
        problem = make_lcls_nn_files(directory=files, scan_range_kg=(-6, -2))
    assert problem.domain.measurement_bounds[:, 0].tolist() == [-6.0, -2.0]
    assert problem.describe()["lume"]["outside_value_range"] == []
    default = make_lcls_nn_files(directory=files)  # no range given: the beamline's cut to the value_range, as before
    assert default.domain.measurement_bounds[:, 0].tolist() == pytest.approx([-7.55793, -1.08003])


def test_ground_truth_gives_the_network_truth_next_to_the_procedures(files, cache):
    """The extra truth 'network' is the network's own sqrt(eps_nx eps_ny): the closed form's to the network's
    accuracy, and its optimum the closed form's minimum (a grid of 21 would miss it by a grid step)."""
    problem = make_lcls_nn_files(
        directory=files, relative_noise=0.1, ground_truth=True, scan_range_kg=(-6, 0), allow_outside_value_range=True
    )
    assert problem.capabilities.true_objective and problem.optimum is not None  # the procedure's, as before
    truth = problem.extra_truth("network")
    assert [t.name for t in problem.capabilities.extra_truths] == ["network"]
    beam = tn.TraitBeam()
    c = torch.tensor([[0.47, 0.01, -0.01], [0.465, -0.015, 0.005], [0.48, 0.0, 0.0]], dtype=torch.float64)
    own = beam.own_emittance(c)
    torch.testing.assert_close(truth.objective(c), torch.sqrt(own[:, 0] * own[:, 1]), rtol=5e-3, atol=0)
    best_controls, best = beam.own_minimum()
    assert truth.optimum.value == pytest.approx(best, rel=2e-3)
    torch.testing.assert_close(truth.optimum.controls, best_controls, rtol=0, atol=3e-4)
    # the two truths are two: the network's own emittance is about half the procedure's, and lower at its own optimum
    assert truth.optimum.value < 0.6 * problem.optimum.value
    assert float(truth.objective(problem.optimum.controls[None])[0]) > truth.optimum.value
    described = problem.describe()["lume"]["extra_truths"]
    assert described[0]["name"] == "network" and "L-BFGS-B" in described[0]["definition"]


def test_the_minimum_is_a_grid_then_a_refinement_and_is_deterministic(files):
    problem = make_lcls_nn_files(directory=files)
    lo, hi = problem.domain.control_bounds
    a = nn_truth.network_minimum(problem.source.injector, lo, hi, grid=5, starts=2)
    b = nn_truth.network_minimum(problem.source.injector, lo, hi, grid=5, starts=2)
    assert a == b
    _, best = tn.TraitBeam().own_minimum()
    assert a["value"] <= a["grid_value"] and a["grid_value"] > best * 1.002  # a 5-point grid alone misses it
    assert a["value"] == pytest.approx(best, rel=2e-3)  # the refinement finds it
    assert a["valid_fraction"] == 1.0 and a["grid_per_axis"] == 5 and a["version"] == nn_truth.NETWORK_TRUTH_VERSION


def test_without_emittance_outputs_in_the_map_nothing_changes(files, cache, tmp_path):
    sizes_only = tmp_path / "sizes-only.yaml"
    sizes_only.write_text(
        yaml.safe_dump(
            dict(beamline="lcls-otr2", scan_quad=QE04, sizes=dict(x="OTRS:IN20:571:XRMS", y="OTRS:IN20:571:YRMS"))
        )
    )
    paper = dict(scan_range_kg=(-6, 0), allow_outside_value_range=True)  # the procedure needs both waists
    plain = make_lcls_nn_files(directory=files, map=str(sizes_only), ground_truth=True, **paper)
    assert plain.capabilities.extra_truths == () and plain.source.injector.emittance_outputs is None
    with pytest.raises(LumeModelError, match="no 'emittance' outputs named"):
        plain.source.injector.network_emittances(torch.zeros(1, 3, dtype=torch.float64))
    both = make_lcls_nn_files(directory=files, ground_truth=True, **paper)  # the bundled map names norm_emit_x/y
    assert [t.name for t in both.capabilities.extra_truths] == ["network"]
    assert both.optimum.value == plain.optimum.value
    # one cached procedure truth: the emittance outputs are not part of its key
    assert len(list((cache / "lume-truth").glob("*.json"))) == 1


def test_a_map_naming_emittance_outputs_the_model_lacks_is_refused(files, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        yaml.safe_dump(
            dict(
                beamline="lcls-otr2",
                scan_quad=QE04,
                sizes=dict(x="OTRS:IN20:571:XRMS", y="OTRS:IN20:571:YRMS"),
                emittance=dict(x="norm_emit_x", y="emit_y"),
            )
        )
    )
    with pytest.raises(
        LumeModelError,
        match=r"map emittance.y='emit_y': not an output of the model; outputs: \[.*"
        r"'norm_emit_y'.*\] \(a map without 'emittance' uses the sizes alone\)",
    ):
        make_lcls_nn_files(directory=files, map=str(bad))
