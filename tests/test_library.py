"""The library is the command: fusion's functions default to the run model's threshold as ``m3vsnet fuse``
does, an empty cloud raises the error the command prints, ``m3vsnet.fusion`` exports its public functions,
and the README's "As a library" code runs as written (estimate, fuse, mesh) on a synthetic scene."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.runs.records import model_confidence_threshold
from m3vsnet.runtime.synthetic import make_synthetic_scene

REPO = Path(__file__).resolve().parents[1]


def readme_library_blocks() -> list[str]:
    """The ```python blocks of the README's "As a library" section, in order."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## As a library", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> Path:
    """A run of the D=48 demo model (its recorded threshold 0.7) on a small synthetic scene."""
    root = tmp_path_factory.mktemp("library")
    scene = make_synthetic_scene(root / "scene", seed=41, kind="object", width=192, height=160, num_views=6)
    infer_scene(scene, root / "run", InferOptions(model=DEMO_MODEL_PATH, progress=False))
    return root / "run"


def test_fusion_defaults_to_the_run_models_threshold_as_the_command_does(demo_run, tmp_path, capsys):
    from m3vsnet.cli import main
    from m3vsnet.fusion import FusionOptions, fuse_run, run_options

    threshold = model_confidence_threshold(demo_run)
    assert threshold is not None and threshold != FusionOptions().photometric
    assert run_options(demo_run).photometric == threshold
    cloud = fuse_run(demo_run, progress=False)
    assert main(["fuse", str(demo_run), "--out", str(tmp_path / "cli.ply"), "--no-preview", "--no-report",
                 "--quiet"]) == 0
    assert len(cloud) == len(read_ply(tmp_path / "cli.ply").points) > 100
    np.testing.assert_allclose(np.sort(cloud.points[:, 0]), np.sort(read_ply(tmp_path / "cli.ply").points[:, 0]),
                               rtol=1e-6)
    # with DTU's 0.8 (FusionOptions()), fewer pixels pass
    assert len(fuse_run(demo_run, FusionOptions(), progress=False, allow_empty=True)) < len(cloud)


def test_an_empty_cloud_raises_the_commands_error(demo_run, capsys):
    from m3vsnet.cli import main
    from m3vsnet.fusion import FusionOptions, fuse_and_write, fuse_run

    strict = FusionOptions(photometric=0.999)
    with pytest.raises(InputError) as caught:
        fuse_run(demo_run, strict, progress=False)
    assert main(["fuse", str(demo_run), "--photometric", "0.999", "--no-preview", "--no-report", "--quiet"]) == 2
    printed = capsys.readouterr().err.strip()
    assert printed == f"m3vsnet fuse: error: {caught.value}"
    assert "fusion kept no point: the confidence threshold (--photometric 0.999) kept no pixel" in printed
    with pytest.raises(InputError, match="fusion kept no point"):
        fuse_and_write(demo_run, strict, preview=False, progress=False)
    assert len(fuse_run(demo_run, strict, progress=False, allow_empty=True)) == 0


def test_the_package_exports_its_public_functions():
    import m3vsnet.fusion as fusion
    from m3vsnet.fusion import fuse, mesh, metrics

    assert {"fuse_run", "fuse_and_write", "run_options", "preset_options", "FusionOptions", "mesh_run",
            "MeshOptions", "dtu_metrics", "evaluate_depth_dirs"} <= set(fusion.__all__)
    for name in fusion.__all__:
        value = getattr(fusion, name)
        assert value is getattr({"fuse": fuse, "mesh": mesh, "metrics": metrics}.get(
            fusion._EXPORTS[name], __import__(f"m3vsnet.fusion.{fusion._EXPORTS[name]}", fromlist=[name])), name)
    with pytest.raises(AttributeError):
        fusion.no_such_function  # noqa: B018


def test_the_readme_library_example_runs_as_written(tmp_path, monkeypatch):
    """Both blocks, in one namespace, in a folder holding a synthetic scene named as the example names it."""
    pytest.importorskip("open3d")
    pytest.importorskip("trimesh")
    blocks = readme_library_blocks()
    assert len(blocks) == 2 and "read_scene(\"my_scene\")" in blocks[0] and "mesh_run" in blocks[1]
    make_synthetic_scene(tmp_path / "my_scene", seed=43, kind="object", width=128, height=96, num_views=5)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    result, cloud, mesh, path = (namespace[k] for k in ("result", "cloud", "mesh", "path"))
    assert result.depth.shape == (96 // 4, 128 // 4) and np.all(np.isfinite(result.depth))
    assert len(cloud) > 100 and (tmp_path / "run" / "my_scene" / "points.ply").is_file()
    assert Path(path) == Path("run/my_scene/mesh.ply") and os.path.isfile(path) and len(mesh.faces) > 100
