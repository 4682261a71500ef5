"""The user-files problem (``emittance-lcls-nn-files``) on files in the published LUME format.

Oracles: the transform chain written out by hand (``lume_files.hand_sizes_m``), the config's own defaults and
ranges, and a closed-form beam (``lume_files.ParabolicBeam``) whose emittance is known exactly. The first five
tests are the defects found with the published network's files, each failing on the loader before the LUME one.
"""

from __future__ import annotations

import warnings

import pytest
import torch
import yaml

lume_torch = pytest.importorskip("lume_torch")

import lume_files as lf  # noqa: E402
from multipoint_emittance.simulator.problems import make_lcls_nn_files  # noqa: E402

# the LUME module's names are imported where used, so that the regression tests above them also run (and fail)
# on the loader they replace
ENV_VAR = "MULTIPOINT_LCLS_NN_DIR"


def LumeModelError():  # noqa: N802 - the exception class, looked up when a test needs it
    from multipoint_emittance.simulator.lume_model import LumeModelError as cls

    return cls


SOL1, CQ1, SQ1, QE04, QE01 = (
    lf.NAMES.index(n)
    for n in (
        "SOLN:IN20:121:BCTRL",
        "QUAD:IN20:121:BCTRL",
        "QUAD:IN20:122:BCTRL",
        "QUAD:IN20:525:BCTRL",
        "QUAD:IN20:425:BCTRL",
    )
)


def _controls(row: torch.Tensor) -> torch.Tensor:
    return row[[SOL1, CQ1, SQ1]][None]


def test_no_warning_on_load(tmp_path):
    """The published files' reverse=True transforms are right: loading them says nothing."""
    lf.write_published_format(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_lcls_nn_files(directory=tmp_path, relative_noise=0.0)


def test_sizes_in_metres_at_the_defaults(tmp_path):
    """At the config's defaults (the operating point) the sizes are the chain's, converted from um to metres."""
    parts = lf.write_published_format(tmp_path)
    src = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0).source
    row = lf.defaults()
    got = src.true_sizes(_controls(row), row[[QE04]])[0]
    torch.testing.assert_close(got, lf.hand_sizes_m(parts, row), rtol=1e-9, atol=0)
    assert ((got > 1e-5) & (got < 3e-3)).all(), got  # hundreds of micrometres, inside OTR2's range


def test_transform_direction_of_a_chosen_input(tmp_path):
    """SOL1 = 0.48 kG m, Q525 = -5 kG through the whole chain equals the hand computation (machine x 0.51427)."""
    parts = lf.write_published_format(tmp_path)
    src = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0).source
    row = lf.defaults()
    row[SOL1], row[QE04] = 0.48, -5.0
    got = src.true_sizes(_controls(row), row[[QE04]])[0]
    torch.testing.assert_close(got, lf.hand_sizes_m(parts, row), rtol=1e-9, atol=0)
    wrong = row.clone()
    wrong[SOL1] = 0.48 / 0.51427**2  # what the inverse factor would feed the network
    assert not torch.allclose(got, lf.hand_sizes_m(parts, wrong), rtol=1e-9, atol=0)


def test_fixed_inputs_at_their_defaults_and_overridden_by_pv_name(tmp_path):
    parts = lf.write_published_format(tmp_path)
    src = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0).source
    assert src.injector.operating_point() == pytest.approx(dict(zip(lf.NAMES, lf.defaults().tolist())))
    moved = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0, fixed={"QUAD:IN20:425:BCTRL": -2.0}).source
    row = lf.defaults()
    row[QE01] = -2.0
    torch.testing.assert_close(
        moved.true_sizes(_controls(row), row[[QE04]])[0], lf.hand_sizes_m(parts, row), rtol=1e-9, atol=0
    )
    with pytest.raises(LumeModelError(), match=r"fixed.CAMR:IN20:186:R_DIST=400.*read_only.*423.868"):
        make_lcls_nn_files(directory=tmp_path, fixed={"CAMR:IN20:186:R_DIST": 400.0})
    with pytest.raises(LumeModelError(), match=r"fixed.QUAD:IN20:425:BCTRL=0.*value_range \[-7.55976, -1.08076\] kG"):
        make_lcls_nn_files(directory=tmp_path, fixed={"QUAD:IN20:425:BCTRL": 0.0})
    with pytest.raises(LumeModelError(), match=r"fixed: 'laser_radius_mm' is not an input"):
        make_lcls_nn_files(directory=tmp_path, fixed={"laser_radius_mm": 0.4})


def test_scan_range_is_inside_the_scan_quads_value_range(tmp_path):
    lf.write_published_format(tmp_path)
    problem = make_lcls_nn_files(directory=tmp_path, relative_noise=0.1)
    lo, hi = problem.domain.measurement_bounds[:, 0].tolist()
    assert (lo, hi) == pytest.approx((-7.55793, -1.08003))  # [-8, 2] (the beamline) cut to QE04's value_range
    assert problem.optics.quad_bounds_kg == pytest.approx((-7.55793, -1.08003))
    # 40 random measurements in the paper's box are all finite (sizes in metres, inside the screen's range)
    X = problem.domain.random(40, torch.Generator().manual_seed(0))
    m = problem.measure(X)
    assert torch.isfinite(m.values).all() and m.reasons == [None] * 40


def test_a_control_bound_outside_the_value_range_is_refused(tmp_path):
    lf.write_published_format(tmp_path)
    with pytest.raises(
        LumeModelError(),
        match=r"control SOL1 bounds \[0.3, 0.48\] kG m: outside the value_range "
        r"\[0.37741, 0.49838\] kG\*m of model input SOLN:IN20:121:BCTRL",
    ):
        make_lcls_nn_files(directory=tmp_path, control_bounds={"SOL1": (0.30, 0.48)})


def test_unknown_units_are_refused(tmp_path):
    cfg = lf.config_dict()
    cfg["input_variables"]["QUAD:IN20:525:BCTRL"]["unit"] = "gauss"
    lf.write_published_format(tmp_path, config=cfg)
    with pytest.raises(LumeModelError(), match=r"input QUAD:IN20:525:BCTRL: unit 'gauss' is not one this loader knows"):
        make_lcls_nn_files(directory=tmp_path)
    cfg = lf.config_dict()
    cfg["output_variables"]["OTRS:IN20:571:YRMS"]["unit"] = "kG"
    lf.write_published_format(tmp_path, config=cfg)
    with pytest.raises(LumeModelError(), match=r"output OTRS:IN20:571:YRMS: unit 'kG' .* cannot be converted to 'm'"):
        make_lcls_nn_files(directory=tmp_path)


def test_folder_config_path_and_environment_variable(tmp_path, monkeypatch):
    lf.write_published_format(tmp_path)
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    a = make_lcls_nn_files(relative_noise=0.0).source
    b = make_lcls_nn_files(directory=tmp_path / "model_config.yaml", relative_noise=0.0).source
    row = lf.defaults()
    torch.testing.assert_close(a.true_sizes(_controls(row), row[[QE04]]), b.true_sizes(_controls(row), row[[QE04]]))
    monkeypatch.delenv(ENV_VAR)
    with pytest.raises(FileNotFoundError, match=ENV_VAR):
        make_lcls_nn_files()
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no model_config.yaml"):
        make_lcls_nn_files(directory=tmp_path / "empty")
    (tmp_path / "model.pt").unlink()
    with pytest.raises(FileNotFoundError, match="model.pt: named in the model config but missing"):
        make_lcls_nn_files(directory=tmp_path)


def test_refuses_classes_outside_the_allow_list(tmp_path):
    from multipoint_emittance.beamline import load_beamline

    lf.write_published_format(tmp_path, network=lf.ParabolicBeam(load_beamline("lcls-otr2").optics()))
    with pytest.raises(
        LumeModelError(),
        match=r"model.pt: could not be read with torch.load\(weights_only=True\): it holds lume_files.ParabolicBeam.*"
        r"trust_pickles=True",
    ):
        make_lcls_nn_files(directory=tmp_path)


def test_a_model_written_by_lume_torch_itself(tmp_path):
    """lume-torch's own dump (its file names, list-form variables) loads the same way."""
    from lume_torch.models import TorchModel

    lf.write_published_format(tmp_path / "typo")
    with pytest.raises(ValueError, match="units"):  # lume-torch alone refuses the published "units:" spelling
        TorchModel(str(tmp_path / "typo" / "model_config.yaml"))
    parts = lf.write_published_format(tmp_path / "published", config=lf.config_dict(units_typo=False))
    model = TorchModel(str(tmp_path / "published" / "model_config.yaml"))
    (tmp_path / "dumped").mkdir()
    model.dump(str(tmp_path / "dumped" / "injector.yml"))
    text = (tmp_path / "dumped" / "injector.yml").read_text()
    assert "input_pv_to_sim" not in text and "injector_model.pt" in text  # lume-torch's names, not the published
    src = make_lcls_nn_files(directory=tmp_path / "dumped" / "injector.yml", relative_noise=0.0).source
    row = lf.defaults()
    torch.testing.assert_close(
        src.true_sizes(_controls(row), row[[QE04]])[0], lf.hand_sizes_m(parts, row), rtol=1e-9, atol=0
    )


def test_ground_truth_is_the_noise_free_adaptive_scan_and_is_cached(tmp_path, monkeypatch):
    """On an exactly parabolic beam the procedure's emittance is the closed form; the second build reads it."""
    from multipoint_emittance.beamline import load_beamline
    from multipoint_emittance.simulator import nn_truth

    beam = lf.ParabolicBeam(load_beamline("lcls-otr2").optics())
    lf.write_published_format(tmp_path / "m", network=beam)
    monkeypatch.setenv(nn_truth.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(nn_truth, "ADAPTIVE_GRID", 3)  # SOL1 0.46, 0.4725 (the optimum), 0.485
    problem = make_lcls_nn_files(directory=tmp_path / "m", relative_noise=0.1, ground_truth=True, trust_pickles=True)
    assert problem.optimum.value == pytest.approx(beam.true_emittance(0.4725), rel=1e-6)
    assert float(problem.optimum.controls[0]) == pytest.approx(0.4725)
    c = torch.tensor([[0.48, 0.01, -0.01], [0.465, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(
        problem.true_objective(c),
        torch.tensor([beam.true_emittance(0.48), beam.true_emittance(0.465)], dtype=torch.float64),
        rtol=1e-6,
        atol=0,
    )
    cached = list((tmp_path / "cache" / "lume-truth").glob("*.json"))
    assert len(cached) == 1 and "adaptive scan" in yaml.safe_load(cached[0].read_text())["definition"]

    def boom(*a, **k):
        raise AssertionError("computed again instead of read from the cache")

    monkeypatch.setattr(nn_truth, "adaptive_truth_minimum", boom)
    monkeypatch.setattr("multipoint_emittance.simulator.problems.adaptive_truth_minimum", boom)
    again = make_lcls_nn_files(directory=tmp_path / "m", relative_noise=0.1, ground_truth=True, trust_pickles=True)
    assert again.optimum.value == problem.optimum.value
    # other files, another key: the cache never answers for a different network
    lf.write_published_format(tmp_path / "m", network=lf.ParabolicBeam(beam.optics, sol1_best=0.47))
    with pytest.raises(AssertionError, match="computed again"):
        make_lcls_nn_files(directory=tmp_path / "m", relative_noise=0.1, ground_truth=True, trust_pickles=True)
