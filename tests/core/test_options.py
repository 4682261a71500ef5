"""Typed options: the one strict base for configs, problem factories that validate what they are given."""

import pytest
from pydantic import Field, ValidationError

from multipoint.common.config import StrictConfig
from multipoint.contract.options import OptionsError, describe_options, problem_factory
from multipoint.contract.virtual import MinimiserConfig


def test_minimiser_settings_are_validated_with_bounds():
    with pytest.raises(ValidationError) as exc:
        MinimiserConfig(n_candidates=-5, steps="x")
    text = str(exc.value)
    assert "n_candidates" in text and "greater than or equal to 1" in text and "steps" in text
    with pytest.raises(ValidationError, match="lr"):
        MinimiserConfig(lr=0)
    with pytest.raises(ValidationError, match="n_candiates"):
        MinimiserConfig(n_candiates=64)  # a misspelt key is refused, not ignored
    assert MinimiserConfig.model_validate({"n_candidates": 64}).n_candidates == 64


class Inner(StrictConfig):
    steps: int = Field(3, ge=0, description="how many")


class Options(StrictConfig):
    width: float = Field(1.0, gt=0, description="a width")
    inner: Inner = Field(default_factory=Inner)


@problem_factory(Options)
def factory(options: Options):
    return options


def test_a_declared_factory_validates_keywords_and_takes_its_model():
    got = factory(width=2, inner={"steps": 5})
    assert isinstance(got, Options) and got.width == 2.0 and got.inner == Inner(steps=5)
    given = Options(width=3)
    assert factory(given) is given
    assert factory.options_model is Options and factory.__name__ == "factory"
    with pytest.raises(
        OptionsError,
        match=r"factory: option 'inner.steps' = -1: Input should be greater than or "
        r"equal to 0",
    ):
        factory(inner={"steps": -1})
    with pytest.raises(OptionsError, match="option 'inner.step' = 1: not an option; expected one of: steps"):
        factory(inner={"step": 1})
    with pytest.raises(TypeError, match="expected keyword options or one Options"):
        factory(2.0)


def test_options_are_described_with_nested_ones_after_their_parent():
    docs = describe_options(Options)
    assert [(d.name, d.type, d.default, d.description) for d in docs] == [
        ("width", "float > 0", "1.0", "a width"),
        ("inner", "Inner", "(see below)", ""),
        ("inner.steps", "int >= 0", "3", "how many"),
    ]
