"""The test network with the published LCLS injector network's traits (``simulator/trait_network.py``).

Format facts are checked against the published ``model_config.yaml`` layout as the tests' own copy has it
(``lume_files``: GitHub slaclab/lcls_cu_injector_ml_model), the traits against oracles that do not share the
builder's code: numpy's argmin and least-squares parabola, the project's one-scan thick-quad fit
(``multipoint_emittance.fit.fit_emittance``), lume-torch's own evaluation, and the closed form.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("lume_torch")

import lume_files as lf  # noqa: E402
from multipoint_emittance.fit import fit_emittance  # noqa: E402
from multipoint_emittance.simulator import trait_network as tn  # noqa: E402
from multipoint_emittance.simulator.lume_model import LumeModelError  # noqa: E402
from multipoint_emittance.simulator.problems import make_lcls_nn_files  # noqa: E402

N_CONTROLS = 40  # random controls in the paper's box, seeded
PAPER_RANGE_KG = (-6.0, 0.0)


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    """A small trait network (about a second) and the problem over it, scanned over QE04's value_range."""
    d = tmp_path_factory.mktemp("trait")
    report = tn.build_trait_network(d, seed=0, n_u=32, n_c=48, n_train=3000, n_check=500)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the published format loads without a word
        problem = make_lcls_nn_files(directory=d, relative_noise=0.0)
    return d, report, problem


def paper_box_controls(n: int = N_CONTROLS, seed: int = 0) -> torch.Tensor:
    """Controls ``(n, 3)`` uniform over SOL1 0.46-0.485 kG m, CQ1 and SQ1 +-0.02 kG (the paper's box)."""
    u = torch.rand(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return torch.tensor([0.46, -0.02, -0.02], dtype=torch.float64) + u * torch.tensor([0.025, 0.04, 0.04])


def scan(problem, c: torch.Tensor, q: torch.Tensor) -> np.ndarray:
    return problem.source.true_sizes(c.expand(q.shape[0], -1), q).numpy()


def test_the_files_are_in_the_published_format(network):
    d, _, _ = network
    cfg = yaml.safe_load((d / "model_config.yaml").read_text())
    assert list(cfg["input_variables"]) == lf.NAMES  # the published 16 inputs, by PV name, in order
    for name, unit, default, rng, read_only, _ in lf.INPUTS:
        var = cfg["input_variables"][name]
        assert (var["variable_class"], var["unit"], var["read_only"]) == ("TorchScalarVariable", unit, read_only)
        assert var["default_value"] == pytest.approx(default, rel=1e-4) and var["value_range"] == pytest.approx(rng)
    assert {k: v["unit"] for k, v in cfg["output_variables"].items()} == dict(lf.OUTPUTS)
    assert (cfg["model"], cfg["input_transformers"], cfg["output_transformers"]) == (
        "model.pt",
        ["input_pv_to_sim.pt", "input_sim_to_nn.pt"],
        ["output_sim_to_nn.pt", "output_pv_to_sim.pt"],
    )
    from multipoint_emittance.simulator.lume_model import SAFE_CLASSES

    with torch.serialization.safe_globals(SAFE_CLASSES):  # no code runs: the published files load so too
        t = {
            n: torch.load(d / f"{n}.pt", weights_only=True)
            for n in ("input_pv_to_sim", "input_sim_to_nn", "output_sim_to_nn", "output_pv_to_sim")
        }
        model = torch.load(d / "model.pt", weights_only=True)
    assert [t[n].reverse for n in t] == [True, False, False, True]
    assert (
        t["input_pv_to_sim"].coefficient.dtype == torch.float32
        and t["input_sim_to_nn"].coefficient.dtype == torch.float64
    )
    torch.testing.assert_close(t["input_pv_to_sim"].coefficient.reshape(-1).double(), lf.PV_TO_SIM, rtol=1e-6, atol=0)
    lo, width = lf.sim_minmax()  # min-max over each value_range in simulation units
    torch.testing.assert_close(t["input_sim_to_nn"].offset.reshape(-1), lo, rtol=1e-4, atol=1e-9)
    torch.testing.assert_close(t["input_sim_to_nn"].coefficient.reshape(-1), width, rtol=1e-4, atol=1e-9)
    torch.testing.assert_close(
        t["output_pv_to_sim"].coefficient.reshape(-1).double(), lf.OUT_PV_TO_SIM, rtol=1e-6, atol=0
    )
    assert isinstance(model, torch.nn.Sequential) and model[0].weight.dtype == torch.float64


def test_a_build_is_deterministic_and_reproduces_its_closed_form(network, tmp_path):
    d, report, _ = network
    tn.build_trait_network(tmp_path, seed=0, n_u=32, n_c=48, n_train=3000, n_check=500)
    assert (tmp_path / "model.pt").read_bytes() == (d / "model.pt").read_bytes()
    # the loader's sizes (m) and own emittances (m rad) against TraitBeam at fresh points: a small network
    assert max(report["size_rel_error"]["p99"]) < 0.03 and max(report["emittance_rel_error"]["p99"]) < 0.05


def trait_a(problem) -> tuple[int, int, int]:
    """Of the box's controls: how many have the x size still falling at QE04's upper end (numpy argmin over a
    41-setting scan of the value_range), an x fit over that scan that fails, and the x waist inside -6 ... 0 kG."""
    lo, hi = problem.source.injector.inputs["QUAD:IN20:525:BCTRL"].value_range
    inside, paper = torch.linspace(lo, hi, 41, dtype=torch.float64), torch.linspace(*PAPER_RANGE_KG, 61)
    beyond = x_fit_fails = waist_in_paper_range = 0
    for c in paper_box_controls():
        s = scan(problem, c, inside)
        beyond += int(np.argmin(s[:, 0]) == len(inside) - 1 and s[-1, 0] < s[-2, 0])
        x_fit_fails += int(not fit_emittance(inside.numpy(), s, None, problem.optics).x.ok)
        sp = scan(problem, c, paper.double())
        waist_in_paper_range += int(0 < np.argmin(sp[:, 0]) < len(paper) - 1)
    return beyond, x_fit_fails, waist_in_paper_range


def trait_b(problem) -> list[float]:
    """Per plane, the median over the box of the rms residual of numpy's least-squares parabola to sigma^2 over
    a 15-setting scan of -6 ... 0 kG, over the mean sigma^2."""
    q = torch.linspace(*PAPER_RANGE_KG, 15, dtype=torch.float64)
    dev = [[], []]
    for c in paper_box_controls():
        s = scan(problem, c, q)
        for p in (0, 1):
            s2 = s[:, p] ** 2
            resid = s2 - np.polyval(np.polyfit(q.numpy(), s2, 2), q.numpy())
            dev[p].append(np.sqrt(np.mean(resid**2)) / s2.mean())
    return [float(np.median(d)) for d in dev]


def trait_c(problem) -> tuple[int, float]:
    """How many noise-free 15-setting scans of -6 ... 0 kG the project's thick-quad fit accepts, and the median
    over them of the network's own sqrt(eps_nx eps_ny) (read by the loader, m rad) over the fitted one."""
    q = torch.linspace(*PAPER_RANGE_KG, 15, dtype=torch.float64)
    ratios = []
    for c in paper_box_controls():
        fit = fit_emittance(q.numpy(), scan(problem, c, q), None, problem.optics)
        if fit.ok:
            e = problem.source.injector.network_emittances(c[None])[0]
            ratios.append(float(torch.sqrt(e[0] * e[1])) / fit.geometric_mean)
    return len(ratios), float(np.median(ratios)) if ratios else float("nan")


def test_trait_a_the_x_waist_lies_beyond_the_upper_end_of_qe04s_value_range(network):
    """At most controls of the paper's box the x size still falls at QE04's upper end: an x scan over the
    value_range sees one side of the parabola (its fit fails), one over the paper's -6 ... 0 kG the waist (the
    published network, by the same oracle: 40, 39 and 40 of the 40)."""
    _, _, problem = network
    lo, hi = problem.source.injector.inputs["QUAD:IN20:525:BCTRL"].value_range
    assert (lo, hi) == pytest.approx((-7.55793, -1.08003))
    assert tuple(problem.domain.measurement_bounds[:, 0].tolist()) == pytest.approx((lo, hi))
    beyond, x_fit_fails, waist_in_paper_range = trait_a(problem)
    assert min(beyond, x_fit_fails, waist_in_paper_range) >= 0.8 * N_CONTROLS, (
        beyond,
        x_fit_fails,
        waist_in_paper_range,
    )


def test_trait_b_sigma2_is_a_few_percent_off_a_parabola_in_q5(network):
    """The median over the box is 2.5-9% in each plane and at least 4% in one (the published network, by the
    same oracle: 2.9% in x, 5.3% in y)."""
    medians = trait_b(network[2])
    assert all(0.025 <= m <= 0.09 for m in medians) and max(medians) >= 0.04, medians


def test_trait_c_its_own_emittance_is_about_half_of_a_thick_quad_fit_of_its_sizes(network):
    """The median ratio over the box is 0.4-0.6, with the fit valid at most controls (the published network, by
    the same oracle: 0.66, with the fit valid at 6 of the 40)."""
    n_fits, ratio = trait_c(network[2])
    assert n_fits >= 0.8 * N_CONTROLS and 0.4 <= ratio <= 0.6, (n_fits, ratio)


def test_the_trait_oracles_tell_a_network_without_the_traits(tmp_path):
    """The same oracles on a network of the same builder whose beam has its x waist inside QE04's range, no
    distortion and its own emittance equal to the fitted one: each trait's test would fail."""
    beam = tn.TraitBeam(waist_kg=(-3.5, -4.2), distortion=(0.0, 0.0), own_ratio=1.0)
    tn.build_trait_network(tmp_path, beam, seed=0, n_u=32, n_c=48, n_train=3000, n_check=100)
    problem = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0)
    beyond, x_fit_fails, _ = trait_a(problem)
    assert beyond == 0 and x_fit_fails <= 0.1 * N_CONTROLS, (beyond, x_fit_fails)
    assert max(trait_b(problem)) < 0.01
    assert trait_c(problem)[1] > 0.9


def test_the_loader_reads_the_emittance_outputs_in_m_rad(network, tmp_path):
    """lume-torch's own numbers are in the config's m.rad; the loader's are the same in m rad, and the closed
    form's own emittance; another unit is converted by its factor, and a length is refused."""
    import shutil

    from lume_torch.models import TorchModel

    d, _, problem = network
    c = paper_box_controls(5, seed=1)
    got = problem.source.injector.network_emittances(c)
    raw = TorchModel(str(d / "model_config.yaml")).evaluate(
        problem.source.injector.input_dict(c, torch.full((5,), -3.2184, dtype=torch.float64))
    )  # the scan quad at its default_value
    raw = torch.stack([raw["norm_emit_x"].reshape(-1), raw["norm_emit_y"].reshape(-1)], -1).double()
    torch.testing.assert_close(got, raw, rtol=1e-12, atol=0)
    torch.testing.assert_close(got, tn.TraitBeam().own_emittance(c), rtol=0.05, atol=0)
    assert ((got > 2e-7) & (got < 3e-6)).all()  # normalised emittances of 0.2-3 um, in m rad
    for unit, factor in (("mm.mrad", 1e-6), ("um", None)):
        shutil.copytree(d, tmp_path / unit)
        cfg = yaml.safe_load((tmp_path / unit / "model_config.yaml").read_text())
        cfg["output_variables"]["norm_emit_y"]["unit"] = unit
        (tmp_path / unit / "model_config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
        if factor is None:
            with pytest.raises(
                LumeModelError,
                match=r"output norm_emit_y: unit 'um' \(length\) cannot be converted "
                r"to 'm rad' \(emittance\)",
            ):
                make_lcls_nn_files(directory=tmp_path / unit)
            continue
        other = make_lcls_nn_files(directory=tmp_path / unit).source.injector.network_emittances(c)
        torch.testing.assert_close(other[:, 0], got[:, 0], rtol=1e-12, atol=0)
        torch.testing.assert_close(other[:, 1], got[:, 1] * factor, rtol=1e-12, atol=0)
