"""The package's layout as the developer guide describes it: each module in a layer, imports
only down the layers (or within one), no import circle, no module over about 600 lines, and
no Rust file whose code (its test module aside) is over that."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "python" / "ilqg_rs"

#: From the bottom up: a module may import from its own layer and the ones below it.
LAYERS = (
    # the binding, and plain data in and out of files
    ("ilqg_rs._core", "ilqg_rs._json", "ilqg_rs._jsonl"),
    # what needs no run: the environment protocols, the statistics of a confirmation, the
    # NumPy reference of the core, the baselines, the study's tables
    ("ilqg_rs.environment", "ilqg_rs.confirm", "ilqg_rs.reference", "ilqg_rs.baselines", "ilqg_rs.tables"),
    # a run's results and its parts: plots, the history and its rows, rollouts, the Learner
    ("ilqg_rs.plot", "ilqg_rs.history", "ilqg_rs.trajectories", "ilqg_rs.learner"),
    # the environments: simulated, Gymnasium's, the real arm's client and its fake server
    ("ilqg_rs.envs", "ilqg_rs._gym_registration", "ilqg_rs.arm"),
    # the run log
    ("ilqg_rs.runlog",),
    # the learning loop, and what the command line prints of it
    ("ilqg_rs.loop", "ilqg_rs.console"),
    # the drivers of the loop: studies, the arm session, the pytest fixtures
    ("ilqg_rs.study", "ilqg_rs.arm.session", "ilqg_rs.pytest_plugin"),
    # the entry points
    ("ilqg_rs.cli", "ilqg_rs.__main__", "ilqg_rs"),
)

MAX_LINES = 600


def module_name(path: Path) -> str:
    parts = ("ilqg_rs", *path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts).removesuffix(".__init__")


MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}
#: The compiled binding, a module without a Python file.
BINDING = "ilqg_rs._core"


def layer(module: str) -> int:
    """The layer of ``module``: that of the longest listed name it is, or is inside."""
    best, found = -1, None
    for index, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, found = len(name), index
    if found is None:
        raise AssertionError(f"{module} is in no layer: place it in LAYERS (and in the developer guide)")
    return found


def imports(module: str, *, top_level_only: bool = False) -> set[str]:
    """The package's modules ``module`` imports (``from P import M`` of a submodule ``M``
    imports ``P.M``), in functions too unless ``top_level_only``."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.split(".")[0] == "ilqg_rs")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                package = package[: len(package) - node.level + 1]
                base = ".".join([*package, node.module] if node.module else package)
            else:
                base = node.module or ""
            if base.split(".")[0] != "ilqg_rs":
                continue
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                found.add(submodule if submodule in MODULES or submodule == BINDING else base)
    found.discard(module)
    return found


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_run_down_the_layers(module):
    upward = [target for target in sorted(imports(module)) if layer(target) > layer(module)]
    assert not upward, f"{module} (layer {layer(module)}) imports from above: {upward}"


def test_no_import_circle():
    graph = {module: imports(module, top_level_only=True) & set(MODULES) for module in MODULES}
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        if module in path:
            circle = (*path[path.index(module) :], module)
            raise AssertionError("import circle: " + " -> ".join(circle))
        if module in done:
            return
        for target in sorted(graph[module]):
            visit(target, (*path, module))
        done.add(module)

    for module in sorted(graph):
        visit(module, ())


def test_the_layers_see_the_binding_only_from_the_bottom():
    """A check of the checker: the binding is the lowest layer, the package the highest."""
    assert layer("ilqg_rs._core") == 0 and layer("ilqg_rs") == len(LAYERS) - 1
    assert layer("ilqg_rs.arm.session") > layer("ilqg_rs.loop") > layer("ilqg_rs.runlog") > layer("ilqg_rs.arm")


@pytest.mark.parametrize("module", sorted(MODULES))
def test_python_modules_stay_small(module):
    lines = MODULES[module].read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_LINES, f"{module} has {lines} lines (at most {MAX_LINES}): split it by topic"


RUST_FILES = sorted((ROOT / "src").rglob("*.rs"))


@pytest.mark.parametrize("path", RUST_FILES, ids=[str(p.relative_to(ROOT)) for p in RUST_FILES])
def test_rust_files_stay_small(path):
    text = path.read_text(encoding="utf-8")
    code = re.split(r"^#\[cfg\(test\)\]", text, maxsplit=1, flags=re.MULTILINE)[0]
    lines = code.count("\n")
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)} has {lines} lines of code (at most {MAX_LINES})"


def rust_module(path: Path) -> str:
    parts = path.relative_to(ROOT / "src").with_suffix("").parts
    parts = parts[:-1] if parts[-1] == "mod" else parts
    return "::".join(parts) if parts != ("lib",) else ""


RUST_MODULES = {rust_module(path) for path in RUST_FILES}


def rust_uses(path: Path) -> set[str]:
    """The crate's modules a Rust file's code (its tests aside) uses, each named down to the
    first module below the file's own parent or the crate (``use super::config::Config`` in
    ``learner/line_search.rs`` uses ``learner::config``)."""
    module = rust_module(path)
    parent = module.rsplit("::", 1)[0] if "::" in module else ""
    code = re.split(r"^#\[cfg\(test\)\]", path.read_text(encoding="utf-8"), maxsplit=1, flags=re.MULTILINE)[0]
    code = re.sub(r"//[^\n]*", "", code)  # comments and docs name modules they do not use
    found: set[str] = set()
    # Every path into the crate: in use declarations (grouped too) and written inline.
    for head, rest in re.findall(r"\b(crate|super)::((?:\{[^}]*\}|[^;\s(]+))", code):
        base = "" if head == "crate" else parent
        for first in re.findall(r"(?:^|[{,]\s*)([a-z_][a-z0-9_]*)", rest):
            target = f"{base}::{first}" if base else first
            if target in RUST_MODULES and target != module:
                found.add(target)
    return found


def test_rust_modules_use_each_other_without_a_circle():
    """Among the crate's top-level modules, and among the siblings of each directory module
    (a parent's own file aside, whose children use its types), uses form no circle."""
    graph: dict[str, set[str]] = {}
    for path in RUST_FILES:
        module = rust_module(path)
        if not module or path.name == "tests.rs":
            continue
        for target in rust_uses(path):
            # Compare at the level where both sit: the first segment where they part.
            a, b = module.split("::"), target.split("::")
            common = 0
            while common < min(len(a), len(b)) and a[common] == b[common]:
                common += 1
            if common == len(a) or common == len(b):
                continue  # a module and its parent or child
            source, sink = "::".join(a[: common + 1]), "::".join(b[: common + 1])
            graph.setdefault(source, set()).add(sink)
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        if module in path:
            raise AssertionError("use circle: " + " -> ".join((*path[path.index(module) :], module)))
        if module in done:
            return
        for target in sorted(graph.get(module, ())):
            visit(target, (*path, module))
        done.add(module)

    for module in sorted(graph):
        visit(module, ())
    assert "learner::line_search" in graph and "learner" in graph  # the checker saw the crate
