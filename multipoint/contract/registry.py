"""Problem discovery through entry points.

Any installed distribution can provide problems: in its ``pyproject.toml``,

    [project.entry-points."multipoint.problems"]
    my-problem = "my_package.module:make_problem"

where ``make_problem`` returns a :class:`~multipoint.contract.problem.MultipointProblem`, ideally declaring its options
with :func:`multipoint.contract.options.problem_factory` (a problem class registered as it is works too). The bundled
plugins register the same way; ``multipoint problems`` lists them all, ``multipoint problems NAME`` one
problem's options.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any, Callable, Mapping

from pydantic import BaseModel

from multipoint.contract.options import call_factory, options_model, recorded_options
from multipoint.contract.problem import MultipointProblem

PROBLEM_GROUP = "multipoint.problems"
COMMAND_GROUP = "multipoint.commands"


class UnknownProblemError(LookupError):
    """No installed entry point provides the requested problem name."""


def available_problems() -> dict[str, EntryPoint]:
    """Installed problem factories by name."""
    return {ep.name: ep for ep in entry_points(group=PROBLEM_GROUP)}


def problem_entry_point(name: str) -> EntryPoint:
    """The entry point of problem ``name``; :class:`UnknownProblemError` naming the installed ones if none."""
    problems = available_problems()
    if name not in problems:
        known = ", ".join(sorted(problems)) or "none"
        raise UnknownProblemError(f"problem {name!r} is not installed; installed problems: {known}")
    return problems[name]


def load_factory(name: str) -> Callable:
    """The factory (a function or a problem class) registered as problem ``name``."""
    return problem_entry_point(name).load()


def problem_options(name: str) -> type[BaseModel] | None:
    """The options model of problem ``name`` (see :func:`multipoint.contract.options.options_model`); ``None``: its
    factory takes ``**kwargs``, so its options are not checked before it runs."""
    return options_model(load_factory(name))


def validate_problem_options(name: str, options: Mapping[str, Any]) -> dict:
    """``options`` of problem ``name``, validated, as the run record keeps them (JSON-ready; with a declared
    model every option, defaults included). Raises :class:`~multipoint.contract.options.OptionsError` naming the bad
    option, its value and what was expected, before anything is built."""
    return recorded_options(load_factory(name), options, f"problem {name!r}")


def make_problem(name: str, **options) -> MultipointProblem:
    """Build the registered problem ``name`` with factory ``options``, validated first.

    Raises :class:`UnknownProblemError` naming the installed problems if ``name`` is not one of them,
    :class:`~multipoint.contract.options.OptionsError` (a ``ValueError``) for a bad option, before the factory runs
    (so a machine is not connected to), and ``TypeError`` if the factory does not return a
    :class:`MultipointProblem`.
    """
    ep = problem_entry_point(name)
    factory = ep.load()
    recorded = recorded_options(factory, options, f"problem {name!r}")
    problem = call_factory(factory, options, f"problem {name!r}")
    if not isinstance(problem, MultipointProblem):
        raise TypeError(
            f"problem {name!r}: factory {ep.value} returned {type(problem).__name__}, "
            "expected a multipoint.MultipointProblem"
        )
    try:  # what a run record keeps, so that the problem can be rebuilt from it (see registration)
        setattr(problem, _REGISTRATION, Registration(name, recorded))
    except AttributeError:  # a problem that takes no attributes (__slots__): recorded as not registered
        pass
    return problem


@dataclass(frozen=True)
class Registration:
    """How :func:`make_problem` built a problem: its registered ``name`` and its ``options`` as a run record keeps
    them (validated, JSON-ready; with a declared model every option, defaults included)."""

    name: str
    options: dict

    def describe(self) -> dict:
        """JSON-ready, for the run loop's sinks (``run.json``'s ``problem_name`` and ``problem_options``)."""
        return dict(name=self.name, options=dict(self.options))


_REGISTRATION = "_multipoint_registration"


def registration(problem: MultipointProblem) -> Registration | None:
    """How ``problem`` was built by :func:`make_problem` (``None``: it was built otherwise, so a run record cannot
    rebuild it: ``multipoint.resume`` then needs the problem passed in)."""
    found = getattr(problem, _REGISTRATION, None)
    return found if isinstance(found, Registration) else None


def plugin_commands() -> list[EntryPoint]:
    """Entry points that add subcommands to the ``multipoint`` command line."""
    return sorted(entry_points(group=COMMAND_GROUP), key=lambda ep: ep.name)
