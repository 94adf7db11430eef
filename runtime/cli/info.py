"""``m3vsnet info SCENE``: describe a scene (MVSNet layout, IDR / NeuS, NeRF), a COLMAP project or a video, list
every problem.

The description goes to stdout as aligned tables; each problem is one line on stderr
(``m3vsnet info: problem: <file>: <fault>``) and the exit status is 2 when there is any.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

#: Source ids shown per view in the table.
SHOWN_SOURCES = 6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.runtime.cli.argtypes import existing_file, positive_int

    parser.add_argument("scene", type=Path, help="MVSNet-layout scene (images/, cams/, pair.txt), IDR / NeuS scene "
                        "(image/, cameras.npz), NeRF scene (transforms.json), COLMAP project, video file, or an exported .onnx model")
    parser.add_argument("--depth-line", choices=("auto", "interval", "minmax"), default="auto",
                        help="how to read a 2-number depth line (default auto: detect DEPTH_MIN DEPTH_MAX)")
    parser.add_argument("--pair", type=existing_file("pair file"), default=None,
                        help="pair file (default: SCENE/pair.txt)")
    parser.add_argument("--sources", type=positive_int, default=10,
                        help="source views a run would use per view (default 10)")
    from m3vsnet.runtime.cli.keyframe_options import add_keyframe_arguments

    add_keyframe_arguments(parser)


def format_table(header: list[str], rows: list[list[str]], right: set[int] = frozenset()) -> str:
    """An aligned text table; columns in ``right`` are right-aligned."""
    widths = [max(len(str(cell)) for cell in column) for column in zip(header, *rows)]

    def line(cells):
        return "  ".join(f"{c:>{w}}" if i in right else f"{c:<{w}}" for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join(line(r).rstrip() for r in [header, ["-" * w for w in widths], *rows])


def format_fields(rows: list[tuple[str, str]]) -> str:
    width = max(len(key) for key, _ in rows)
    return "\n".join(f"{key:<{width}}  {value}" for key, value in rows)


def _sources_cell(sources: list[int]) -> str:
    shown = " ".join(str(s) for s in sources[:SHOWN_SOURCES])
    return f"{len(sources):>2}: {shown}{' ...' if len(sources) > SHOWN_SOURCES else ''}" if sources else " 0"


def _sizes(sizes: list[tuple[int, int]]) -> str:
    counts = Counter(sizes)
    return ", ".join(f"{w}x{h} ({n})" for (w, h), n in sorted(counts.items()))


def describe_mvsnet(root: Path, depth_line: str, pair: Path | None, num_sources: int) -> tuple[str, list]:
    """The description of a scene of any layout read as it is (MVSNet, IDR / NeuS, NeRF) and its problems."""
    from m3vsnet.runtime.layouts.scenes import LAYOUT_NAMES, read_scene, scene_layout

    layout = LAYOUT_NAMES.get(scene_layout(root) or "mvsnet")
    scene = read_scene(root, depth_line=depth_line, strict=False, pair_path=pair)
    rows = []
    for view_id in scene.view_ids:
        view = scene.views[view_id]
        cam = view.cam
        far = cam.depth_max if cam.depth_max is not None else (
            cam.depth_min + cam.depth_interval * (cam.depth_num - 1) if cam.depth_num else None)
        interval = cam.depth_interval if cam.depth_interval > 0 else (
            (far - cam.depth_min) / (cam.depth_num - 1) if far is not None and cam.depth_num else None)
        rows.append([str(view_id), view.image_path.name, f"{view.size[0]}x{view.size[1]}",
                     f"{cam.depth_min:.4g}", "-" if far is None else f"{far:.4g}",
                     "-" if cam.depth_num is None else str(cam.depth_num),
                     "-" if interval is None else f"{interval:.4g}",
                     _sources_cell(scene.sources(view_id, num_sources))])
    entries = scene.pairs
    counts = [len(v) for v in entries.values()]
    with_self = sum(1 for ref, v in entries.items() if any(src == ref for src, _ in v))
    no_entry = [v for v in scene.view_ids if v not in entries]
    few = [v for v in scene.view_ids if len(scene.sources(v, num_sources)) == 0]
    pair_text = "none"
    if counts:
        listed = str(min(counts)) if min(counts) == max(counts) else f"{min(counts)}..{max(counts)}"
        pair_text = f"{len(entries)} entries, {listed} sources listed per view"
    if with_self:
        pair_text += f", {with_self} list the reference itself (skipped)"
    fields = [("scene", f"{root}  ({layout})"),
              ("views", f"{len(scene.views)} valid" + (f", {len(scene.problems)} problems" if scene.problems else "")),
              ("image sizes", _sizes([v.size for v in scene.views.values()]) or "-"),
              ("pairs", pair_text)]
    if scene.views:
        near = min(v.cam.depth_min for v in scene.views.values())
        fars = [float(r[4]) for r in rows if r[4] != "-"]
        fields.append(("depth range", f"{near:.6g} .. {max(fars):.6g}" if fars else f"{near:.6g} .. ?"))
    if no_entry:
        fields.append(("no pair entry", " ".join(map(str, no_entry))))
    if few:
        fields.append(("no sources", " ".join(map(str, few))))
    text = format_fields(fields)
    if rows:
        text += "\n\n" + format_table(["view", "image", "size", "depth_min", "depth_max", "D", "interval",
                                       f"sources (best {num_sources})"], rows, right={0, 3, 4, 5, 6})
    return text, scene.problems


def describe_colmap(root: Path, num_sources: int) -> tuple[str, list]:
    """The description of a COLMAP project (what ``convert`` would write) and its problems."""
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.formats.images import stored_size
    from m3vsnet.runtime.layouts.colmap import find_images_dir, read_model
    from m3vsnet.runtime.sources.views import plan_views

    model = read_model(root)
    views = plan_views(model)
    images_dir = find_images_dir(root, model.path)
    problems = []
    if not images_dir.is_dir():
        problems.append(InputError("images folder of the COLMAP project is missing", images_dir))
    rows = []
    for view in views:
        image_file = images_dir / view.image.name
        if images_dir.is_dir() and not image_file.is_file():
            problems.append(InputError("image file named by the COLMAP model is missing", image_file))
        elif image_file.is_file():
            try:
                height, width = stored_size(image_file)
            except InputError as err:
                problems.append(err)
            else:
                if (width, height) != (view.camera.width, view.camera.height):
                    problems.append(InputError(f"the image is {width}x{height} but its COLMAP camera "
                                               f"{view.camera.camera_id} is {view.camera.width}x{view.camera.height}",
                                               image_file))
        for message in view.problems:
            problems.append(InputError(f"image {view.image.image_id} ({view.image.name}) {message}",
                                       model.path / f"images.{'bin' if model.format == 'binary' else 'txt'}"))
        near, far = view.depth_range if view.depth_range else (None, None)
        rows.append([str(view.view_id), view.image.name, f"{view.camera.camera_id} {view.camera.model}",
                     f"{view.camera.width}x{view.camera.height}", str(view.num_points),
                     "-" if near is None else f"{near:.4g}", "-" if far is None else f"{far:.4g}",
                     _sources_cell([s for s, _ in view.sources[:num_sources]])])
    models = Counter(c.model for c in model.cameras.values())
    tracks = [len(t) for t in model.points.tracks]
    fields = [("project", f"{root}  (COLMAP, {model.format} model in {model.path})"),
              ("cameras", f"{len(model.cameras)}: " + ", ".join(f"{m} ({n})" for m, n in sorted(models.items()))),
              ("images", f"{len(model.images)} registered, images in {images_dir}"),
              ("points", f"{len(model.points)}" + (f", mean track length {sum(tracks) / len(tracks):.2f}"
                                                   if tracks else "")),
              ("image sizes", _sizes([(v.camera.width, v.camera.height) for v in views]) or "-")]
    text = format_fields(fields)
    if rows:
        text += "\n\n" + format_table(["view", "image", "camera", "size", "points", "depth_min", "depth_max",
                                       f"sources (best {num_sources})"], rows, right={0, 4, 5, 6})
    return text, problems


def describe_model(path: Path) -> str:
    """An exported model: D, views, network, fusion threshold, where it came from and its verification."""
    import json

    from m3vsnet.runtime.engine.model import INT8_HEAD, DepthModel, describe_precision_error

    model = DepthModel(path, threads=1)
    info = model.info
    lines = [info.describe()]
    if info.confidence_threshold is None:
        lines.append("fusion confidence threshold: none stored (fusion uses its preset's, dtu: 0.8)")
    else:
        lines.append(f"fusion confidence threshold: {info.confidence_threshold:g} (measured on validation scenes)")
    verification = json.loads(info.metadata.get("verification") or "{}")
    for case in verification.get("cases", []):
        lines.append(f"verified at {case['width']}x{case['height']} N={case['num_views']}: depth relative error "
                     f"{case['depth_rel_error']:.1e} against PyTorch")
    errors = json.loads(info.metadata.get("precision_errors") or "{}")
    for key, measured in sorted(errors.items()):
        if "@" in key or not any(other.startswith(key + "@") for other in errors):  # each engine once
            lines.append(describe_precision_error(key.replace("@", " on "), measured))
    carried = json.loads(info.metadata.get("precision_errors_carried") or "{}")
    if carried:
        names = ", ".join(sorted({key.split("@")[0] for key in carried.get("entries", [])}))
        lines.append(f"({names} measured at an earlier export of the same checkpoint and head: {carried.get('from', '?')})")
    if INT8_HEAD not in info.metadata:
        lines.append("no int8 head (--precision int8 needs one: m3vsnet quantize MODEL.onnx)")
    return "\n".join(lines) + "\n\n" + describe_graph_io(model.session, info)


def _meaning(text: str) -> str:
    """A metadata description less its leading ``(shape) type:`` (the table gives those)."""
    head, colon, rest = text.partition(": ")
    return rest if colon and head.startswith("(") else text


def describe_graph_io(session, info) -> str:
    """The whole graph's inputs and outputs: name, shape (D filled in), type, units and meaning."""
    import json

    from m3vsnet.runtime.engine.model import GRAPH_IO

    docs = {}
    for key in ("inputs", "outputs"):
        try:
            docs.update(json.loads(info.metadata.get(key) or "{}"))
        except json.JSONDecodeError:
            pass
    text = []
    for title, values in (("inputs", session.get_inputs()), ("outputs", session.get_outputs())):
        rows = []
        for value in values:
            shape, units = GRAPH_IO.get(value.name, (str(value.shape), "-"))
            rows.append([value.name, shape.replace("D)", f"D={info.depth_num})"),
                         value.type.replace("tensor(", "").rstrip(")").replace("float", "float32"),
                         units, _meaning(docs.get(value.name, "-"))])
        text.append(format_table([title, "shape", "type", "units", "meaning"], rows))
    where = (f"N views (the reference first; N={info.num_views})" if info.num_views
             else "N >= 2 views (the reference first)")
    return (f"whole graph: {where}, H and W the input size (multiples of {info.size_multiple}), "
            f"depth maps at 1/{info.depth_scale}\n" + "\n\n".join(text))


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.layouts.colmap import is_colmap_project
    from m3vsnet.runtime.layouts.scenes import is_scene
    from m3vsnet.runtime.sources.video import is_video_file

    root: Path = args.scene
    if root.suffix.lower() == ".onnx" and root.is_file():
        print(describe_model(root))
        return 0
    if is_video_file(root):
        from m3vsnet.runtime.cli.keyframe_options import keyframe_rule
        from m3vsnet.runtime.cli.video_info import describe_video

        fields, problems = describe_video(root, keyframe_rule(args))
        return print_description(format_fields(fields), problems)
    if not root.is_dir():
        raise InputError("is a file, not a scene folder nor a video (mp4, mov, m4v, avi, mkv, webm)"
                         if root.exists() else "scene folder does not exist", root)
    if is_scene(root):
        text, problems = describe_mvsnet(root, args.depth_line, args.pair, args.sources)
    elif is_colmap_project(root):
        text, problems = describe_colmap(root, args.sources)
    else:
        from m3vsnet.runtime.layouts.colmap import find_model_dir

        if (root / "sparse").is_dir():
            find_model_dir(root)  # says what the sparse model lacks (e.g. cameras.txt)
        raise InputError("neither an MVSNet-layout scene (images/, cams/), an IDR / NeuS scene (image/, cameras.npz), "
                         "a NeRF scene (transforms.json) nor a COLMAP project (sparse/)", root)
    return print_description(text, problems)


def print_description(text: str, problems: list) -> int:
    """The description on stdout, each problem as one line on stderr; the exit status (2: problems)."""
    print(text)
    if problems:
        print(f"\n{len(problems)} problem{'s' if len(problems) != 1 else ''} found", file=sys.stdout)
        sys.stdout.flush()
        for problem in problems:
            print(f"m3vsnet info: problem: {problem}", file=sys.stderr)
        return 2
    return 0
