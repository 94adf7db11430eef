"""Imports run one way (read from the source tree with ast, every import statement, wherever it sits).

Between the packages: ``export -> training -> runtime``, ``fusion -> runtime``, and the app
(``m3vsnet.cli``, ``m3vsnet.reconstruct``) on top of everything.  runtime and fusion never import
torch; training never imports export; runtime imports nothing of fusion, training or export.

Inside runtime, rooms depend downwards only::

    cli        -> everything
    synthetic  -> sources, layouts, formats, geometry
    engine     -> runs, layouts, formats, geometry
    runs       -> sources, formats
    sources    -> layouts, formats, geometry
    layouts    -> formats, geometry
    formats    -> geometry
    geometry   -> (nothing)

The top-level modules (``errors``, ``cache``) may be imported from any room.  No two modules import each
other, directly or through others (an import circle).  A failure names every offending ``file:line``.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: Source folder of each package (pyproject's package-dir).
PACKAGES = {"m3vsnet.runtime": REPO / "runtime", "m3vsnet.fusion": REPO / "fusion",
            "m3vsnet.training": REPO / "training", "m3vsnet.export": REPO / "export", "m3vsnet": REPO / "m3vsnet"}
#: The packages each package may import (besides itself and the root package ``m3vsnet``, which
#: holds only the version).
ALLOWED_PACKAGES = {
    "m3vsnet.runtime": set(),
    "m3vsnet.fusion": {"m3vsnet.runtime"},
    "m3vsnet.training": {"m3vsnet.runtime"},
    "m3vsnet.export": {"m3vsnet.training", "m3vsnet.runtime"},
    "m3vsnet": {"m3vsnet.runtime", "m3vsnet.fusion", "m3vsnet.training", "m3vsnet.export"},
}
#: Third-party packages a package never imports.
FORBIDDEN_THIRD_PARTY = {"m3vsnet.runtime": {"torch", "torchvision"}, "m3vsnet.fusion": {"torch", "torchvision"}}
#: Known backwards imports, ``(file relative to the repository, package)``: none.
KNOWN_EXCEPTIONS: set[tuple[str, str]] = set()

#: The rooms of runtime each room may import (besides itself and the top-level modules).
RUNTIME_ROOMS = {
    "geometry": set(),
    "formats": {"geometry"},
    "layouts": {"formats", "geometry"},
    "sources": {"layouts", "formats", "geometry"},
    "runs": {"sources", "formats"},
    "engine": {"runs", "layouts", "formats", "geometry"},
    "synthetic": {"sources", "layouts", "formats", "geometry"},
    "cli": {"synthetic", "engine", "runs", "sources", "layouts", "formats", "geometry"},
}
#: runtime's top-level modules, importable from every room; they import no room themselves.
RUNTIME_SHARED = {"errors", "cache"}
#: What runtime's own ``__init__`` (the public API) may import.
RUNTIME_API = {"engine", "geometry"}


def _package_of(module: str) -> str | None:
    """The project package a dotted module belongs to (the longest match), or None for a third party."""
    for package in sorted(PACKAGES, key=len, reverse=True):
        if module == package or module.startswith(package + "."):
            return package
    return None


def _imports(path: Path, package: str, folder: Path) -> list[tuple[int, str]]:
    """``(line, dotted module)`` of every import in a file; ``from a import b`` gives ``a.b`` (``b``
    may be a module), relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = [package, *path.relative_to(folder).parts[:-1]]  # the package the file is in
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(here[:len(here) - node.level + 1] if node.level > 1 else here)
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
    return found


def _runtime_room(module: str) -> str | None:
    """The room (``engine``, ...) or top-level module of runtime a dotted module is in; None for the package."""
    rest = module[len("m3vsnet.runtime"):].lstrip(".")
    return rest.split(".")[0] if rest else None


def _sources(package: str) -> list[Path]:
    folder = PACKAGES[package]
    files = sorted(folder.rglob("*.py"))
    if package == "m3vsnet":
        files = sorted(folder.glob("*.py"))
    return [f for f in files if "__pycache__" not in f.parts]


def _room_rules(path: Path, folder: Path) -> tuple[str, set[str]]:
    """The room of a runtime file (``engine``, or ``errors`` for a top-level module) and what it may import."""
    parts = path.relative_to(folder).parts
    room = parts[0] if len(parts) > 1 else path.stem
    if room == "__init__":
        return room, RUNTIME_API
    return room, RUNTIME_ROOMS.get(room, set())


def _shown(path: Path) -> str:
    return path.relative_to(REPO).as_posix() if path.is_relative_to(REPO) else str(path)


def _violations() -> list[str]:
    problems = []
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            where = _shown(path)
            room, may_import = _room_rules(path, folder) if package == "m3vsnet.runtime" else ("", set())
            for line, module in _imports(path, package, folder):
                target = _package_of(module)
                if target is None:
                    top = module.split(".")[0]
                    if top in FORBIDDEN_THIRD_PARTY.get(package, set()):
                        problems.append(f"{where}:{line}: {package} imports {top}")
                    continue
                if target == "m3vsnet" and package != "m3vsnet":
                    if module not in ("m3vsnet", "m3vsnet.__version__"):
                        problems.append(f"{where}:{line}: {package} imports the app ({module})")
                    continue
                if target != package and target not in ALLOWED_PACKAGES[package]:
                    if (where, target) not in KNOWN_EXCEPTIONS:
                        problems.append(f"{where}:{line}: {package} imports {target} ({module})")
                    continue
                if package == "m3vsnet.runtime" and target == package:
                    other = _runtime_room(module)
                    if other is None:
                        problems.append(f"{where}:{line}: runtime/{room} imports the m3vsnet.runtime package "
                                        "(its public API); import the module itself")
                    elif other == room or other in may_import:
                        continue
                    elif other in RUNTIME_SHARED and room not in RUNTIME_SHARED:
                        continue
                    else:
                        problems.append(f"{where}:{line}: runtime/{room} imports runtime/{other} ({module})")
    return problems


def test_imports_run_the_documented_way():
    problems = _violations()
    assert not problems, "imports against the documented direction:\n" + "\n".join(problems)


def test_every_runtime_room_is_listed():
    """A new room of runtime/ gets its place in RUNTIME_ROOMS (else nothing checks its imports)."""
    folder = PACKAGES["m3vsnet.runtime"]
    rooms = {p.parent.name for p in folder.glob("*/__init__.py")}
    assert rooms == set(RUNTIME_ROOMS), f"rooms {sorted(rooms ^ set(RUNTIME_ROOMS))} are not in RUNTIME_ROOMS"
    top = {p.stem for p in folder.glob("*.py")} - {"__init__"}
    assert top <= RUNTIME_SHARED, f"runtime's top-level modules {sorted(top - RUNTIME_SHARED)} are not listed"


def test_the_checker_catches_a_backwards_import(tmp_path, monkeypatch):
    """The check itself works: a formats module importing the engine is reported with its file:line."""
    fake = tmp_path / "runtime"
    (fake / "formats").mkdir(parents=True)
    (fake / "formats" / "__init__.py").write_text("")
    (fake / "formats" / "bad.py").write_text("import numpy\n\nfrom m3vsnet.runtime.engine.model import DepthModel\n")
    (fake / "errors.py").write_text("")
    monkeypatch.setitem(PACKAGES, "m3vsnet.runtime", fake)
    for package in ("m3vsnet.fusion", "m3vsnet.training", "m3vsnet.export", "m3vsnet"):
        monkeypatch.setitem(PACKAGES, package, tmp_path / "absent")
    problems = _violations()
    assert len(problems) == 1 and "formats/bad.py:3:" in problems[0] and "runtime/engine" in problems[0]


# --- import circles -----------------------------------------------------------------------------------
def _module_name(path: Path, package: str, folder: Path) -> str:
    parts = [package, *path.relative_to(folder).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> tuple[dict[str, set[str]], dict[str, Path]]:
    """Module -> the project modules it imports (``from a import b`` counts as ``a.b`` where ``a.b`` is a
    module, else as ``a``), and each module's file."""
    files = {}
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            files[_module_name(path, package, folder)] = path
    graph: dict[str, set[str]] = {name: set() for name in files}
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            name = _module_name(path, package, folder)
            for _, module in _imports(path, package, folder):
                while module and module not in files:
                    module = module.rpartition(".")[0]
                if module and module != name and not name.startswith(module + "."):  # a package's own modules
                    graph[name].add(module)
    return graph, files


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of a graph: its strongly connected components of more than one module
    (Tarjan's algorithm, iteratively)."""
    index, low, on_stack, stack, found, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = counter[0]
                counter[0] += 1
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph.get(child, ())))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


def test_no_import_circles():
    """No module imports another that imports it back, directly or through others (wherever the import
    sits: an import inside a function to dodge a circle is a circle all the same)."""
    graph, files = _import_graph()
    circles = _circles(graph)
    shown = ["  " + " <-> ".join(_shown(files[m]) for m in circle) for circle in circles]
    assert not circles, "import circles:\n" + "\n".join(shown)


def test_the_checker_catches_an_import_circle(tmp_path, monkeypatch):
    """The circle check itself works: two app modules importing each other, one inside a function."""
    app = tmp_path / "m3vsnet"
    app.mkdir()
    (app / "__init__.py").write_text("")
    (app / "one.py").write_text("from m3vsnet.two import helper\n")
    (app / "two.py").write_text("def helper():\n    from m3vsnet import one\n    return one\n")
    (app / "three.py").write_text("from m3vsnet.two import helper\n")
    monkeypatch.setitem(PACKAGES, "m3vsnet", app)
    for package in ("m3vsnet.runtime", "m3vsnet.fusion", "m3vsnet.training", "m3vsnet.export"):
        monkeypatch.setitem(PACKAGES, package, tmp_path / "absent")
    graph, _ = _import_graph()
    assert _circles(graph) == [["m3vsnet.one", "m3vsnet.two"]]
