"""The core's layers: each subpackage imports only the ones below it, and no module imports itself through others."""

import ast
from pathlib import Path

import torch

CORE = Path(__file__).resolve().parents[2] / "multipoint"

# bottom to top, as multipoint/__init__.py and docs/architecture.md list them (two entries on one floor may not
# import each other)
LAYERS = [{"common"}, {"record"}, {"contract"}, {"model", "baselines"}, {"optimiser"}, {"interop", "views"}, {"cli"}]
FLOOR = {package: floor for floor, packages in enumerate(LAYERS) for package in packages}


def _module_name(path: Path) -> str:
    parts = path.relative_to(CORE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_nodes(tree: ast.Module) -> set[int]:
    """ids of the nodes under ``if TYPE_CHECKING:`` (imports for annotations only)."""
    return {
        id(n)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
        for stmt in block.body
        for n in ast.walk(stmt)
    }


def _imports(path: Path, annotations: bool = True) -> set[str]:
    """``multipoint`` modules that ``path`` imports anywhere (module level, inside functions, and, unless
    ``annotations`` is false, under TYPE_CHECKING)."""
    out = set()
    tree = ast.parse(path.read_text())
    skip = set() if annotations else _type_checking_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("multipoint."):
            assert node.level == 0, f"{path}: relative import; the core imports by absolute names"
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("multipoint."))
    return out


def _modules(annotations: bool = True) -> dict[str, set[str]]:
    return {_module_name(p): _imports(p, annotations) for p in CORE.rglob("*.py") if p.parent != CORE}


def _package(module: str) -> str:
    return module.split(".")[1]


def test_every_subpackage_is_on_a_floor():
    assert {p.name for p in CORE.iterdir() if (p / "__init__.py").exists()} == set(FLOOR)


def test_each_layer_imports_only_the_layers_below_it():
    climbs = [
        f"{module} -> {dep}"
        for module, deps in _modules().items()
        for dep in deps
        if _package(dep) != _package(module) and FLOOR[_package(dep)] >= FLOOR[_package(module)]
    ]
    assert not climbs, climbs


def test_each_layers_docstring_names_what_it_may_import():
    for package, floor in FLOOR.items():
        doc = ast.get_docstring(ast.parse((CORE / package / "__init__.py").read_text())) or ""
        assert "Imports:" in doc, package
        named = set(__import__("re").findall(r"multipoint\.(\w+)", doc.split("Imports:", 1)[1]))
        assert all(FLOOR[n] < floor for n in named if n in FLOOR), (package, named)


def test_no_core_module_imports_itself_through_others():
    # at run time; for annotations, the measurement structures name the GP state and the model settings they
    # serve (within multipoint.model, under TYPE_CHECKING), and the layers test above still holds for those
    graph = _modules(annotations=False)
    graph = {m: {d for d in deps if d in graph} for m, deps in graph.items()}
    circles = set()

    def visit(module, path):
        for dep in graph[module]:
            if dep in path:
                circles.add(" -> ".join(path[path.index(dep) :] + [dep]))
            else:
                visit(dep, path + [dep])

    for module in graph:
        visit(module, [module])
    assert not circles, sorted(circles)


def test_the_run_loop_imports_no_solver():
    assert "multipoint.optimiser.bax" not in _imports(CORE / "optimiser" / "loop.py")


def test_the_names_a_user_needs_import_from_the_package():
    import multipoint

    for name in [
        "MultipointBAX",
        "BAXConfig",
        "make_problem",
        "RunRecord",
        "RerunMonitor",
        "resume",
        "MultipointProblem",
        "JointDomain",
        "ScanObjective",
        "VirtualObjective",
    ]:
        assert name in multipoint.__all__ and getattr(multipoint, name) is not None, name


class RandomSearch:
    """A solver that is not Multipoint-BAX: uniform random points, the best measurement as its estimate."""

    def __init__(self, domain, m: int, seed: int):
        self.domain, self.generator, self.seed_ = domain, torch.Generator().manual_seed(seed), seed
        self.X, self.Y = torch.empty(0, domain.d, dtype=torch.float64), torch.empty(0, m, dtype=torch.float64)
        self.reasons, self.last_step = [], None

    @property
    def n_observations(self):
        return self.X.shape[0]

    @property
    def seed(self):
        return self.seed_

    def describe(self):
        return {"solver": "random search", "seed": self.seed_}

    def suggest(self):
        from multipoint.optimiser.steps import StepInfo

        x = self.domain.random(1, generator=self.generator)
        self.last_step = StepInfo(self.n_observations, x, "initial")
        return x

    def observe(self, points, values, reasons=None):
        self.X, self.Y = torch.cat([self.X, points]), torch.cat([self.Y, values])
        self.reasons.extend(reasons or [None] * points.shape[0])

    def estimate(self):
        return None

    def checkpoint(self):
        return None


def test_the_run_loop_drives_any_solver_with_the_protocols_members(tmp_path):
    from multipoint.contract.registry import make_problem
    from multipoint.optimiser.loop import run_loop
    from multipoint.record.store import RunRecord, read_jsonl

    problem = make_problem("toy-parabola", seed=1)
    result = run_loop(RandomSearch(problem.domain, 1, seed=4), problem, 3, sinks=[RunRecord(tmp_path)])
    assert result.X.shape == (3, 3) and result.estimate is None
    rows = read_jsonl(tmp_path / "measurements.jsonl")
    assert [r["step"] for r in rows] == [0, 1, 2] and all(r["measurement_seed"] is not None for r in rows)
    assert '"solver": "random search"' in (tmp_path / "run.json").read_text()
