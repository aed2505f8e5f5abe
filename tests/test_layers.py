"""The package's layers have one direction, and no module imports itself round a cycle.

Every import of every module of fe_strategy is read with ``ast`` (those inside functions too, so a
late import cannot hide an upward dependency):

    base (errors, version) -> data -> model -> ocp -> study -> strategy -> report -> cli
                                                                        plots -> (base, data)
    the curated API (fe_strategy/__init__.py, fe_strategy/api.py) may use every layer; nothing uses it.

A module may import its own layer or any layer below; plots may import only the base and data layers
and each other (plots depend on result types, which are duck-typed, never on the code that makes them).
"""

from __future__ import annotations

import ast
from pathlib import Path

import fe_strategy

PACKAGE_DIR = Path(fe_strategy.__file__).resolve().parent
ORDER = ("base", "data", "model", "ocp", "study", "strategy", "report", "cli", "api")
BASE_MODULES = {"fe_strategy.errors", "fe_strategy.version"}
PLOTS_MAY_IMPORT = {"base", "data", "plots"}


def module_names() -> dict[str, Path]:
    """Every module of the package by dotted name (a package's __init__ by the package name)."""
    out = {}
    for path in PACKAGE_DIR.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def layer(module: str) -> str:
    if module in BASE_MODULES:
        return "base"
    if module in ("fe_strategy", "fe_strategy.api"):
        return "api"
    top = module.split(".")[1]
    if top in ("data", "model", "ocp", "study", "strategy", "report", "cli", "plots"):
        return top
    raise AssertionError(f"{module}: in no layer; put it in a layer folder or add it to this test")


def imports_of(module: str, path: Path, known: dict[str, Path]) -> list[tuple[str, int]]:
    """(imported fe_strategy module, line) for every import statement of the file, at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((sub if sub in known else base, node.lineno))
    return [(name, line) for name, line in found if name == "fe_strategy" or name.startswith("fe_strategy.")]


def graph() -> dict[str, list[tuple[str, int]]]:
    known = module_names()
    return {m: [(t, line) for t, line in imports_of(m, p, known) if t != m] for m, p in known.items()}


def test_every_import_goes_down_the_layers():
    bad = []
    for module, targets in graph().items():
        own = layer(module)
        for target, line in targets:
            theirs = layer(target)
            if own == "plots":
                ok = theirs in PLOTS_MAY_IMPORT
            elif theirs == "plots":
                ok = own in ("report", "cli", "api")
            else:
                ok = ORDER.index(theirs) <= ORDER.index(own) and (theirs != "api" or own == "api")
            if not ok:
                bad.append(f"{module}:{line} ({own}) imports {target} ({theirs})")
    assert not bad, "imports against the layer order:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    edges = {m: sorted({t for t, _ in ts}) for m, ts in graph().items()}
    # A package's __init__ re-exporting its submodules is the package's own face, not a cycle: a
    # submodule must then not import the package back.
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_walk_sees_imports_inside_functions(tmp_path):
    # The checker must not be blind to a late import (the way the old cycles hid).
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from fe_strategy.cli import main\n    return main\n")
    assert imports_of("fe_strategy.model.m", src, module_names()) == [("fe_strategy.cli", 2)]


def private_imports(module: str, path: Path, known: dict[str, Path]) -> list[tuple[str, str, int]]:
    """(fe_strategy module, ``_name`` imported from it, line) for every ``from ... import _name`` of the file
    (dunder names such as ``__version__`` are public)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        base = node.module or ""
        if node.level:
            anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join(anchor + ([base] if base else []))
        if base != "fe_strategy" and not base.startswith("fe_strategy."):
            continue
        found += [(base, alias.name, node.lineno) for alias in node.names
                  if alias.name.startswith("_") and not alias.name.startswith("__")]
    return found


# The study package (and what reads it) shares its file-reading helpers through public names
# (fe_strategy.study.reading), never through another module's private ones.  Elsewhere (cli, plots) the
# private imports are not checked yet.
CHECKED_PACKAGE = "fe_strategy.study"


def in_checked_package(module: str) -> bool:
    return module == CHECKED_PACKAGE or module.startswith(CHECKED_PACKAGE + ".")


def test_no_private_name_is_imported_into_or_out_of_the_study_package():
    known = module_names()
    bad = [f"{module}:{line} imports {name} from {target}"
           for module, path in known.items()
           for target, name, line in private_imports(module, path, known)
           if target != module and (in_checked_package(module) or in_checked_package(target))]
    assert not bad, "private names imported from another module (give them public names):\n" + "\n".join(bad)


def test_the_private_import_walk_sees_relative_and_late_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("from fe_strategy.version import __version__\nfrom .spec import CaseFields, _merge\n"
                   "def f():\n    from fe_strategy.study.spec import _ref\n    return _ref\n")
    assert private_imports("fe_strategy.study.m", src, module_names()) == [
        ("fe_strategy.study.spec", "_merge", 2), ("fe_strategy.study.spec", "_ref", 4)]
