"""Problem discovery through entry points.

Any installed distribution can provide problems: in its ``pyproject.toml``,

    [project.entry-points."multipoint.problems"]
    my-problem = "my_package.module:make_problem"

where ``make_problem(**options)`` returns a :class:`~multipoint.problem.MultipointProblem`. The bundled
plugins register the same way; ``multipoint problems`` lists them all.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points

from .problem import MultipointProblem

PROBLEM_GROUP = "multipoint.problems"
COMMAND_GROUP = "multipoint.commands"


class UnknownProblemError(LookupError):
    """No installed entry point provides the requested problem name."""


def available_problems() -> dict[str, EntryPoint]:
    """Installed problem factories by name."""
    return {ep.name: ep for ep in entry_points(group=PROBLEM_GROUP)}


def make_problem(name: str, **options) -> MultipointProblem:
    """Build the registered problem ``name`` with factory ``options``.

    Raises :class:`UnknownProblemError` naming the installed problems if ``name`` is not one of them, and
    ``TypeError`` if the factory does not return a :class:`MultipointProblem`.
    """
    problems = available_problems()
    if name not in problems:
        known = ", ".join(sorted(problems)) or "none"
        raise UnknownProblemError(f"problem {name!r} is not installed; installed problems: {known}")
    factory = problems[name].load()
    problem = factory(**options)
    if not isinstance(problem, MultipointProblem):
        raise TypeError(f"problem {name!r}: factory {problems[name].value} returned {type(problem).__name__}, "
                        "expected a multipoint.MultipointProblem")
    return problem


def plugin_commands() -> list[EntryPoint]:
    """Entry points that add subcommands to the ``multipoint`` command line."""
    return sorted(entry_points(group=COMMAND_GROUP), key=lambda ep: ep.name)
