"""Shared test fixtures."""

import textwrap
from pathlib import Path

import pytest
import torch


@pytest.fixture
def one_thread():
    """Many small torch ops: one thread avoids oversubscribing a shared 2-core machine (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def write_distribution(where: Path, dist: str, package: str, source: str, problems: dict[str, str]) -> None:
    """An installed distribution ``dist`` in directory ``where`` (a dist-info beside the package): module
    ``package`` with ``source``, registering ``problems`` (name -> ``module:attribute``) as entry points. Put
    ``where`` on ``sys.path`` and the registry finds them, as it would a package installed with pip."""
    (where / package).mkdir(parents=True)
    (where / package / "__init__.py").write_text(textwrap.dedent(source))
    info = where / f"{dist.replace('-', '_')}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    lines = "".join(f"{name} = {target}\n" for name, target in problems.items())
    (info / "entry_points.txt").write_text("[multipoint.problems]\n" + lines)


@pytest.fixture
def distribution(tmp_path):
    """:func:`write_distribution` into ``tmp_path``; returns the directory to put on ``sys.path``."""

    def write(dist: str, package: str, source: str, problems: dict[str, str]) -> Path:
        write_distribution(tmp_path, dist, package, source, problems)
        return tmp_path

    return write


def pytest_collection_modifyitems(items):
    """Run the tests marked ``slow`` first (a stable sort: the rest keep their order).

    ``scripts/test.sh`` runs pytest-xdist with ``--dist loadgroup``, which deals the (ungrouped) tests to the
    workers one at a time, so the long tests start at once on different workers. (The default ``load``
    scheduling first sends each worker a chunk of consecutive tests, which would queue them on one.)
    """
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
