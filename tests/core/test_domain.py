"""Joint domain: validation errors name the variable; scaling and designs respect the bounds."""

import math

import pytest
import torch

from multipoint import DomainError, JointDomain, Variable, control, measurement


def make_domain():
    return JointDomain(
        [control("sol", 0.46, 0.485, "kG m"), measurement("q", -6.0, 0.0, "kG"), control("cq", -0.02, 0.02, "kG")]
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(name="a", lower=1.0, upper=1.0), "'a': lower=1.0 must be below upper=1.0"),
        (dict(name="b", lower=2.0, upper=1.0), "'b': lower=2.0 must be below upper=1.0"),
        (dict(name="c", lower=-math.inf, upper=1.0), "'c': lower=-inf, expected a finite number"),
        (dict(name="d", lower=0.0, upper=math.nan), "'d': upper=nan, expected a finite number"),
        (dict(name="e", lower=0.0, upper=1.0, role="knob"), "'e': role='knob'"),
        (dict(name="", lower=0.0, upper=1.0), "name=''"),
    ],
)
def test_bad_variable_names_the_variable(kwargs, message):
    with pytest.raises(DomainError) as err:
        Variable(**kwargs)
    assert message in str(err.value)


def test_bad_domains():
    with pytest.raises(DomainError, match="'x': duplicate name"):
        JointDomain([control("x", 0, 1), measurement("x", 0, 1)])
    with pytest.raises(DomainError, match="no control variable"):
        JointDomain([measurement("z", 0, 1)])
    with pytest.raises(DomainError, match="no measurement variable"):
        JointDomain([control("x", 0, 1)])


def test_scaling_round_trip_and_roles():
    dom = make_domain()
    assert dom.control_names == ("sol", "cq") and dom.measurement_names == ("q",)
    assert (dom.d, dom.dc, dom.dm) == (3, 2, 1)
    X = dom.sobol(64, seed=3)
    assert dom.contains(X).all()
    U = dom.to_unit(X)
    assert U.min() >= 0 and U.max() <= 1
    torch.testing.assert_close(dom.from_unit(U), X, rtol=0, atol=1e-15)
    # corners map to the bounds
    torch.testing.assert_close(dom.from_unit(torch.ones(3, dtype=torch.float64)), dom.bounds[1])
    c, z = dom.split(X)
    torch.testing.assert_close(dom.join(c, z), X)
    torch.testing.assert_close(c[:, 0], X[:, 0])
    torch.testing.assert_close(z[:, 0], X[:, 1])


def test_designs_are_seeded_and_in_bounds():
    dom = make_domain()
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    torch.testing.assert_close(dom.random(10, g1), dom.random(10, g2))
    torch.testing.assert_close(dom.sobol(8, seed=1), dom.sobol(8, seed=1))
    assert not torch.equal(dom.sobol(8, seed=1), dom.sobol(8, seed=2))
    C = dom.sobol_controls(32)
    lo, hi = dom.control_bounds
    assert ((C >= lo) & (C <= hi)).all()


def test_check_points_names_the_offending_variable():
    dom = make_domain()
    X = dom.sobol(3)
    X[1, 1] = 0.5  # q above its upper bound 0
    with pytest.raises(DomainError, match=r"points\[1\]: q=0.5 is outside its bounds; expected within \[-6.0, 0.0\]"):
        dom.check_points(X)
    X[1, 1] = float("nan")
    with pytest.raises(DomainError, match="q=nan is not finite"):
        dom.check_points(X)
    with pytest.raises(DomainError, match="expected last dimension 3"):
        dom.check_points(torch.zeros(2, 4))


def test_describe_round_trip():
    dom = make_domain()
    again = JointDomain.from_description(dom.describe())
    assert again.names == dom.names and torch.equal(again.bounds, dom.bounds)
