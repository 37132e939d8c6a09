"""The layout is the architecture: one-way layers, read from every import.

Every ``import`` and ``from ... import`` in ``src/khop`` counts, at module
level, inside functions and under ``TYPE_CHECKING`` alike.  A module may
import its own layer and the layers below it (earlier in :data:`LAYERS`);
the one exception is a result's ``.plot()``/``.save()`` (python-control's
pattern), which may import the drawing, report and folder-writing layers
inside the method: each such import is listed in :data:`DELEGATIONS`.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "khop"

#: The layers, lowest first.  The package face (``khop/__init__``,
#: ``__main__``) sits above them all.
LAYERS = (
    "errors",
    "scenario",
    "network",
    "control",
    "stepping",
    "system",
    "results",
    "engines",
    "studies",
    "plotting",
    "report",
    "cli",
)

#: The top-level files that may exist: the package face, the error type and the system.
TOP_LEVEL = {"__init__.py", "__main__.py", "errors.py", "system.py"}

#: (importing module, function or method qualname, imported module): the
#: upward imports that a result's ``plot``/``save`` makes to delegate.
DELEGATIONS = {
    ("khop.results.result", "SimulationResult.plot", "khop.plotting"),
    ("khop.results.result", "SimulationResult.save", "khop.plotting"),
    ("khop.results.result", "SimulationResult.save", "khop.plotting.animation"),
    ("khop.results.result", "SimulationResult.save", "khop.report.run"),
    ("khop.studies.compare", "Comparison.plot", "khop.plotting"),
    ("khop.studies.compare", "Comparison.save", "khop.report.run"),
    ("khop.studies.compare", "Comparison.save.write", "khop.plotting"),
    ("khop.studies.dt", "DtStudy.plot", "khop.plotting"),
    ("khop.studies.dt", "DtStudy.save", "khop.plotting"),
    ("khop.studies.dt", "DtStudy.save", "khop.report.sweep"),
    ("khop.studies.sweeps", "RobustnessStudy.plot", "khop.plotting"),
    ("khop.studies.sweeps", "RobustnessStudy.save", "khop.plotting"),
    ("khop.studies.sweeps", "RobustnessStudy.save", "khop.report.sweep"),
}


def module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    """The rank of a khop module's layer; the package face ranks above every layer."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] == "__main__":
        return len(LAYERS)
    return LAYERS.index(parts[1])


class _Imports(ast.NodeVisitor):
    """Every khop import of one module, with the function or class it sits in."""

    def __init__(self, module: str, is_package: bool, known: set[str]):
        self.module, self.is_package, self.known = module, is_package, known
        self.scope: list[str] = []
        self.found: list[tuple[str, str, int]] = []  # (qualname, imported module, line)

    def _scoped(self, node):
        self.scope.append(node.name)
        self.generic_visit(node)
        self.scope.pop()

    visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = _scoped

    def _add(self, target: str, node) -> None:
        self.found.append((".".join(self.scope), target, node.lineno))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            if alias.name == "khop" or alias.name.startswith("khop."):
                self._add(alias.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:  # relative: resolve against this module's package
            base = self.module.split(".")
            if not self.is_package:
                base.pop()
            base = base[: len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if source != "khop" and not source.startswith("khop."):
            return
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            if sub in self.known:
                self._add(sub, node)  # `from khop.results import files`
            elif source == "khop" and alias.name == "__version__":
                self._add("khop.errors", node)  # the version is the package face's plain string
            else:
                self._add(source, node)


def khop_imports(package: Path = PACKAGE) -> list[tuple[str, str, str, int]]:
    """(importer, qualname, imported module, line) for every khop import under ``package``."""
    files = sorted(package.rglob("*.py"))
    known = {module_name(p, package) for p in files}
    out = []
    for path in files:
        module = module_name(path, package)
        visitor = _Imports(module, path.name == "__init__.py", known)
        visitor.visit(ast.parse(path.read_text(), str(path)))
        out += [(module, scope, target, line) for scope, target, line in visitor.found]
    return out


def upward_imports(package: Path = PACKAGE) -> list[str]:
    """Imports of a higher layer that are not listed delegations, as readable lines."""
    return [
        f"{module}:{line} ({scope or 'module level'}) imports {target}"
        for module, scope, target, line in khop_imports(package)
        if layer_of(target) > layer_of(module) and (module, scope, target) not in DELEGATIONS
    ]


def subpackage_pairs(package: Path = PACKAGE, *, with_delegations: bool) -> set[tuple[str, str]]:
    """Pairs of distinct layers (subpackages, system, errors): the first imports the second."""
    edges = set()
    for module, scope, target, _ in khop_imports(package):
        if not with_delegations and (module, scope, target) in DELEGATIONS:
            continue
        a, b = layer_of(module), layer_of(target)
        if a != b and a < len(LAYERS) and b < len(LAYERS):
            edges.add((LAYERS[a], LAYERS[b]))
    return edges


def test_every_module_sits_in_a_layer():
    assert {p.name for p in PACKAGE.glob("*.py")} <= TOP_LEVEL
    for path in PACKAGE.rglob("*.py"):
        module = module_name(path)
        parts = module.split(".")
        assert len(parts) == 1 or parts[1] in LAYERS or parts[1] == "__main__", module


def test_no_module_imports_a_layer_above_its_own():
    upward = upward_imports()
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_two_subpackages_import_each_other():
    # A delegation is the reverse of the drawing layer reading the result it
    # draws; it is the listed exception, not a second way in.
    edges = subpackage_pairs(with_delegations=False)
    mutual = sorted((a, b) for a, b in edges if (b, a) in edges and a < b)
    assert not mutual, f"these layers import each other: {mutual}"


def test_every_listed_delegation_is_a_plot_or_save_that_exists():
    found = {(m, s, t) for m, s, t, _ in khop_imports()}
    for entry in DELEGATIONS:
        assert entry in found, f"listed but not made: {entry}"
        assert entry[1].split(".")[1] in ("plot", "save"), entry  # a method, or a function in it


def test_the_check_fails_on_a_planted_upward_import(tmp_path):
    # The test above must be able to fail: a copy of the package with one
    # upward import planted, at module level and inside a function.
    import shutil

    copy = tmp_path / "khop"
    shutil.copytree(PACKAGE, copy)
    graph = copy / "network" / "graph.py"
    planted = "\n\ndef _planted():\n    from khop.results import files\n"
    graph.write_text(graph.read_text() + planted)
    stepping = copy / "stepping" / "__init__.py"
    stepping.write_text(stepping.read_text() + "\nimport khop.cli.main\n")
    upward = upward_imports(copy)
    assert any("khop.network.graph" in line and "khop.results.files" in line for line in upward)
    assert any("khop.stepping" in line and "khop.cli.main" in line for line in upward)
    assert ("network", "results") in subpackage_pairs(copy, with_delegations=False)


@pytest.mark.parametrize("code", [
    "import khop.scenario, khop.scenario.spec, khop.errors",
    "import khop; khop.builtin_scenario('paper'); khop.json_schema()",
    "import khop.cli.parser as p; p.build_parser()",
])
def test_the_scenario_layer_and_the_parser_import_nothing_numeric(code):
    check = (
        f"import sys; {code}; "
        "bad = sorted({'numpy', 'scipy', 'networkx', 'xarray', 'matplotlib'} & set(sys.modules)); "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", check], check=True)


#: The numeric stack, which the light commands must not import.
NUMERIC = ("numpy", "scipy", "networkx", "xarray", "matplotlib")


@pytest.mark.parametrize(
    "argv", [["--help"], ["schema"], ["example", "--list"], ["example", "paper"]]
)
def test_the_light_commands_start_without_the_numeric_stack(argv):
    # -X importtime names every module imported, on stderr, one a line:
    # "import time: self | cumulative | <indent>name".
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "khop", *argv],
        capture_output=True,
        text=True,
        check=True,
    )
    imported = [line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines()
                if line.startswith("import time:")]  # fmt: skip
    assert "khop.cli.main" in imported and proc.stdout  # the command ran, and was timed
    numeric = [name for name in imported if name.split(".")[0] in NUMERIC]
    assert not numeric, f"khop {' '.join(argv)} imports {numeric[:5]}"


#: The longest a module may grow before it is split along a seam.
MAX_MODULE_LINES = 450


def test_no_module_is_over_the_line_limit():
    long = {
        str(p.relative_to(PACKAGE)): n
        for p in PACKAGE.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"split these modules (over {MAX_MODULE_LINES} lines): {long}"
