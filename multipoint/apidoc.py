"""Build the API reference (``docs/api.md``) from the docstrings: ``python -m multipoint.apidoc > docs/api.md``.

Lists, per public module, the module docstring and every public class (with its public methods and
properties) and function defined there, with signatures. A test checks that ``docs/api.md`` is up to date.
"""

from __future__ import annotations

import importlib
import inspect
import sys

MODULES = (
    "multipoint.domain",
    "multipoint.problem",
    "multipoint.query_interval",
    "multipoint.virtual",
    "multipoint.model",
    "multipoint.model_config",
    "multipoint.gp_fit",
    "multipoint.gp_state",
    "multipoint.structures",
    "multipoint.structures.base",
    "multipoint.structures.stationary",
    "multipoint.structures.polynomial",
    "multipoint.structures.features",
    "multipoint.samples",
    "multipoint.feasibility",
    "multipoint.acquisition",
    "multipoint.bax",
    "multipoint.loop",
    "multipoint.record_format",
    "multipoint.store",
    "multipoint.resuming",
    "multipoint.exits",
    "multipoint.registry",
    "multipoint.diagnostics",
    "multipoint.monitor",
    "multipoint.report",
    "multipoint.progress",
    "multipoint.steps",
    "multipoint.runtime",
    "multipoint.options",
    "multipoint.config",
    "multipoint.seeding",
    "multipoint.generator",
)


def _doc(obj) -> str:
    return inspect.cleandoc(obj.__doc__) if obj.__doc__ else ""


def _signature(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return "(...)"


def _members(cls) -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for name, member in cls.__dict__.items():
        if name.startswith("_") or not (
            inspect.isfunction(member) or isinstance(member, (property, classmethod, staticmethod))
        ):
            continue
        out.append((name, member))
    return out


def module_markdown(modname: str) -> str:
    mod = importlib.import_module(modname)
    lines = [f"## `{modname}`", "", _doc(mod), ""]
    for name, obj in vars(mod).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != modname:
            continue
        if inspect.isclass(obj):
            lines += [f"### class `{name}{_signature(obj)}`", "", _doc(obj), ""]
            for mname, member in _members(obj):
                if isinstance(member, property):
                    lines += [f"- property `{mname}`: {_doc(member).splitlines()[0] if _doc(member) else ''}"]
                else:
                    fn = member.__func__ if isinstance(member, (classmethod, staticmethod)) else member
                    first = _doc(fn).split("\n\n")[0].replace("\n", " ")
                    lines += [f"- `{mname}{_signature(fn)}`: {first}"]
            lines.append("")
        elif inspect.isfunction(obj):
            lines += [f"### `{name}{_signature(obj)}`", "", _doc(obj), ""]
    return "\n".join(lines)


def build() -> str:
    """The whole reference as markdown."""
    head = [
        "# API reference",
        "",
        "Generated from the docstrings by `python -m multipoint.apidoc > docs/api.md`; do not edit by hand.",
        "Shapes follow botorch: `n` joint points of dimension `d` are `(n, d)`, observables `(n, m)`; physical",
        "units at every public boundary.",
        "",
    ]
    return "\n".join(head) + "\n" + "\n".join(module_markdown(m) for m in MODULES).rstrip() + "\n"


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(build())
