"""Fusion of a reconstruction's depth maps into one coloured point cloud with normals.

The orchestration: the views of a run (:mod:`m3vsnet.fusion.loading`) filtered and gathered on every CPU, the
cloud thinned (:mod:`m3vsnet.fusion.cloud`), written as PLY with its preview.  Works on any folder laid out as
a run folder (docs/design.md, "Output layout")::

    RUN/images/{id:08d}.png|jpg   images (any size; colours are sampled there)
    RUN/colors/{id:08d}.png       optional: the image's colours at each depth-map pixel (read instead)
    RUN/cams/{id:08d}_cam.txt     cameras of the depth maps
    RUN/pair.txt                  view selection (sources of each reference)
    RUN/depth/{id:08d}.pfm        depth maps
    RUN/confidence/{id:08d}.pfm   optional (depth maps from elsewhere may have none)

Each depth map is filtered by :func:`m3vsnet.fusion.consistency.filter_depth_map` against its
sources from pair.txt, kept pixels are lifted to world points at their fused depth, coloured from
the image (the image's pixel is the depth map's ``(u, v)`` times the ratio of the sizes, 4 for the
network's outputs) and given normals from the depth map.  Optional voxel thinning and statistical
outlier removal follow.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from m3vsnet.fusion.cloud import FusedCloud, PointViews, statistical_outliers, voxel_thin
from m3vsnet.fusion.colors import ParallelColors, color_workers
from m3vsnet.fusion.consistency import FilterWorkspace, ProjectedCamera, filter_depth_map, valid_depth_mask
from m3vsnet.fusion.geometry import depth_normals, lift_pixels
from m3vsnet.fusion.loading import DepthView, load_run
from m3vsnet.fusion.options import FusionOptions, run_options
from m3vsnet.fusion.render import write_render
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.pairfile import select_sources
from m3vsnet.runtime.formats.ply import write_ply

log = logging.getLogger("m3vsnet")


def one_blas_thread():
    """A context in which BLAS runs on one thread (threadpoolctl).  Fusion's products are ``(3, 4) @ (4, P)``
    projections: BLAS's threads cannot share so little work, and on a loaded machine they spin waiting for
    each other, costing several times the CPU for the same result (docs/benchmarks.md, fusion).
    The results are the same: threads split the output, not the sums."""
    return threadpool_limits(limits=1, user_api="blas")


def fuse_views(views: dict[int, DepthView], pairs: dict, options: FusionOptions,
               progress: bool = True, record_views: bool = False) -> FusedCloud:
    """Filter and fuse already loaded views (see :func:`fuse_run`)."""
    options.validate()
    per_view, kept = {}, {}
    started = time.perf_counter()
    bar = tqdm(total=2 * len(views), desc="fusing", unit="step", disable=not progress, file=sys.stderr)
    projected = {view_id: ProjectedCamera.of(view.camera) for view_id, view in views.items()}  # once per view
    workspace = FilterWorkspace()  # the filter's buffers, allocated once for all views
    colorer = ParallelColors()  # each view's image decoded on the other cores while the next views filter
    try:
        with one_blas_thread():
            cloud = _filter_and_gather(views, pairs, options, projected, workspace, colorer, bar, per_view, kept,
                                       record_views)
    finally:
        colorer.close()
        bar.close()
    fused_count = len(cloud)
    if options.voxel_size:
        cloud = voxel_thin(cloud, options.voxel_size)
    after_voxel = len(cloud)
    if options.outlier_neighbors:
        keep = statistical_outliers(cloud.points, options.outlier_neighbors, options.outlier_std)
        cloud = FusedCloud(cloud.points[keep], None if cloud.normals is None else cloud.normals[keep],
                           cloud.colors[keep], cloud.view_ids[keep],
                           point_views=None if cloud.point_views is None else cloud.point_views.subset(keep))
    cloud.stats = {"views": len(views), "geo_views": options.geo_views, "points_fused": fused_count, "points_after_voxel": after_voxel,
                   "points": len(cloud), "seconds": round(time.perf_counter() - started, 3), "per_view": per_view}
    if views:
        first = views[min(views)]
        cloud.first_camera, cloud.first_size = first.camera, (first.depth.shape[1], first.depth.shape[0])
    return cloud


def _filter_and_gather(views: dict[int, DepthView], pairs: dict, options: FusionOptions, projected: dict,
                       workspace: FilterWorkspace, colorer: ParallelColors, bar, per_view: dict,
                       kept: dict, record_views: bool = False) -> FusedCloud:
    """:func:`fuse_views`'s work: the filter of every view (only the kept pixels' indices and depths are
    kept; each view's colours start on ``colorer`` at once), then the cloud's arrays at their exact
    size, each view filling its part: no second copy of the whole cloud.  Both passes run on every CPU
    (threads: NumPy and OpenCV release the GIL); the cloud is the one-thread cloud, bit for bit.
    ``record_views``: each point's views (the reference and the sources that agreed) in ``cloud.point_views``."""
    available = set(views)
    agreeing = {}
    sources_of = {ref_id: select_sources(pairs, ref_id, options.num_sources, available) for ref_id in sorted(views)}
    for ref_id, source_ids in sources_of.items():
        if not source_ids:
            log.warning("view %d has no sources in pair.txt among the loaded views; it adds no points", ref_id)
    workers = filter_workers(len(views))
    workspaces = threading.local()  # one filter workspace per thread (the caller's on one), reused for its views

    def filter_view(ref_id: int):
        workspace_of = getattr(workspaces, "workspace", None)
        if workspace_of is None:
            workspace_of = workspaces.workspace = workspace if workers == 1 else FilterWorkspace()
        ref = views[ref_id]
        return filter_depth_map(ref.depth, projected[ref_id],
                                [(views[s].depth, projected[s]) for s in sources_of[ref_id]], ref.confidence,
                                options.photometric, options.geo_pixel, options.geo_depth, options.geo_views,
                                inputs_clean=True, workspace=workspace_of, record_agreement=record_views)

    # the views are filtered on every CPU (NumPy and OpenCV release the GIL); results in view order
    for ref_id, result in zip(sources_of, _map_in_threads(filter_view, list(sources_of), workers)):
        ref, source_ids = views[ref_id], sources_of[ref_id]
        kept[ref_id] = (result.kept_rows, result.kept_cols, result.kept_depth)
        if record_views:  # the reference itself, then the sources that agreed
            agreed = np.vstack([np.ones((1, result.kept_index.size), bool), result.kept_agreement]).T
            agreeing[ref_id] = PointViews.from_mask(np.array([ref_id, *source_ids]), agreed)
        colorer.submit(ref_id, ref.image_path, ref.depth.shape, result.kept_rows, result.kept_cols, ref.colors_path)
        per_view[ref_id] = {"sources": source_ids, "valid": int(np.count_nonzero(valid_depth_mask(ref.depth))),
                            "photometric": int(result.candidate_index.size), "kept": int(result.kept_index.size)}
        bar.update()
    total = sum(depth.size for _, _, depth in kept.values())
    points = np.empty((total, 3), np.float32)
    normals = np.empty((total, 3), np.float32) if options.normals else None
    colors = np.empty((total, 3), np.uint8)
    view_ids = np.empty(total, np.int32)
    offsets = dict(zip(kept, np.cumsum([0] + [depth.size for _, _, depth in kept.values()])[:-1].tolist()))

    def gather_view(ref_id: int) -> None:  # each view fills its own part of the arrays
        (rows, cols, depth), ref = kept[ref_id], views[ref_id]
        part = slice(offsets[ref_id], offsets[ref_id] + depth.size)
        lift_pixels(ref.camera, rows, cols, depth, out=points[part])
        if normals is not None:
            depth_normals(ref.depth, ref.camera, rows, cols, out=normals[part])
        colors[part] = colorer.result(ref_id)
        view_ids[part] = ref_id

    for _ in _map_in_threads(gather_view, list(kept), filter_workers(len(kept))):
        bar.update()
    return FusedCloud(points, normals, colors, view_ids,
                      point_views=PointViews.concatenate([agreeing[i] for i in kept]) if record_views else None)


def filter_workers(views: int) -> int:
    """Threads that filter the views: every CPU this process may use (one for a single view)."""
    return max(1, min(views, color_workers()))


def _map_in_threads(function, items: list, workers: int):
    """``function`` over ``items`` on ``workers`` threads, yielding the results in order as they come (on
    the calling thread alone for one worker); the first exception is raised when its item's turn comes."""
    if workers <= 1:
        yield from map(function, items)
        return
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="m3vsnet-filter") as pool:
        futures = [pool.submit(function, item) for item in items]
        try:
            for future in futures:
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


def fusion_sources(pairs: dict, available: set[int], num_sources: int) -> dict[int, list[int]]:
    """Each available view's sources for the geometric check: its best ``num_sources`` in ``pairs``
    among the ``available`` views."""
    return {ref: select_sources(pairs, ref, num_sources, available) for ref in sorted(available)}


def fit_geo_views(sources: dict[int, list[int]], options: FusionOptions, explicit: bool,
                  where: str | Path | None = None) -> FusionOptions:
    """The options with ``geo_views`` the views' sources can meet, checked before any work.

    A ``geo_views`` no view can meet (more agreeing sources than any view has: a two-view scene, a
    pair.txt with one source per view, ``--only`` a single view) is an :class:`InputError` when the user
    asked for it (``explicit``); the default is lowered to what the views have, and the log says so.
    """
    most = max((len(s) for s in sources.values()), default=0)
    if options.geo_views <= most:
        return options
    if most == 0:
        raise InputError("no view has a source view with a depth map for the geometric check (pair.txt names "
                         "none, or only views without depth maps were computed); compute more views or fuse "
                         "with --geo-views 0", where)
    if explicit:
        raise InputError(f"--geo-views {options.geo_views} asks for {options.geo_views} agreeing sources, but no "
                         f"view has more than {most} source{'s' if most > 1 else ''} with a depth map; give "
                         f"--geo-views {most} or less", where)
    log.info("%s: each view has at most %d source%s with a depth map: the geometric check asks %d to agree "
             "(default %d)", where or "fusion", most, "s" if most > 1 else "", most, options.geo_views)
    return replace(options, geo_views=most)


def fuse_run(run_dir: str | Path, options: FusionOptions | None = None, progress: bool = True,
             explicit_geo_views: bool | None = None, allow_empty: bool = False,
             record_views: bool = False) -> FusedCloud:
    """Fuse the depth maps of a reconstruction's output folder into one cloud.

    ``options=None`` fuses as ``m3vsnet fuse RUN`` does (:func:`run_options`: DTU's geometric checks with
    the run model's own confidence threshold).  ``options.geo_views`` more than the views' sources can meet
    is an :class:`InputError` before any work, or, with ``explicit_geo_views=False`` (the default when
    ``options`` is None: the option was a default), lowered to what they can meet (:func:`fit_geo_views`);
    ``cloud.stats["geo_views"]`` is the number used.  A cloud left empty is the :class:`InputError` the
    command prints (``fusion kept no point: ...``, naming the filter), unless ``allow_empty``.
    ``record_views=True`` records the views that fused each point (``cloud.point_views``: its own view and
    the sources that agreed)."""
    if explicit_geo_views is None:
        explicit_geo_views = options is not None
    options = (options or run_options(run_dir)).validate()
    views, pairs = load_run(run_dir, options)
    options = fit_geo_views(fusion_sources(pairs, set(views), options.num_sources), options, explicit_geo_views,
                            run_dir)
    cloud = fuse_views(views, pairs, options, progress, record_views)
    if len(cloud) == 0 and not allow_empty:
        used = replace(options, geo_views=cloud.stats.get("geo_views", options.geo_views))
        raise InputError(f"fusion kept no point: {empty_cloud_reason(cloud.stats, used)}", run_dir)
    return cloud


def empty_cloud_reason(stats: dict, options: FusionOptions) -> str:
    """Which filter left a cloud empty, in words a user can act on."""
    per_view = stats.get("per_view", {}).values()
    if not any(v["valid"] for v in per_view):
        return "no depth map has a valid pixel"
    if not any(v["photometric"] for v in per_view):
        return (f"the confidence threshold (--photometric {options.photometric:g}) kept no pixel; "
                f"try a lower one")
    if stats.get("points_fused", 0):
        return "the voxel thinning or outlier removal removed every point"
    return (f"no pixel agreed with --geo-views {options.geo_views} sources within --geo-pixel "
            f"{options.geo_pixel:g} and --geo-depth {options.geo_depth:g}")


def fuse_and_write(run_dir: str | Path, options: FusionOptions | None = None, out: str | Path | None = None,
                   preview: str | Path | None | bool = True, progress: bool = True,
                   comment: str | None = None, explicit_geo_views: bool | None = None) -> tuple[FusedCloud, dict]:
    """Fuse a run folder, write the PLY (default ``RUN/points.ply``) and a rendering of the cloud seen
    from the first view (default ``RUN/preview/points.png``; ``preview=False`` for none).

    ``options=None`` fuses as ``m3vsnet fuse RUN`` does (:func:`run_options`); an empty cloud is the
    command's :class:`InputError` (:func:`fuse_run`).  Returns the cloud and its statistics with the paths
    written.  This is ``m3vsnet fuse``'s work and the fusion stage of ``m3vsnet reconstruct``.
    """
    run_dir = Path(run_dir)
    if explicit_geo_views is None:
        explicit_geo_views = options is not None
    options = (options or run_options(run_dir)).validate()
    cloud = fuse_run(run_dir, options, progress, explicit_geo_views)
    options = replace(options, geo_views=cloud.stats["geo_views"])
    out = Path(out) if out is not None else run_dir / "points.ply"
    thresholds = (f"photometric={options.photometric:g} geo_pixel={options.geo_pixel:g} "
                  f"geo_depth={options.geo_depth:g} geo_views={options.geo_views}")
    stats = dict(cloud.stats, ply=str(out))
    rendering = None
    if preview is not False and len(cloud):
        preview_path = Path(preview) if preview not in (True, None) else run_dir / "preview" / "points.png"
        # Twice the depth map's size: enough to see the cloud's structure.  Rendered on another thread
        # while the PLY is written (file writes and NumPy release the GIL).
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="m3vsnet-preview")
        rendering = pool.submit(write_render, preview_path, cloud.points, cloud.colors, cloud.first_camera,
                                cloud.first_size, scale=2.0)
        pool.shutdown(wait=False)
        stats["preview"] = str(preview_path)
    try:
        write_ply(out, cloud, comments=[f"m3vsnet fuse {comment + ' ' if comment else ''}{thresholds}"])
    finally:
        if rendering is not None:
            rendering.result()  # its error, if any, is raised here
    return cloud, stats
