"""Fusion's option group: each fusion option defined once here (one ``dest``, one type) and added by every
command that takes it (``fuse``, ``reconstruct``, ``export-colmap``, ``pseudo-label``).  Defaults are None:
each command's options object fills in its own (:class:`~m3vsnet.fusion.options.FusionOptions` and its
presets for fusion), so ``--help`` says them in the command's wording (``helps``)."""

from __future__ import annotations

import argparse

from m3vsnet.fusion.options import PRESETS, FusionOptions
from m3vsnet.runtime.cli.argtypes import float_range, nonnegative_int, positive_float, positive_int
from m3vsnet.runtime.cli.options import GROUPS, add_group_options

_DTU = FusionOptions()

#: The fusion options: name -> (option strings, ``add_argument`` keywords).
FUSION_OPTIONS: dict[str, tuple[tuple[str, ...], dict]] = {
    "preset": (("--preset",), dict(choices=sorted(PRESETS), default=None,
                                   help="fusion thresholds of a kind of scene (default: dtu's geometric checks with "
                                        "the model's own confidence threshold); the flags below override it")),
    "photometric": (("--photometric",), dict(type=float_range(0.0, 1.0, high_open=True), default=None,
                                             help="fusion confidence threshold in [0, 1) (default: the one measured "
                                                  "for the run's model and stored in it, else the preset's; dtu: "
                                                  f"{_DTU.photometric})")),
    "geo_pixel": (("--geo-pixel",), dict(type=positive_float, default=None,
                                         help=f"reprojection error limit in depth-map pixels (dtu: {_DTU.geo_pixel})")),
    "geo_depth": (("--geo-depth",), dict(type=positive_float, default=None,
                                         help=f"relative depth error limit (dtu: {_DTU.geo_depth})")),
    "geo_views": (("--geo-views",), dict(type=nonnegative_int, default=None, metavar="K",
                                         help=f"sources that must agree (dtu: {_DTU.geo_views}; at most --sources)")),
    "sources": (("--sources",), dict(type=positive_int, dest="num_sources", default=None, metavar="N",
                                     help=f"sources per view from pair.txt, best first (default {_DTU.num_sources})")),
    "voxel": (("--voxel",), dict(type=positive_float, dest="voxel_size", default=None, metavar="S",
                                 help="thin the cloud to one point per voxel of size S (scene units; default: off)")),
    "outlier": (("--outlier",), dict(type=nonnegative_int, dest="outlier_neighbors", default=None, metavar="K",
                                     help="statistical outlier removal over K neighbours (off by default)")),
    "outlier_std": (("--outlier-std",), dict(type=positive_float, default=None,
                                             help=f"std ratio of the outlier removal (default {_DTU.outlier_std})")),
    "no_normals": (("--no-normals",), dict(action="store_true", help="do not estimate normals")),
}

GROUPS["fusion"] = FUSION_OPTIONS


def add_fusion_options(parser: argparse.ArgumentParser, *names: str, helps: dict[str, str] | None = None) -> None:
    """Fusion options (:data:`FUSION_OPTIONS`), all of them or those named."""
    add_group_options(parser, "fusion", names, helps)
