"""Fusion's options (:class:`FusionOptions`), the published presets, and the confidence threshold a run's
model records for itself."""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.runs.records import model_confidence_threshold

log = logging.getLogger("m3vsnet")


def check_consistency_thresholds(photometric: float, geo_pixel: float, geo_depth: float) -> None:
    """:class:`InputError` (naming the command-line option) for a confidence threshold outside [0, 1) or a
    reprojection or relative depth limit that is not positive and finite (fusion's and the labels' filter)."""
    if not 0 <= photometric < 1:
        raise InputError(f"--photometric must be in [0, 1), not {photometric:g}")
    if not (geo_pixel > 0 and np.isfinite(geo_pixel)):
        raise InputError(f"--geo-pixel must be positive, not {geo_pixel:g}")
    if not (geo_depth > 0 and np.isfinite(geo_depth)):
        raise InputError(f"--geo-depth must be positive, not {geo_depth:g}")


@dataclass
class FusionOptions:
    """Thresholds and switches of fusion.  Defaults are the field's DTU settings (:data:`PRESETS`)."""

    photometric: float = 0.8     #: keep pixels whose confidence is strictly above this
    geo_pixel: float = 1.0       #: reprojection error limit, pixels of the depth map
    geo_depth: float = 0.01      #: relative depth error limit
    geo_views: int = 3           #: sources that must agree
    num_sources: int = 10        #: sources per reference taken from pair.txt (best first)
    voxel_size: float | None = None  #: thin the cloud to one point per voxel of this size (scene units)
    outlier_neighbors: int = 0   #: statistical outlier removal over this many neighbours (0 = off)
    outlier_std: float = 2.0     #: ... dropping points whose mean neighbour distance exceeds mean + this * std
    normals: bool = True         #: estimate normals from the depth maps
    skip_bad_views: bool = False  #: warn and skip a view with a missing/corrupt/empty depth map (batch use)

    def validate(self) -> "FusionOptions":
        """Raise :class:`InputError` (naming the command-line option) for thresholds that make no sense."""
        check_consistency_thresholds(self.photometric, self.geo_pixel, self.geo_depth)
        if self.geo_views < 0 or self.num_sources < 0:
            raise InputError("--geo-views and --sources must not be negative")
        if self.geo_views > self.num_sources:
            raise InputError(f"--geo-views {self.geo_views} cannot exceed --sources {self.num_sources}")
        if self.voxel_size is not None and not (self.voxel_size > 0 and np.isfinite(self.voxel_size)):
            raise InputError(f"--voxel must be positive, not {self.voxel_size:g}")
        if self.outlier_neighbors < 0 or not (self.outlier_std > 0 and np.isfinite(self.outlier_std)):
            raise InputError("outlier removal needs --outlier K >= 0 and a positive --outlier-std")
        return self

    def settings(self) -> dict:
        """The options that decide the cloud (what a resumed run compares), as plain JSON values."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "skip_bad_views"}


#: Published settings per kind of scene: DTU 0.8 / >= 3 (MVSNet-pytorch, M3VSNet);
#: Tanks and Temples 0.6 (the paper's threshold; its view count is not given, DTU's 3 is kept);
#: ETH3D 0.6 / >= 2 and generic 0.5 / >= 5 (PatchmatchNet).
PRESETS: dict[str, dict] = {
    "dtu": dict(photometric=0.8, geo_pixel=1.0, geo_depth=0.01, geo_views=3),
    "tanks": dict(photometric=0.6, geo_pixel=1.0, geo_depth=0.01, geo_views=3),
    "eth3d": dict(photometric=0.6, geo_pixel=1.0, geo_depth=0.01, geo_views=2),
    "generic": dict(photometric=0.5, geo_pixel=1.0, geo_depth=0.01, geo_views=5),
}


def default_photometric(run_dir: str | Path, preset: str | None, photometric: float | None) -> float | None:
    """The confidence threshold to fuse a run with: ``photometric`` if given; with no ``preset`` either,
    the threshold measured for the run's model (recorded by inference in ``RUN/model.json``); else
    None (the preset's)."""
    if photometric is not None or preset is not None:
        return photometric
    threshold = model_confidence_threshold(run_dir)
    if threshold is not None and (Path(run_dir) / "confidence").is_dir():
        log.info("fusing with the model's confidence threshold %g (--photometric or --preset to change it)", threshold)
    return threshold


def preset_options(name: str, **overrides) -> FusionOptions:
    """The options of a preset, with the given fields replaced (``None`` values are ignored)."""
    if name not in PRESETS:
        raise InputError(f"unknown fusion preset {name!r}; choose one of {', '.join(PRESETS)}")
    known = {f.name for f in fields(FusionOptions)}
    chosen = {k: v for k, v in overrides.items() if v is not None and k in known}
    return replace(FusionOptions(**PRESETS[name]), **chosen)


def run_options(run_dir: str | Path, preset: str | None = None, **overrides) -> FusionOptions:
    """The options ``m3vsnet fuse RUN`` fuses with: the ``preset``'s (default dtu's geometric checks) with
    the run model's own confidence threshold (:func:`default_photometric`: unless ``preset`` or
    ``photometric`` is given), the given fields replaced (``None`` values are ignored); validated."""
    photometric = default_photometric(run_dir, preset, overrides.pop("photometric", None))
    return preset_options(preset or "dtu", photometric=photometric, **overrides).validate()
