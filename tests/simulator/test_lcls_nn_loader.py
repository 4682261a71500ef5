"""Round trip of the LCLS NN loader on a randomly initialised network written in the same file format."""

from __future__ import annotations

import pytest
import torch
from botorch.models.transforms.input import AffineInputTransform
from torch import nn

from multipoint_emittance.simulator.nn_files import (
    ENV_VAR,
    INPUT_NAMES,
    REFERENCE_PV_TO_SIM,
    LCLSInjectorNN,
    lcls_nn_architecture,
    lcls_nn_files_source,
)


def _affine(coef, offset) -> AffineInputTransform:
    c = torch.as_tensor(coef, dtype=torch.float64)
    return AffineInputTransform(d=c.shape[0], coefficient=c, offset=torch.as_tensor(offset, dtype=torch.float64))


def write_files(directory, seed: int = 0) -> dict:
    """Write model.pt and the four transforms as SLAC's files are written (whole pickled objects)."""
    torch.manual_seed(seed)
    model = lcls_nn_architecture()
    g = torch.Generator().manual_seed(seed)
    pv_coef = torch.ones(16, dtype=torch.float64)
    for name, factor in REFERENCE_PV_TO_SIM.items():
        pv_coef[INPUT_NAMES.index(name)] = 1.0 / factor
    parts = {
        "model": model,
        "input_pv_to_sim": _affine(pv_coef, torch.zeros(16)),
        "input_sim_to_nn": _affine(1 + torch.rand(16, generator=g, dtype=torch.float64), torch.randn(16, generator=g, dtype=torch.float64)),
        "output_sim_to_nn": _affine(1e-4 * (1 + torch.rand(5, generator=g, dtype=torch.float64)), torch.full((5,), 3e-4)),
        "output_pv_to_sim": _affine(torch.ones(5), torch.zeros(5)),
    }
    for name, obj in parts.items():
        torch.save(obj, directory / f"{name}.pt")
    return parts


def test_round_trip_matches_hand_computation(tmp_path):
    parts = write_files(tmp_path)
    net = LCLSInjectorNN(tmp_path)
    assert sum(p.numel() for p in net.model.parameters()) == 313_705
    x = torch.randn(6, 16, dtype=torch.float64)
    p1, p2, o1, o2 = (parts[k] for k in ("input_pv_to_sim", "input_sim_to_nn", "output_sim_to_nn", "output_pv_to_sim"))
    z = ((x - p1.offset) / p1.coefficient - p2.offset) / p2.coefficient
    with torch.no_grad():
        y = parts["model"].eval()(z)
    expected = (y * o1.coefficient + o1.offset) * o2.coefficient + o2.offset
    torch.testing.assert_close(net.predict(x), expected, rtol=1e-12, atol=0)


def test_inputs_are_placed_by_name(tmp_path, monkeypatch):
    write_files(tmp_path)
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    net = LCLSInjectorNN(reference={"charge_pc": 250.0})
    controls = torch.tensor([[0.47, 0.01, -0.02]], dtype=torch.float64)
    row = net.inputs(controls, torch.tensor([-3.0], dtype=torch.float64))[0]
    named = dict(zip(INPUT_NAMES, row.tolist()))
    assert (named["SOL1"], named["CQ1"], named["SQ1"], named["QE04"], named["charge_pc"]) == (0.47, 0.01, -0.02, -3.0, 250.0)
    # the fixed inputs sit at the centre of the (min-max) training range
    t = net.in_sim_to_nn
    centre_sim = t.offset.reshape(-1) + 0.5 * t.coefficient.reshape(-1)
    assert named["laser_radius_mm"] == pytest.approx(float(centre_sim[0]))
    src = lcls_nn_files_source(reference={"charge_pc": 250.0}, relative_noise=0.0)
    out = src.beam_sizes(controls, torch.tensor([-3.0], dtype=torch.float64))
    torch.testing.assert_close(out.sigma, net.sizes(controls, torch.tensor([-3.0], dtype=torch.float64)))


def test_missing_directory_and_files_are_named(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with pytest.raises(FileNotFoundError, match=ENV_VAR):
        LCLSInjectorNN()
    with pytest.raises(FileNotFoundError, match="missing .*model.pt"):
        LCLSInjectorNN(tmp_path)
    with pytest.raises(ValueError, match="unknown inputs \\['SOL2'\\]"):
        write_files(tmp_path)
        LCLSInjectorNN(tmp_path, reference={"SOL2": 1.0})


def test_refuses_classes_outside_the_allow_list(tmp_path):
    write_files(tmp_path)
    torch.save(nn.Sequential(nn.Linear(16, 5), nn.ReLU()).double(), tmp_path / "model.pt")
    with pytest.raises(ValueError, match="model.pt: could not be read with weights_only=True"):
        LCLSInjectorNN(tmp_path)


def test_wrong_architecture_is_reported(tmp_path):
    write_files(tmp_path)
    torch.save(nn.Sequential(nn.Linear(15, 5)).double(), tmp_path / "model.pt")
    with pytest.raises(ValueError, match=r"model.pt: \(inputs, outputs\)=\(15, 5\), expected \(16, 5\)"):
        LCLSInjectorNN(tmp_path)


def test_files_problem_factory(tmp_path):
    from multipoint_emittance.simulator.problems import make_lcls_nn_files

    write_files(tmp_path)
    problem = make_lcls_nn_files(directory=tmp_path, relative_noise=0.0)
    assert problem.name == "emittance-lcls-nn-files" and problem.optimum is None
    m = problem.measure(torch.tensor([[0.47, 0.0, 0.0, -3.0]], dtype=torch.float64))
    assert m.values.shape == (1, 2) and len(m.reasons) == 1
