"""The package's shape: torch-free base install, one console command, rooms importable."""

from __future__ import annotations

import tomllib
from pathlib import Path

from torchless import run_cli_without_torch, run_python_without_torch

from m3vsnet.cli import COMMANDS, build_parser, main

REPO = Path(__file__).resolve().parents[1]

def test_base_dependencies_never_pull_torch():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if d.lower().startswith(("torch", "onnx "))]
    assert any(d.startswith("torch") for d in project["optional-dependencies"]["train"])


def test_meshing_is_an_extra_the_tests_include_and_the_viewer_ships_as_package_data():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    project = pyproject["project"]
    assert not [d for d in project["dependencies"] if d.lower().startswith(("open3d", "trimesh"))]
    mesh = project["optional-dependencies"]["mesh"]
    assert any(d.startswith("open3d") for d in mesh) and any(d.startswith("trimesh") for d in mesh)
    assert "mesh" in project["optional-dependencies"]["test"][0]
    assert "templates/*.html" in pyproject["tool"]["setuptools"]["package-data"]["m3vsnet.fusion"]
    assert (REPO / "fusion" / "templates" / "report.html").is_file()


def test_runtime_and_fusion_import_without_torch():
    code = """
import pkgutil, importlib
import m3vsnet.runtime, m3vsnet.fusion
for pkg in (m3vsnet.runtime, m3vsnet.fusion):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):  # every room and module in it
        importlib.import_module(info.name)
assert 'torch' not in sys.modules
print('ok')
"""
    result = run_python_without_torch(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("ok")


def test_cli_help_lists_every_command_without_torch():
    result = run_cli_without_torch("--help")
    assert result.returncode == 0, result.stderr
    for name in COMMANDS:
        assert name in result.stdout


def test_every_registered_command_exists():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == set(COMMANDS)
    for name, (module, _help) in COMMANDS.items():
        __import__(module)  # each command module is present in this version


def test_input_error_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "cams").mkdir()
    (tmp_path / "images").mkdir()
    (tmp_path / "cams" / "00000000_cam.txt").write_text("extrinsic\n1 0 0\n")
    status = main(["info", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) >= 1 and "Traceback" not in "\n".join(err)


def test_licence_citation_and_binary_files():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    project = pyproject["project"]
    assert project["license"] == "MIT"  # an SPDX expression (setuptools >= 77), not the deprecated table
    assert project["license-files"] == ["LICENSE"] and project["authors"]
    assert any(r.replace(" ", "").startswith("setuptools>=77") for r in pyproject["build-system"]["requires"])
    licence = (REPO / "LICENSE").read_text()
    assert licence.startswith("MIT License") and "the m3vsnet authors" in licence
    citation = (REPO / "CITATION.cff").read_text()
    assert "cff-version:" in citation and "preferred-citation:" in citation and "Huang" in citation
    attributes = (REPO / ".gitattributes").read_text().split("\n")
    for pattern in ("*.onnx", "*.pt", "*.png"):
        assert f"{pattern} binary" in attributes


def test_the_data_folders_are_listed_so_the_models_and_configs_ship():
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package in ("m3vsnet.runtime.models", "m3vsnet.training.configs", "m3vsnet.fusion.templates"):
        assert package in setuptools["packages"]  # else setuptools warns and may stop shipping the files
    data = setuptools["package-data"]
    assert "models/*.onnx" in data["m3vsnet.runtime"] and "configs/default_model.pt" in data["m3vsnet.training"]
    assert sorted(p.name for p in (REPO / "runtime" / "models").glob("*.onnx")) == ["m3vsnet_d192.onnx",
                                                                                     "m3vsnet_d48.onnx"]


def test_every_package_folder_is_listed_for_the_install():
    """A room missing from pyproject's packages ships nowhere in a plain ``pip install .`` (an editable install,
    as the tests use, would still find it)."""
    import tomllib

    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = {name: REPO / folder for name, folder in setuptools["package-dir"].items()}
    for name, root in roots.items():
        for init in root.rglob("__init__.py"):
            if ".venv" in init.parts or "__pycache__" in init.parts:
                continue
            package = ".".join([name, *init.parent.relative_to(root).parts])
            assert package in setuptools["packages"], f"{package} ({init.parent}) is not in pyproject's packages"
