"""A reconstruction's report as one self-contained HTML page: ``RUN/report.html`` (and ``OUT/index.html``
for a batch).

The page holds the metrics, timings and settings of the run (from ``RUN/report.json`` when
``m3vsnet reconstruct`` wrote one), the depth and confidence previews as embedded thumbnails, and an
interactive 3-D view of the fused cloud (and the mesh when one was made): orbit, pan, zoom, point
size, colouring.  The viewer is the WebGL program in ``templates/report.html``, written for this
project; the page loads nothing from the network.  Points travel in a compact binary form: positions
quantised to 16 bits per axis within the bounding box, 8-bit colours, base64 in a JSON block; clouds
above ``max_points`` are thinned at random (the page says so), meshes above ``max_faces`` decimated.

The viewer reads its camera from the URL hash (``#yaw=30&pitch=40&zoom=1.2&size=3&color=height&
show=cloud,mesh``; ``&full`` fills the window with the view), so a view can be linked or screenshot.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
import time
from importlib import resources
from pathlib import Path

import numpy as np

from m3vsnet.runtime.formats.ply import PointCloud
from m3vsnet.runtime.geometry.cameras import Camera

log = logging.getLogger("m3vsnet")

#: Most points embedded in a report (about 9 bytes each before base64).
MAX_POINTS = 300_000
#: Most mesh triangles embedded (12 bytes each, plus 9 per vertex).
MAX_FACES = 300_000
#: Most views whose depth and confidence previews are embedded.
MAX_PREVIEW_VIEWS = 8
#: Width of the embedded preview thumbnails (pixels).
THUMBNAIL_WIDTH = 200


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def view_frame(points: np.ndarray, cameras: list[Camera] | None) -> dict:
    """Where the viewer orbits: the cloud's centre, the scene's up (the cameras' mean up, else the
    cloud's direction of least spread), a horizontal reference direction toward the first camera,
    its elevation and distance, the cloud's radius and its height range along up."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    center = (lo + hi) / 2
    radius = float(np.percentile(np.linalg.norm(points - center, axis=1), 95)) or 1.0
    if cameras:
        up = -np.mean([cam.rotation[1] for cam in cameras], axis=0)  # image y points down
    else:
        centred = points - points.mean(axis=0)
        up = np.linalg.svd(centred[:: max(1, len(centred) // 50000)], full_matrices=False)[2][2]
    up /= max(np.linalg.norm(up), 1e-30)
    fit = radius / math.sin(math.radians(20.0))  # the whole cloud within the 40-degree field of view
    if cameras:
        toward = cameras[0].center - center
        distance = max(float(np.linalg.norm(toward)), fit)
    else:
        toward = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        toward = toward + 0.6 * np.linalg.norm(toward) * up
        distance = fit
    vertical = float(toward @ up)
    forward = toward - vertical * up
    if np.linalg.norm(forward) < 1e-9 * max(distance, 1e-30):
        forward = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    forward /= np.linalg.norm(forward)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, vertical / max(np.linalg.norm(toward), 1e-30)))))
    heights = points @ up
    return {"center": center.tolist(), "up": up.tolist(), "forward": forward.tolist(), "pitch": round(pitch, 3),
            "distance": distance, "radius": radius,
            "height": [float(np.percentile(heights, 1)), float(np.percentile(heights, 99))]}


def viewer_data(cloud: PointCloud, mesh=None, cameras: list[Camera] | None = None, max_points: int = MAX_POINTS,
                max_faces: int = MAX_FACES, seed: int = 0) -> dict:
    """The JSON object the page's viewer draws: bounds, frame, the (thinned) cloud, the mesh, notes."""
    notes: list[str] = []
    points, colors = cloud.points, cloud.colors
    if colors is None:
        colors = np.full((len(points), 3), 200, np.uint8)
    if len(points) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        points, colors = points[keep], colors[keep]
        notes.append(f"The view shows {max_points:,} of the cloud's {len(cloud):,} points, chosen at random.")
    mesh_view = None
    if mesh is not None:
        vertices, faces, mesh_colors = mesh.vertices, mesh.faces, mesh.colors
        if len(faces) > max_faces:
            try:
                from m3vsnet.fusion.mesh import Mesh, require_mesh_libs

                o3d, _ = require_mesh_libs()
                surface = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices.astype(np.float64)),
                                                    o3d.utility.Vector3iVector(faces.astype(np.int32)))
                if mesh_colors is not None:
                    surface.vertex_colors = o3d.utility.Vector3dVector(mesh_colors / 255.0)
                surface = surface.simplify_quadric_decimation(target_number_of_triangles=max_faces)
                surface.remove_unreferenced_vertices()
                vertices, faces = np.asarray(surface.vertices), np.asarray(surface.triangles)
                mesh_colors = (np.clip(np.rint(np.asarray(surface.vertex_colors) * 255), 0, 255).astype(np.uint8)
                               if mesh_colors is not None else None)
                notes.append(f"The view shows the mesh decimated to {len(faces):,} of its {len(mesh.faces):,} triangles.")
            except Exception as exc:  # no open3d, or decimation failed: the page still shows the cloud
                log.warning("the mesh (%d triangles) is too large for the report's view and could not be "
                            "decimated (%s); it is left out", len(mesh.faces), exc)
                notes.append(f"The mesh ({len(mesh.faces):,} triangles) is too large for this view and is not shown.")
                vertices = None
        if vertices is not None:
            mesh_view = (np.asarray(vertices, np.float64), np.asarray(faces, np.uint32),
                         np.full((len(vertices), 3), 200, np.uint8) if mesh_colors is None else mesh_colors)
    every = [points] + ([mesh_view[0]] if mesh_view is not None else [])
    lo = np.min([p.min(axis=0) for p in every if len(p)], axis=0).astype(np.float64)
    hi = np.max([p.max(axis=0) for p in every if len(p)], axis=0).astype(np.float64)
    span = np.maximum(hi - lo, 1e-9)

    def quantise(values: np.ndarray) -> np.ndarray:
        return np.clip(np.rint((np.asarray(values, np.float64) - lo) / span * 65535), 0, 65535).astype("<u2")

    data = {"bounds": {"lo": lo.tolist(), "span": span.tolist()},
            "frame": view_frame(points if len(points) else every[-1], cameras),
            "cloud": {"count": int(len(points)), "positions": _b64(quantise(points)), "colors": _b64(colors)},
            "mesh": None, "notes": notes}
    if mesh_view is not None:
        data["mesh"] = {"count": int(len(mesh_view[1])), "positions": _b64(quantise(mesh_view[0])),
                        "faces": _b64(mesh_view[1].astype("<u4")), "colors": _b64(mesh_view[2].astype(np.uint8))}
    return data


# --- HTML pieces --------------------------------------------------------------------------------
def _fmt(value) -> str:
    if isinstance(value, bool) or value is None:
        return html.escape(str(value))
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return html.escape(f"[{len(value)} items]") if len(value) > 8 else html.escape(", ".join(map(str, value)))
    return html.escape(str(value))


def _flatten(values: dict, prefix: str = "", skip: tuple[str, ...] = ("per_view",)) -> list[tuple[str, object]]:
    rows = []
    for key, value in values.items():
        if key in skip:
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows.extend(_flatten(value, name + ".", skip))
        else:
            rows.append((name, value))
    return rows


def _table(rows: list[tuple[str, object]], head: tuple[str, str] | None = None) -> str:
    if not rows:
        return "<p>none</p>"
    body = "".join(f"<tr><td>{html.escape(str(k))}</td><td class=\"num\">{_fmt(v)}</td></tr>" for k, v in rows)
    header = f"<tr><th>{html.escape(head[0])}</th><th>{html.escape(head[1])}</th></tr>" if head else ""
    return f"<table>{header}{body}</table>"


def _thumbnail(path: Path, width: int = THUMBNAIL_WIDTH) -> str | None:
    """A PNG as a data URI, shrunk to ``width`` pixels (None when unreadable)."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return None
    if image.shape[1] > width:
        image = cv2.resize(image, (width, max(1, round(image.shape[0] * width / image.shape[1]))),
                           interpolation=cv2.INTER_AREA)
    ok, encoded = cv2.imencode(".png", image)
    return "data:image/png;base64," + base64.b64encode(encoded.tobytes()).decode("ascii") if ok else None


def _figure(path: Path, caption: str, width: int = THUMBNAIL_WIDTH) -> str:
    uri = _thumbnail(path, width)
    if uri is None:
        return ""
    return f"<figure><img src=\"{uri}\" alt=\"{html.escape(caption)}\"><figcaption>{html.escape(caption)}</figcaption></figure>"


def _previews(run_dir: Path) -> str:
    preview = run_dir / "preview"
    if not preview.is_dir():
        return ""
    parts = [_keyframe_strip(preview / "keyframes.jpg")]
    renders = [_figure(preview / name, caption, 2 * THUMBNAIL_WIDTH)
               for name, caption in (("points.png", "fused cloud from the first view"),
                                     ("mesh.png", "mesh from the first view")) if (preview / name).is_file()]
    if renders:
        parts.append("<h2>Renderings</h2><div class=\"previews\">" + "".join(renders) + "</div>")
    ids = sorted(p.name[:-len("_depth.png")] for p in preview.glob("*_depth.png") if not p.name.startswith("."))
    if ids:
        shown = ids if len(ids) <= MAX_PREVIEW_VIEWS else [ids[round(i * (len(ids) - 1) / (MAX_PREVIEW_VIEWS - 1))]
                                                          for i in range(MAX_PREVIEW_VIEWS)]
        title = "Depth and confidence" + (f" ({len(shown)} of {len(ids)} views)" if len(shown) < len(ids) else "")
        figures = []
        for name in shown:
            figures.append(_figure(preview / f"{name}_depth.png", f"view {name}: depth"))
            if (preview / f"{name}_confidence.png").is_file():
                figures.append(_figure(preview / f"{name}_confidence.png", f"view {name}: confidence"))
        parts.append(f"<h2>{html.escape(title)}</h2><div class=\"previews\">" + "".join(figures) + "</div>")
    return "\n".join(parts)


def _keyframe_strip(path: Path) -> str:
    """A video's keyframes side by side (``preview/keyframes.jpg``, written with its scene), scrolling
    sideways; empty when the run is not of a video."""
    if not path.is_file():
        return ""
    uri = "data:image/jpeg;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    return ("<h2>Keyframes chosen from the video</h2><div style=\"overflow-x: auto\"><img src=\"" + uri
            + "\" alt=\"keyframes, labelled with their frame index and time\" style=\"max-width: none\"></div>")


#: Rows of the cloud / mesh comparison table: (key, label).
_CLOUD_ROWS = (("accuracy", "accuracy (mm)"), ("completeness", "completeness (mm)"), ("overall", "overall (mm)"),
               ("accuracy_median", "accuracy, median"), ("completeness_median", "completeness, median"),
               ("reconstruction_points", "points evaluated"), ("ground_truth_points", "ground-truth points"))


def _metrics(metrics: dict) -> str:
    """The metrics: cloud and mesh side by side (same rows), depth-map shares, anything else flat."""
    if not metrics:
        return "<p>no ground truth: no metrics</p>"
    parts = []
    columns = [name for name in ("cloud", "mesh") if isinstance(metrics.get(name), dict)]
    if columns:
        head = "<tr><th></th>" + "".join(f"<th>{name}</th>" for name in columns) + "</tr>"
        body = "".join(f"<tr><td>{html.escape(label)}</td>"
                       + "".join(f"<td class=\"num\">{_fmt(metrics[name].get(key))}</td>" for name in columns)
                       + "</tr>" for key, label in _CLOUD_ROWS if any(key in metrics[name] for name in columns))
        parts.append(f"<table>{head}{body}</table>")
    depth = metrics.get("depth")
    if isinstance(depth, dict):
        rows = [(f"depth within {t} mm (%)", 100 * share) for t, share in (depth.get("within") or {}).items()]
        rows += [(f"depth {key.replace('_', ' ')}", depth[key]) for key in ("mean_abs_error", "median_abs_error")
                 if key in depth]
        if "coverage" in depth:
            rows.append(("depth coverage (%)", 100 * depth["coverage"]))
        parts.append(_table(rows))
    rest = {k: v for k, v in metrics.items() if k not in ("cloud", "mesh", "depth")}
    if rest:
        parts.append(_table(_flatten(rest)))
    return "\n".join(parts)


def render_report(summary: dict, data: dict, previews: str = "", title: str | None = None) -> str:
    """The page's HTML from a run's summary (the report.json fields), the viewer data and preview HTML."""
    from m3vsnet import __version__

    scene = summary.get("scene") or "reconstruction"
    title = title or f"m3vsnet report: {scene}"
    facts = [(k, summary[k]) for k in ("input", "kind", "views", "points") if k in summary]
    if "peak_memory_bytes" in summary:
        facts.append(("peak memory (GiB)", summary["peak_memory_bytes"] / 2 ** 30))
    header = (f"<h1>{html.escape(title)}</h1><p>" + " &middot; ".join(f"{html.escape(str(k))}: {_fmt(v)}"
                                                                          for k, v in facts)
              + f"</p><p>written by m3vsnet {html.escape(__version__)} on {time.strftime('%Y-%m-%d %H:%M:%S')}</p>")
    side = ["<h2>Metrics</h2>", _metrics(summary.get("metrics") or {})]
    timings = [(k, v) for k, v in (summary.get("seconds") or {}).items()]
    if "seconds_total" in summary:
        timings.append(("total", summary["seconds_total"]))
    for stage, name in (("fusion", "fuse"), ("mesh", "mesh")):
        stage_stats = summary.get(stage) or {}
        if "seconds" in stage_stats and not any(k == name for k, _ in timings):
            timings.append((name, stage_stats["seconds"]))
    side += ["<h2>Timings (s)</h2>", _table(timings)]
    below = []
    for key, heading in (("fusion", "Fusion"), ("mesh", "Mesh"), ("inference", "Inference")):
        if summary.get(key):
            below.append(f"<h2>{heading} settings and counts</h2>"
                         + _table(_flatten(summary[key], skip=("per_view", "views_done", "views_skipped", "views"))))
    text = resources.files("m3vsnet.fusion").joinpath("templates/report.html").read_text(encoding="utf-8")
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return (text.replace("{{TITLE}}", html.escape(title)).replace("{{HEADER}}", header)
            .replace("{{SIDE}}", "\n".join(side)).replace("{{BELOW}}", previews + "\n" + "\n".join(below))
            .replace("{{DATA}}", blob))


def run_cameras(run_dir: Path) -> list[Camera]:
    """The cameras of a run folder's cams/, in id order (unreadable ones skipped)."""
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.formats.camfile import read_cam

    cams = []
    for path in sorted((run_dir / "cams").glob("*_cam.txt")) if (run_dir / "cams").is_dir() else []:
        if path.name.startswith("."):
            continue
        try:
            cams.append(read_cam(path))
        except InputError:
            continue
    return cams


def write_run_report(run_dir: str | Path, mesh=None, extra: dict | None = None, cloud: PointCloud | None = None,
                     out: str | Path | None = None, fused_anew: bool = False) -> Path:
    """Write ``RUN/report.html`` (or ``out``) for a reconstruction folder: its ``report.json`` (when
    present) updated with ``extra``, its fused cloud (``cloud`` or ``RUN/points.ply``), ``mesh``
    (or ``RUN/mesh.ply`` when that exists and no mesh is given), the previews.  ``fused_anew``: the
    cloud was fused anew, so the mesh file and the cloud metrics of report.json are stale and left
    out.  Returns the path."""
    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.formats.ply import read_ply

    run_dir = Path(run_dir)
    summary: dict = {"scene": run_dir.resolve().name}
    report_json = run_dir / "report.json"
    if report_json.is_file():
        try:
            summary.update(json.loads(report_json.read_text()))
        except (OSError, ValueError) as exc:
            log.warning("%s is unreadable (%s); the report leaves it out", report_json, exc)
    if fused_anew:
        summary.pop("mesh", None)
        metrics = {k: v for k, v in (summary.get("metrics") or {}).items() if k not in ("cloud", "mesh")}
        summary["metrics"] = metrics
    summary.update(extra or {})
    cloud = cloud if cloud is not None else read_ply(run_dir / "points.ply")
    summary.setdefault("points", len(cloud))
    if mesh is None and not fused_anew and (run_dir / "mesh.ply").is_file():
        mesh = _read_ply_mesh(run_dir / "mesh.ply")
    data = viewer_data(cloud, mesh, run_cameras(run_dir))
    out = Path(out) if out is not None else run_dir / "report.html"
    atomic_write_text(out, render_report(summary, data, _previews(run_dir)))
    return out


def _read_ply_mesh(path: Path):
    """A PLY mesh (:func:`~m3vsnet.runtime.formats.ply.read_ply_mesh`), or None when it cannot be read."""
    from m3vsnet.fusion.mesh import Mesh
    from m3vsnet.runtime.formats.ply import read_ply_mesh

    try:
        return Mesh(*read_ply_mesh(path))
    except Exception as exc:  # a stale or foreign file must not stop the report
        log.warning("%s is not a readable triangle mesh (%s); the report leaves it out", path, exc)
        return None


def _index_cell(value) -> str:
    """A cell of the batch index: a dash where there is no value (a failed scene's score), never "None"."""
    return "&ndash;" if value is None else _fmt(value)


def write_index(out_root: str | Path, rows: list[dict]) -> Path:
    """``OUT/index.html``: one row per scene (name, status, views, points, seconds, overall, note)
    with a link to its report."""
    from m3vsnet import __version__
    from m3vsnet.runtime.formats.atomic import atomic_write_text

    out_root = Path(out_root)
    lines = []
    for row in rows:
        name = html.escape(str(row["name"]))
        link = f"<a href=\"{html.escape(row['name'])}/report.html\">{name}</a>" if row.get("report") else name
        lines.append("<tr>" + "".join(f"<td>{cell}</td>" for cell in (
            link, *(_index_cell(row.get(key)) for key in ("kind", "status", "views", "points", "seconds", "overall")),
            _fmt(row.get("note") or ""))) + "</tr>")
    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>m3vsnet batch</title>"
            "<style>body{font:14px system-ui,sans-serif;margin:20px}td,th{border-bottom:1px solid #ddd;"
            "padding:3px 10px 3px 0;text-align:left}</style></head><body>"
            f"<h1>m3vsnet batch: {len(rows)} scenes</h1><p>written by m3vsnet {html.escape(__version__)} on "
            f"{time.strftime('%Y-%m-%d %H:%M:%S')}</p><table><tr><th>scene</th><th>kind</th><th>status</th>"
            "<th>views</th><th>points</th><th>seconds</th><th>overall (mm)</th><th>note</th></tr>"
            + "".join(lines) + "</table></body></html>\n")
    path = out_root / "index.html"
    atomic_write_text(path, page)
    return path
