"""The fused cloud (:class:`FusedCloud`, with the views behind each point) and operations on a whole cloud:
voxel thinning and statistical outlier removal."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from m3vsnet.runtime.formats.ply import PointCloud
from m3vsnet.runtime.geometry.cameras import Camera


@dataclass
class PointViews:
    """The views that fused each point of a cloud, as flat lists: point ``i``'s are
    ``views[offsets[i]:offsets[i + 1]]``, its own (reference) view first, then the sources that passed
    its geometric check, in pair.txt order (after voxel thinning: every view of the voxel's points, ascending)."""

    offsets: np.ndarray  #: int64 (N + 1,), rising from 0
    views: np.ndarray    #: int32, view ids

    def __len__(self) -> int:
        return self.offsets.size - 1

    def __getitem__(self, point: int) -> np.ndarray:
        return self.views[self.offsets[point]:self.offsets[point + 1]]

    @property
    def counts(self) -> np.ndarray:
        """The number of views of each point."""
        return np.diff(self.offsets)

    @classmethod
    def from_mask(cls, view_ids: np.ndarray, agreed: np.ndarray) -> "PointViews":
        """Points' views from a bool ``(N, V)`` mask over the views ``view_ids (V,)``: row ``i`` marks point ``i``'s."""
        counts = agreed.sum(axis=1)
        offsets = np.zeros(len(agreed) + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        return cls(offsets, np.broadcast_to(np.asarray(view_ids, np.int32), agreed.shape)[agreed])

    @classmethod
    def concatenate(cls, parts: list["PointViews"]) -> "PointViews":
        """The views of the points of several clouds, one after the other."""
        if not parts:
            return cls(np.zeros(1, np.int64), np.zeros(0, np.int32))
        counts = np.concatenate([part.counts for part in parts])
        offsets = np.zeros(counts.size + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        return cls(offsets, np.concatenate([part.views for part in parts]).astype(np.int32))

    def subset(self, keep: np.ndarray) -> "PointViews":
        """The views of the points selected by a bool mask or an index array."""
        index = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else np.asarray(keep, np.int64)
        counts = self.counts[index]
        offsets = np.zeros(index.size + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        gather = np.repeat(self.offsets[:-1][index] - offsets[:-1], counts) + np.arange(offsets[-1])
        return PointViews(offsets, self.views[gather])

    def merged(self, groups: np.ndarray, count: int) -> "PointViews":
        """The union of the views of the points of each group (``groups (N,)`` in ``0..count-1``), ascending."""
        entry_group = np.repeat(np.asarray(groups, np.int64), self.counts)
        span = int(self.views.max()) + 1 if self.views.size else 1
        keys = np.unique(entry_group * span + self.views)
        offsets = np.zeros(count + 1, np.int64)
        np.cumsum(np.bincount(keys // span, minlength=count), out=offsets[1:])
        return PointViews(offsets, (keys % span).astype(np.int32))


@dataclass
class FusedCloud(PointCloud):
    """A fused cloud: points, normals, colours, the view each point came from, and statistics."""

    view_ids: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    #: the first view's depth-map camera and size ``(width, height)`` (what the preview is rendered from)
    first_camera: Camera | None = None
    first_size: tuple[int, int] | None = None
    #: the views that fused each point (``fuse_run(..., record_views=True)``), else None
    point_views: PointViews | None = None



def voxel_thin(cloud: PointCloud, voxel_size: float) -> PointCloud:
    """One point per occupied voxel: the mean position, colour and (renormalised) normal of its points."""
    if len(cloud) == 0:
        return cloud
    cells = np.floor(cloud.points / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inverse, weights=values[:, i]) for i in range(values.shape[1])], -1) / counts[:, None]

    normals = None
    if cloud.normals is not None:
        normals = mean(cloud.normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    colors = None if cloud.colors is None else mean(cloud.colors.astype(np.float64))
    thinned = PointCloud(mean(cloud.points.astype(np.float64)), normals, colors)
    if isinstance(cloud, FusedCloud) and cloud.view_ids is not None:
        first = np.zeros(len(counts), dtype=np.int64)
        first[inverse[::-1]] = np.arange(len(inverse))[::-1]
        views = None if cloud.point_views is None else cloud.point_views.merged(inverse.reshape(-1), len(counts))
        return FusedCloud(thinned.points, thinned.normals, thinned.colors, cloud.view_ids[first], dict(cloud.stats),
                          point_views=views)
    return thinned


def statistical_outliers(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Bool mask of inliers: mean distance to the ``neighbors`` nearest points at most mean + ratio * std.

    The same rule as open3d's ``remove_statistical_outlier``.
    """
    from scipy.spatial import cKDTree  # loads scipy.sparse: only when outlier removal is asked for
    if len(points) <= neighbors:
        return np.ones(len(points), dtype=bool)
    distances, _ = cKDTree(points).query(points, k=neighbors + 1)
    mean_distance = distances[:, 1:].mean(axis=1)
    return mean_distance <= mean_distance.mean() + std_ratio * mean_distance.std()
