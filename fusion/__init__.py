"""Torch-free depth filtering, fusion into a coloured point cloud, meshes, PLY output and evaluation metrics.

The public functions are importable from here (``from m3vsnet.fusion import fuse_run, mesh_run``); each is
loaded from its module on first use, so importing the package costs nothing.  Called with no options,
:func:`fuse_run` and :func:`fuse_and_write` fuse as ``m3vsnet fuse`` does (DTU's geometric checks with the
run model's own confidence threshold, :func:`run_options`), and an empty cloud raises the command's error.
"""

from __future__ import annotations

import importlib

#: Public name -> the module of the package that defines it.
_EXPORTS = {
    **dict.fromkeys(("FusionOptions", "PRESETS", "default_photometric", "preset_options", "run_options"), "options"),
    **dict.fromkeys(("FusedCloud", "voxel_thin"), "cloud"),
    "load_run": "loading",
    **dict.fromkeys(("fuse_and_write", "fuse_run", "fuse_views"), "fuse"),
    **dict.fromkeys(("Mesh", "MeshOptions", "mesh_cloud", "mesh_run", "read_mesh", "sample_surface", "write_mesh"),
                    "mesh"),
    **dict.fromkeys(("depth_map_metrics", "dtu_metrics", "evaluate_depth_dirs", "tanks_metrics"), "metrics"),
    "filter_depth_map": "consistency",
    "write_render": "render",
    "write_run_report": "report",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
