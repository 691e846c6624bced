"""Dependencies point one way (issue 12), and the package's folders are its layers (issue 24), lowest
first: core -> definition -> chains -> plots, supervision -> solving -> solvers (the backends) ->
export -> verification -> intercept (the paper's application) -> CLI.

Every import in the package, lazy ones inside functions included, is read from the source and must
go to a module of the same or a lower layer, with no cycle inside a layer. The one exception is the
registry's run-time lookup of the backends by name (``importlib.import_module("occtoolbox.solvers")``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import occtoolbox
import occtoolbox.problems
import occtoolbox.solvers

#: Lowest first: each folder of the package is one layer, and a module may import its own layer or
#: lower ones only. The few modules left at the top are the errors and version every layer uses,
#: and the interface.
LAYERS = [
    ("core", {"errors", "_version", "core"}),
    ("definition", {"definition", "problems"}),
    ("chains", {"chains"}),
    # pictures and Theorem 1's switching read arrays only: nothing of the solving layer
    ("plots", {"plots"}),
    ("supervision", {"supervision"}),
    ("solving", {"solving"}),
    ("solvers", {"solvers"}),
    ("export", {"export"}),
    ("verification", {"verification"}),
    ("application", {"intercept"}),
    ("interface", {"cli", "__main__", "warmup"}),
]
LAYER_OF = {name: i for i, (_, names) in enumerate(LAYERS) for name in names}
ALLOWED_DYNAMIC = {("solving.registry", "occtoolbox.solvers")}


def _sources() -> dict[str, Path]:
    """Module name (relative to occtoolbox) -> source file, for every module installed."""
    out = {}
    for package, prefix in ((occtoolbox, ""), (occtoolbox.solvers, "solvers.")):
        root = Path(package.__file__).parent
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = list(rel.parts)
            if parts[0] in ("solvers", "__pycache__") and prefix == "":
                continue  # an editable checkout keeps solvers/ beside, not inside, the package
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = prefix + ".".join(parts)
            if name:
                out[name.rstrip(".")] = path
    out["problems"] = Path(occtoolbox.problems.__file__)
    return out


def _top(name: str) -> str:
    """The layer key of a module name, its folder: 'solvers.mca_pi' -> 'solvers',
    'solving.segment' -> 'solving'; a module at the top is its own key ('errors', 'cli')."""
    return name.split(".")[0]


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported occtoolbox module, line) for every static import, and dynamic import_module calls."""
    tree = ast.parse(path.read_text(), str(path))
    is_package = path.name == "__init__.py"
    package = name.split(".") if is_package else name.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target] if node.module else [f"{target}.{a.name}".strip(".") for a in node.names]
            elif node.module and node.module.startswith("occtoolbox"):
                target = node.module.removeprefix("occtoolbox").lstrip(".")
                names = [target] if target else [a.name for a in node.names]
            else:
                continue
            found += [(n, node.lineno) for n in names if n]
        elif isinstance(node, ast.Import):
            found += [(a.name.removeprefix("occtoolbox").lstrip("."), node.lineno)
                      for a in node.names if a.name.startswith("occtoolbox.")]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)):
            found.append(("dynamic:" + node.args[0].value, node.lineno))
    return found


SOURCES = _sources()


def test_every_module_has_a_layer():
    missing = sorted({_top(n) for n in SOURCES} - set(LAYER_OF))
    assert not missing, f"modules without a layer in tests/test_architecture.py: {missing}"


@pytest.mark.parametrize("name", sorted(n for n in SOURCES if n))
def test_imports_point_down(name):
    layer = LAYER_OF[_top(name)]
    wrong = []
    for target, line in _imports(name, SOURCES[name]):
        if target.startswith("dynamic:"):
            if (name, target.removeprefix("dynamic:")) not in ALLOWED_DYNAMIC:
                wrong.append(f"line {line}: import_module({target[8:]!r})")
            continue
        key = _top(target)
        if key in LAYER_OF and LAYER_OF[key] > layer:
            wrong.append(f"line {line}: imports {target} ({LAYERS[LAYER_OF[key]][0]} layer) from the "
                         f"{LAYERS[layer][0]} layer")
    assert not wrong, f"occtoolbox.{name}: " + "; ".join(wrong)


def test_no_cycles():
    graph = {n: {t for t, _ in _imports(n, p) if not t.startswith("dynamic:")} for n, p in SOURCES.items()}
    # an import of a name inside a module ('chain.build_chain') is an import of that module
    resolve = {n: n for n in graph}

    def module(target):
        while target and target not in resolve:
            target = target.rpartition(".")[0]
        return target or None

    edges = {n: {m for t in ts if (m := module(t)) and m != n} for n, ts in graph.items()}
    done, stack = set(), []

    def visit(n):
        if n in stack:
            raise AssertionError("import cycle: " + " -> ".join([*stack[stack.index(n):], n]))
        if n in done:
            return
        stack.append(n)
        for m in sorted(edges[n]):
            if not (n == "" or m == ""):  # the package facade re-exports everything
                visit(m)
        stack.pop()
        done.add(n)

    for n in sorted(edges):
        visit(n)


def test_the_checker_sees_a_backward_import(tmp_path):
    """The walk above is not vacuous: a core module importing the CLI is caught."""
    bad = tmp_path / "problem.py"
    bad.write_text("def f():\n    from ..cli import main\n")
    targets = [t for t, _ in _imports("definition.problem", bad)]
    assert targets == ["cli"] and LAYER_OF[_top(targets[0])] > LAYER_OF["definition"]


@pytest.mark.parametrize("name", sorted(n for n in SOURCES if _top(n) != "solvers"))
def test_backends_are_reached_through_the_registry_only(name):
    """Outside solvers/, no module imports a backend or its helpers: they are found by name."""
    direct = [f"line {line}: {t}" for t, line in _imports(name, SOURCES[name]) if _top(t) == "solvers"]
    assert not direct, f"occtoolbox.{name} imports backends directly: {direct}"
