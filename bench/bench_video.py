"""Time per stage of ``m3vsnet reconstruct VIDEO`` on a rendered video, and the keyframe cap measured.

    python bench/record.py --out bench/results/video_1080p.json --json DIR/result.json -- \\
        python bench/bench_video.py --out DIR --json DIR/result.json

1. Renders a video of a synthetic scene (``m3vsnet.runtime.synthetic``) along a smooth camera path
   (``runtime/synthetic/path.py``): ``--seconds`` at ``--fps``, ``--size`` (default 30 s, 30 fps, 1920x1080;
   rendered at a third of that size and enlarged, ``--render-scale``), MPEG-4 (``mp4v``) through OpenCV's
   VideoWriter; its frames' true cameras are known.
2. Runs ``m3vsnet reconstruct`` on it in a process of its own (defaults, but ``--max-side`` for the depth
   maps) and reads the stages' seconds from the run's report.json: decoding and measuring every frame,
   writing the keyframes, structure from motion (sequential matching), the depth maps, fusion.
3. Scores the run: SfM camera centres against the true ones after a similarity alignment (Umeyama), as a
   share of the path's length, and the fused cloud's accuracy (mean distance to the exact surfaces,
   distances above 20 mm dropped) in that alignment.
4. The keyframe cap: for each ``--sweep`` N, the keyframes chosen with ``--frames N`` go through SfM
   alone (``--sweep-image-size`` pixels): registered keyframes, camera-centre error, seconds.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def render(out: Path, seconds: float, fps: float, size: tuple[int, int], seed: int, scale: int
           ) -> tuple[object, list, float]:
    """The video at ``out`` (made once), the true cameras of its frames, and the seconds rendering took.

    Frames are rendered at ``1 / scale`` of ``size`` and enlarged (bicubic) to it: the cameras of the
    enlarged frames are those of ``size`` exactly (OpenCV's resize aligns pixel areas, as the renderer's
    principal point ``(w - 1) / 2`` does)."""
    import cv2

    from m3vsnet.runtime.synthetic import SyntheticScene
    from m3vsnet.runtime.synthetic.path import camera_path, render_path, write_video

    width, height = size
    scene = SyntheticScene.from_seed(seed, "object", 10, aspect=height / width)
    count = round(seconds * fps)
    cams = camera_path(scene, count, width, height)
    small = camera_path(scene, count, width // scale, height // scale)
    start = time.perf_counter()
    if not out.is_file():
        partial = out.with_name("partial-" + out.name)
        frames = (cv2.resize(rgb, (width, height), interpolation=cv2.INTER_CUBIC) if scale > 1 else rgb
                  for rgb in render_path(scene, small, width // scale, height // scale))
        write_video(partial, frames, fps)
        partial.replace(out)
    return scene, cams, time.perf_counter() - start


def centre_error(scene_dir: Path, cams: list) -> tuple[float, tuple]:
    """Largest distance of an SfM camera centre from the true one after the similarity alignment, as a share of
    the true path's length; and the alignment ``(scale, R, t)``."""
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.sources.sfm import similarity_align
    from m3vsnet.runtime.sources.video_scene import keyframe_names

    names = keyframe_names(scene_dir)
    estimated = np.array([read_cam(scene_dir / "cams" / f"{view:08d}_cam.txt").center for view in names])
    true = np.array([cams[frame].center for frame in names.values()])
    alignment = similarity_align(estimated, true)
    scale, rot, trans = alignment
    path = np.linalg.norm(np.diff(np.array([c.center for c in cams]), axis=0), axis=1).sum()
    error = np.linalg.norm(scale * estimated @ rot.T + trans - true, axis=1).max()
    return float(error / path), alignment


def reconstruct(video: Path, out: Path, max_side: int | None) -> tuple[dict, float]:
    command = [sys.executable, "-m", "m3vsnet", "reconstruct", str(video), "--out", str(out), "--quiet"]
    if max_side:
        command += ["--max-side", str(max_side)]
    start = time.perf_counter()
    subprocess.run(command, check=True, cwd=REPO)
    wall = time.perf_counter() - start
    return json.loads((out / video.stem / "report.json").read_text()), wall


def cloud_accuracy(run_dir: Path, scene, alignment: tuple) -> dict:
    from m3vsnet.runtime.formats.ply import read_ply

    scale, rot, trans = alignment
    points = scale * read_ply(run_dir / "points.ply").points.astype(np.float64) @ rot.T + trans
    distance = scene.distance(points)
    kept = distance[distance <= 20.0]
    return {"points": int(len(points)), "accuracy_mm": float(kept.mean()) if len(kept) else None,
            "share_within_20mm": float(len(kept) / max(1, len(points)))}


def sweep(video: Path, out: Path, counts: list[int], cams: list, image_size: int) -> list[dict]:
    """SfM alone on the keyframes of each cap N."""
    from m3vsnet.runtime.sources.keyframes import SelectionRule, analyse_video, choose_keyframes
    from m3vsnet.runtime.sources.sfm import images_to_scene
    from m3vsnet.runtime.sources.video import write_frames

    info, stats = analyse_video(video, progress=False)
    rows = []
    for count in counts:
        selection = choose_keyframes(stats, SelectionRule(max_frames=count), where=str(video))
        scene_dir = out / f"frames{count}"
        write_frames(video, selection.frames, scene_dir / "frames", info, progress=False)
        start = time.perf_counter()
        images_to_scene(scene_dir / "frames", scene_dir, matcher="sequential", max_image_size=image_size,
                        progress=False)
        seconds = time.perf_counter() - start
        summary = json.loads((scene_dir / "sfm" / "sfm.json").read_text())
        error, _ = centre_error(scene_dir, cams)
        rows.append({"max_frames": count, "keyframes": len(selection.frames), "registered": summary["registered"],
                     "sfm_seconds": round(seconds, 2), "sfm_stage_seconds": summary["seconds"],
                     "centre_error_share_of_path": error})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> int:
    from m3vsnet.runtime.cli.argtypes import size_wxh

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="scratch folder (the video, the runs)")
    parser.add_argument("--json", type=Path, required=True, help="the results file to write")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--size", type=size_wxh, default=(1920, 1080))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--render-scale", type=int, default=3,
                        help="render at 1/S of --size and enlarge (the renderer's cost; the video is --size)")
    parser.add_argument("--max-side", type=int, default=640, help="reconstruct's --max-side (0: none)")
    parser.add_argument("--sweep", type=int, nargs="*", default=[20, 40, 80])
    parser.add_argument("--sweep-image-size", type=int, default=960)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    video = args.out / "capture.mp4"
    scene, cams, render_seconds = render(video, args.seconds, args.fps, args.size, args.seed, args.render_scale)
    print(f"video {video}: {len(cams)} frames rendered in {render_seconds:.1f} s", flush=True)
    report, wall = reconstruct(video, args.out / "run", args.max_side)
    run_dir = args.out / "run" / video.stem
    error, alignment = centre_error(run_dir / "scene", cams)
    record = json.loads((run_dir / "scene" / "video.json").read_text())
    result = {"video": {"frames": len(cams), "fps": args.fps, "size": list(args.size), "seconds": args.seconds,
                        "bytes": video.stat().st_size, "codec": "mp4v", "seed": args.seed,
                        "rendered_at": [args.size[0] // args.render_scale, args.size[1] // args.render_scale],
                        "render_seconds": round(render_seconds, 1)},
              "reconstruct": {"command": f"m3vsnet reconstruct capture.mp4 --out run --quiet --max-side {args.max_side}",
                              "wall_seconds": round(wall, 2), "stage_seconds": report["seconds"],
                              "views": report["views"], "points": report["points"],
                              "peak_memory_bytes": report["peak_memory_bytes"],
                              "input_size": report["inference"].get("input_size"),
                              "keyframes": record["frames"], "registered": len(record.get("registered", [])),
                              "sfm": json.loads((run_dir / "scene" / "sfm" / "sfm.json").read_text())["seconds"],
                              "centre_error_share_of_path": error,
                              "cloud": cloud_accuracy(run_dir, scene, alignment)}}
    print(json.dumps(result["reconstruct"], indent=1), flush=True)
    result["sweep"] = sweep(video, args.out / "sweep", args.sweep, cams, args.sweep_image_size)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
