"""Build the API reference (``docs/api.md``) from the docstrings: ``python -m multipoint.cli.apidoc > docs/api.md``.

Lists, per public module, the module docstring and every public class (with its public methods and
properties) and function defined there, with signatures. A test checks that ``docs/api.md`` is up to date.
"""

from __future__ import annotations

import importlib
import inspect
import sys

# by layer, bottom to top (docs/architecture.md), each subpackage's docstring first
MODULES = (
    "multipoint.common",
    "multipoint.common.config",
    "multipoint.common.seeding",
    "multipoint.common.runtime",
    "multipoint.record",
    "multipoint.record.record_format",
    "multipoint.record.store",
    "multipoint.contract",
    "multipoint.contract.domain",
    "multipoint.contract.problem",
    "multipoint.contract.virtual",
    "multipoint.contract.query_interval",
    "multipoint.contract.options",
    "multipoint.contract.registry",
    "multipoint.model",
    "multipoint.model.observable",
    "multipoint.model.model_config",
    "multipoint.model.gp_fit",
    "multipoint.model.gp_state",
    "multipoint.model.structures",
    "multipoint.model.structures.base",
    "multipoint.model.structures.stationary",
    "multipoint.model.structures.polynomial",
    "multipoint.model.structures.features",
    "multipoint.model.samples",
    "multipoint.model.feasibility",
    "multipoint.optimiser",
    "multipoint.optimiser.acquisition",
    "multipoint.optimiser.steps",
    "multipoint.optimiser.loop",
    "multipoint.optimiser.bax",
    "multipoint.optimiser.diagnostics",
    "multipoint.optimiser.resuming",
    "multipoint.interop",
    "multipoint.interop.generator",
    "multipoint.interop.xopt",
    "multipoint.interop.badger",
    "multipoint.interop.libensemble",
    "multipoint.views",
    "multipoint.views.monitor",
    "multipoint.views.progress",
    "multipoint.views.report",
    "multipoint.cli",
    "multipoint.cli.exits",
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
        "Generated from the docstrings by `python -m multipoint.cli.apidoc > docs/api.md`; do not edit by hand.",
        "Shapes follow botorch: `n` joint points of dimension `d` are `(n, d)`, observables `(n, m)`; physical",
        "units at every public boundary.",
        "",
    ]
    return "\n".join(head) + "\n" + "\n".join(module_markdown(m) for m in MODULES).rstrip() + "\n"


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(build())
