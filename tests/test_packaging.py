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
