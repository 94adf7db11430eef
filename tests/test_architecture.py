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

The top-level modules (``errors``, ``cache``, ``hashing``) may be imported from any room.  No two modules
import each other, directly or through others (an import circle).  Imports sit at the top of their module;
inside a function only an optional or slow package (``LAZY_THIRD_PARTY``) or a project module that imports
one at its top (worked out from the import graph).  A failure names every offending ``file:line``.
"""

from __future__ import annotations

import ast
import re
import tomllib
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
RUNTIME_SHARED = {"errors", "cache", "hashing"}
#: What runtime's own ``__init__`` (the public API) may import.
RUNTIME_API = {"engine", "geometry"}


def _package_of(module: str) -> str | None:
    """The project package a dotted module belongs to (the longest match), or None for a third party."""
    for package in sorted(PACKAGES, key=len, reverse=True):
        if module == package or module.startswith(package + "."):
            return package
    return None


def _import_statements(tree: ast.AST, inside: bool = False):
    """Every import statement of a tree, with whether it sits inside a function (runs when the function
    is called, not when the module is imported)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, inside
        yield from _import_statements(node, inside or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                         ast.Lambda)))


def _imports(path: Path, package: str, folder: Path, where: str = "anywhere") -> list[tuple[int, str]]:
    """``(line, dotted module)`` of every import in a file; ``from a import b`` gives ``a.b`` (``b``
    may be a module), relative imports resolved.  ``where``: ``"anywhere"``, ``"top"`` (the imports that
    run when the module is imported) or ``"functions"`` (those inside a function)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = [package, *path.relative_to(folder).parts[:-1]]  # the package the file is in
    found = []
    for node, inside in _import_statements(tree):
        if where != "anywhere" and inside != (where == "functions"):
            continue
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


def _import_graph(where: str = "anywhere") -> tuple[dict[str, set[str]], dict[str, Path]]:
    """Module -> the project modules it imports (``from a import b`` counts as ``a.b`` where ``a.b`` is a
    module, else as ``a``), and each module's file; ``where`` as for :func:`_imports`."""
    files = {}
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            files[_module_name(path, package, folder)] = path
    graph: dict[str, set[str]] = {name: set() for name in files}
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            name = _module_name(path, package, folder)
            for _, module in _imports(path, package, folder, where):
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


def _fake_app(tmp_path: Path, monkeypatch, modules: dict[str, str]) -> Path:
    """A made-up ``m3vsnet`` package of ``modules`` (file name -> source) in place of the project's packages."""
    app = tmp_path / "m3vsnet"
    app.mkdir()
    (app / "__init__.py").write_text("")
    for name, source in modules.items():
        (app / name).write_text(source)
    monkeypatch.setitem(PACKAGES, "m3vsnet", app)
    for package in ("m3vsnet.runtime", "m3vsnet.fusion", "m3vsnet.training", "m3vsnet.export"):
        monkeypatch.setitem(PACKAGES, package, tmp_path / "absent")
    return app


def test_the_checker_catches_an_import_circle(tmp_path, monkeypatch):
    """The circle check itself works: two app modules importing each other, one inside a function."""
    _fake_app(tmp_path, monkeypatch, {"one.py": "from m3vsnet.two import helper\n",
                                      "two.py": "def helper():\n    from m3vsnet import one\n    return one\n",
                                      "three.py": "from m3vsnet.two import helper\n"})
    graph, _ = _import_graph()
    assert _circles(graph) == [["m3vsnet.one", "m3vsnet.two"]]


# --- imports inside functions -------------------------------------------------------------------------
#: Third-party modules some commands do without, by the package that provides them (a module's longest
#: listed prefix counts).  Only these, and project modules that import them at their top, may be imported
#: inside a function; everything else is imported at the top of its module.
OPTIONAL_THIRD_PARTY = {
    # the extras (pyproject's optional-dependencies): the base install lacks them; onnxruntime's
    # quantisation tools need onnx, torch's TensorBoard writer needs tensorboard
    "torch": "torch", "torchvision": "torchvision", "torch.utils.tensorboard": "tensorboard",
    "onnx": "onnx", "onnxscript": "onnxscript", "onnxruntime.quantization": "onnx",
    "open3d": "open3d", "trimesh": "trimesh", "pycolmap": "pycolmap", "ray": "ray",
    # the engines, imported by the backend that runs a graph (OpenVINO is a requirement on x86-64 only):
    # fusion and the command line's option groups do without them
    "onnxruntime": "onnxruntime", "openvino": "openvino",
}
#: Requirements whose import takes a third of a second or more, imported by the functions that use them so
#: that the commands which do not (``m3vsnet fuse`` without outlier removal, ``info``, ``--help``) do not
#: pay for them: Numba (the cost volume's kernel; the NumPy path runs without it), SciPy's sparse matrices
#: (the cost volume's NumPy path) and spatial module (k-d trees, rotations; it loads the sparse matrices).
SLOW_REQUIREMENTS = {"numba": "numba", "scipy.sparse": "scipy.sparse", "scipy.spatial": "scipy.spatial"}
LAZY_THIRD_PARTY = OPTIONAL_THIRD_PARTY | SLOW_REQUIREMENTS


def _lazy_package(module: str) -> str | None:
    """The package of LAZY_THIRD_PARTY a third-party module needs, or None."""
    while module:
        if module in LAZY_THIRD_PARTY:
            return LAZY_THIRD_PARTY[module]
        module = module.rpartition(".")[0]
    return None


def _project_module(module: str, files: dict[str, Path]) -> str:
    """The project module a dotted name refers to (``a.b.name`` -> ``a.b``)."""
    while module and module not in files:
        module = module.rpartition(".")[0]
    return module


def _ancestors(module: str, files: dict[str, Path]) -> set[str]:
    """The project packages above a module (importing it runs their ``__init__`` first)."""
    parts = module.split(".")
    return {name for name in (".".join(parts[:i]) for i in range(1, len(parts))) if name in files}


def _lazy_dependencies() -> dict[str, set[str]]:
    """Module -> the packages of LAZY_THIRD_PARTY that importing it imports: by its own top-level imports or
    through the project modules (and their packages) it imports at the top."""
    top, files = _import_graph("top")
    needs: dict[str, set[str]] = {name: set() for name in files}
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            name = _module_name(path, package, folder)
            for _, module in _imports(path, package, folder, "top"):
                if _package_of(module) is None and _lazy_package(module) is not None:
                    needs[name].add(_lazy_package(module))
    imported = {name: top[name] | _ancestors(name, files) for name in files}
    changed = True
    while changed:  # the closure over the import graph (a package's __init__ may import its own modules)
        changed = False
        for name, others in imported.items():
            more = set().union(*(needs[other] for other in others)) - needs[name]
            if more:
                needs[name] |= more
                changed = True
    return needs


def _inner_import_violations() -> list[str]:
    """Every import inside a function that could sit at the top: of the standard library or a requirement
    (but SLOW_REQUIREMENTS), of a package of LAZY_THIRD_PARTY the module imports at the top anyway, or of a
    project module that needs no such package the importing module does not already need."""
    needs = _lazy_dependencies()
    _, files = _import_graph()
    problems: list[str] = []
    for package, folder in PACKAGES.items():
        for path in _sources(package):
            name, where = _module_name(path, package, folder), _shown(path)
            for line, module in _imports(path, package, folder, "functions"):
                if problems and problems[-1].startswith(f"{where}:{line}: "):
                    continue  # one report per statement (``from a import b, c``)
                if _package_of(module) is None:
                    optional = _lazy_package(module)
                    if optional is None:
                        problems.append(f"{where}:{line}: imports {module} inside a function (not optional: "
                                        "import it at the top)")
                    elif optional in needs[name]:
                        problems.append(f"{where}:{line}: imports {module} inside a function, but the module "
                                        f"needs {optional} at the top anyway")
                    continue
                target = _project_module(module, files)
                if not needs[target] - needs[name]:
                    problems.append(f"{where}:{line}: imports {target} inside a function, but it needs no "
                                    f"optional or slow package that {name} lacks (import it at the top)")
    return problems


def test_imports_sit_at_the_top():
    """Imports sit at the top of their module; inside a function only what keeps an optional or slow package
    (torch, onnx, open3d, SciPy's k-d trees, ...) out of a module that does without it, decided by the import
    graph."""
    problems = _inner_import_violations()
    assert not problems, "imports inside functions that belong at the top:\n" + "\n".join(problems)


def test_the_optional_packages_cover_the_extras():
    """Every package of pyproject's extras is in OPTIONAL_THIRD_PARTY (by its import name), so that a new
    extra's package is not taken for a requirement; of the requirements, only the engines are listed there."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]

    def names(requirements) -> set[str]:
        return {re.split(r"[\s<>=!~;\[]", r, maxsplit=1)[0].lower() for r in requirements}

    import_names = {"open3d-cpu": "open3d", "onnxruntime-gpu": "onnxruntime"}
    extras = set().union(*(names(r) for r in project["optional-dependencies"].values()))
    extras = {import_names.get(n, n) for n in extras - {"m3vsnet", "pytest", "pytest-xdist", "hypothesis"}}
    optional = set(OPTIONAL_THIRD_PARTY.values())
    assert extras <= optional, f"extras' packages missing from OPTIONAL_THIRD_PARTY: {sorted(extras - optional)}"
    required = names(project["dependencies"])
    assert required & optional == {"onnxruntime", "openvino"}, "a requirement is listed as optional"
    assert {name.split(".")[0] for name in SLOW_REQUIREMENTS} <= required


def test_the_checker_catches_an_import_inside_a_function(tmp_path, monkeypatch):
    """The check itself works: a light project module and a requirement imported inside functions are
    reported; a module that imports torch, imported inside a function, is not."""
    _fake_app(tmp_path, monkeypatch, {
        "light.py": "import numpy\n",
        "heavy.py": "import numpy\n\nimport torch\n",
        "through.py": "from m3vsnet.heavy import numpy\n",
        "user.py": "def f():\n    from m3vsnet import light\n\n\ndef g():\n    from . import through\n"
                   "    import json\n    import open3d\n",
        "trained.py": "import torch\n\n\ndef f():\n    from m3vsnet.heavy import numpy\n    import torch.nn\n"})
    problems = sorted(_inner_import_violations())
    assert [p.split(": ")[0] for p in problems] == [
        f"{tmp_path}/m3vsnet/trained.py:5", f"{tmp_path}/m3vsnet/trained.py:6",
        f"{tmp_path}/m3vsnet/user.py:2", f"{tmp_path}/m3vsnet/user.py:7"], problems
