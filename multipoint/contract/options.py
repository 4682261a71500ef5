"""Typed options of a problem factory, validated before anything is built, connected or measured.

What ``-o KEY=VALUE``, a config file's ``problem:`` section, ``multipoint resume`` (the options in
``run.json``) and the benchmarks give a problem all go through the factory's options model, a
:class:`~multipoint.common.config.StrictConfig`. A factory declares it with :func:`problem_factory`::

    class ParabolaOptions(StrictConfig):
        noise_std: float = Field(0.02, ge=0, description="additive Gaussian noise on the size")
        seed: int = Field(0, description="seed of the simulated measurement noise")

    @problem_factory(ParabolaOptions)
    def make_problem(options: ParabolaOptions) -> ToyParabola:
        return ToyParabola(options.noise_std, options.seed)

The decorated factory takes keyword options (``make_problem(noise_std=0.1)``, validated) or one options
object. A factory without a declared model, such as a problem class registered as it is, gets one from its
signature (each parameter with its annotation and default; a class with no parameters takes no options); one
that takes ``**kwargs`` cannot be checked and gets its options as they are. Nested models (a
``MinimiserConfig`` field, say) are built from dicts. A bad option is an :class:`OptionsError` that names the
option, the value and what was expected.
"""

from __future__ import annotations

import functools
import inspect
import typing
from dataclasses import dataclass
from typing import Any, Callable, Mapping, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError, create_model

from multipoint.common.config import StrictConfig

F = TypeVar("F", bound=Callable)


class OptionsError(ValueError):
    """Options a problem factory refused; the message names each bad option, its value and what was expected."""


@typing.runtime_checkable
class DeclaredFactory(typing.Protocol):
    """A problem factory that declares its options model: what :func:`problem_factory` returns (the decorated
    function, with the model as its ``options_model`` attribute)."""

    options_model: type[StrictConfig]

    def __call__(self, *args: Any, **kwargs: Any) -> Any: ...


def problem_factory(options: type[StrictConfig]) -> Callable[[F], F]:
    """Declare ``options`` (a :class:`~multipoint.common.config.StrictConfig` subclass) as the options of the factory
    it decorates, a function ``factory(options) -> MultipointProblem``.

    The decorated factory accepts keyword options, validated into ``options`` first, or one instance of it.
    """
    if not (isinstance(options, type) and issubclass(options, BaseModel)):
        raise TypeError(f"problem_factory({options!r}): expected a pydantic model class (a StrictConfig)")

    def declare(fn: F) -> F:
        @functools.wraps(fn)
        def factory(*args, **kwargs):
            if len(args) == 1 and not kwargs and isinstance(args[0], options):
                return fn(args[0])
            if args:
                raise TypeError(
                    f"{fn.__name__}: expected keyword options or one {options.__name__}, got "
                    f"{len(args)} positional argument(s)"
                )
            return fn(validate(options, kwargs, fn.__name__))

        declared = typing.cast(DeclaredFactory, factory)  # a function given the attribute the protocol declares
        declared.options_model = options
        return typing.cast(F, declared)

    return declare


def options_model(factory: Callable) -> type[BaseModel] | None:
    """The options model of ``factory``: the declared one, else one made from its signature; ``None`` if the
    factory takes ``**kwargs`` or ``*args`` (its options cannot be checked)."""
    declared = factory.options_model if isinstance(factory, DeclaredFactory) else None  # set by problem_factory
    if declared is not None:
        return declared
    return _model_from_signature(factory)


def validate(model: type[BaseModel], options: Mapping[str, Any], where: str) -> BaseModel:
    """``options`` validated into ``model``; :class:`OptionsError` naming every bad option otherwise.

    ``where`` names the owner in the message (a problem or factory name).
    """
    if not isinstance(options, Mapping):
        raise OptionsError(f"{where} options: {options!r}, expected a mapping of option names to values")
    try:
        return model.model_validate(dict(options))
    except ValidationError as exc:
        raise OptionsError(describe_errors(exc, where, model)) from None


def describe_errors(exc: ValidationError, where: str, model: type[BaseModel] | None = None) -> str:
    """One line per error of ``exc``: ``option 'minimiser.n_candidates' = -5: Input should be ...``."""
    lines = []
    for err in exc.errors():
        name = ".".join(str(part) for part in err["loc"]) or "(options)"
        if err["type"] == "extra_forbidden":
            known = _known_names(model, err["loc"][:-1]) if model is not None else None
            expected = (
                f"not an option; expected one of: {', '.join(known)}"
                if known
                else "not an option (there are none)"
                if known == []
                else "not an option"
            )
            lines.append(f"option {name!r} = {err['input']!r}: {expected}")
        elif err["type"] == "missing":
            lines.append(f"option {name!r}: required, not given")
        else:
            lines.append(f"option {name!r} = {err['input']!r}: {err['msg']}")
    return f"{where}: " + "; ".join(lines)


def _known_names(model: type[BaseModel], loc: tuple) -> list[str] | None:
    """The option names of ``model`` at the nested location ``loc`` (``()``: the top level), ``None`` if unknown."""
    for part in loc:
        field = model.model_fields.get(str(part))
        nested = _nested_model(field.annotation) if field is not None else None
        if nested is None:
            return None
        model = nested
    return list(model.model_fields)


def _nested_model(annotation) -> type[BaseModel] | None:
    """The pydantic model inside ``annotation`` (``Model`` or ``Model | None``), or ``None``."""
    candidates = [annotation, *typing.get_args(annotation)]
    for a in candidates:
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a
    return None


def call_factory(factory: Callable, options: Mapping[str, Any], where: str):
    """Validate ``options`` for ``factory`` (:func:`options_model`) and call it; :class:`OptionsError` first if
    they are bad, so that nothing is built, connected or measured with bad options."""
    model = options_model(factory)
    if model is None:
        return factory(**options)
    validated = validate(model, options, where)
    if isinstance(factory, DeclaredFactory) and factory.options_model is model:
        return factory(validated)
    return factory(**{k: getattr(validated, k) for k in validated.model_fields_set})


def recorded_options(factory: Callable, options: Mapping[str, Any], where: str) -> dict:
    """The JSON-ready options a run record keeps: every option of a declared model with its value (defaults
    included, so a resumed run is built as the first one was even if a default changes), else the options as
    given. Raises :class:`OptionsError` for bad options."""
    model = options_model(factory)
    if model is None:
        return dict(options)
    validated = validate(model, options, where)
    if isinstance(factory, DeclaredFactory) and factory.options_model is model:
        return validated.model_dump(mode="json")
    return validated.model_dump(mode="json", include=validated.model_fields_set)


@dataclass(frozen=True)
class OptionDoc:
    """One option as ``multipoint problems NAME`` lists it: dotted name, type, default and description."""

    name: str
    type: str
    default: str
    description: str


def describe_options(model: type[BaseModel], prefix: str = "") -> list[OptionDoc]:
    """Every option of ``model``, nested models' options as ``parent.child`` after their parent."""
    out = []
    for name, field in model.model_fields.items():
        nested = _nested_model(field.annotation)
        default = field.get_default(call_default_factory=True)
        shown = (
            "required" if field.is_required() else ("(see below)" if isinstance(default, BaseModel) else repr(default))
        )
        description = field.description or ""
        if nested is not None and not description:
            description = inspect.cleandoc(nested.__doc__ or "").split("\n\n")[0].replace("\n", " ")
        out.append(OptionDoc(prefix + name, type_name(field.annotation) + _bounds(field.metadata), shown, description))
        if nested is not None:
            out.extend(describe_options(nested, prefix + name + "."))
    return out


_BOUNDS = (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<"))


def _bounds(metadata: list) -> str:
    """A field's numeric limits as ``" >= 1, <= 4"`` (empty if it has none)."""
    limits = [f"{sign} {getattr(m, attr)}" for m in metadata for attr, sign in _BOUNDS if hasattr(m, attr)]
    return f" {', '.join(limits)}" if limits else ""


def type_name(annotation) -> str:
    """A short readable name of a type annotation: ``int``, ``float | None``, ``'sigma' | 'sigma2'``."""
    if annotation is type(None):
        return "None"
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in args)
    if origin is typing.Union or type(annotation).__name__ == "UnionType":
        return " | ".join(type_name(a) for a in args)
    if origin is typing.Annotated:
        return type_name(args[0])
    if origin is not None:
        inner = ", ".join("..." if a is Ellipsis else type_name(a) for a in args)
        return f"{getattr(origin, '__name__', str(origin))}[{inner}]"
    return getattr(annotation, "__name__", str(annotation))


def _model_from_signature(factory: Callable) -> type[BaseModel] | None:
    """An options model with one field per parameter of ``factory`` (a function or a class), or ``None`` if it
    takes ``*args`` or ``**kwargs``."""
    target = factory.__init__ if inspect.isclass(factory) else factory
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return None
    try:
        hints = typing.get_type_hints(target)
    except Exception:  # noqa: BLE001 - an annotation that does not resolve: that parameter takes any value
        hints = {}
    fields: dict[str, Any] = {}  # (annotation, default) by name; Any: create_model's keywords take any of them
    for p in signature.parameters.values():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            return None
        default = ... if p.default is inspect.Parameter.empty else p.default
        fields[p.name] = (hints.get(p.name, Any), default)
    name = getattr(factory, "__name__", "factory")
    return create_model(f"{name}Options", __config__=ConfigDict(extra="forbid", arbitrary_types_allowed=True), **fields)
