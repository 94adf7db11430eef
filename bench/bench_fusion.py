"""Fusion speed: m3vsnet's vectorised fusion against a plain per-view-loop fusion (bench/reference_fusion.py).

Data: the analytic sphere-on-plane scene of tests/conftest_fusion.py with 49 views, depth maps of
400x296 ray-cast at the depth maps' cameras, images of 1600x1184 (JPEG, like the DTU test set),
depth noise (0.3 mm), 2 % outliers and low-confidence patches (``--case noisy``), or exact depth
(``--case exact``: about 2.9 M fused points, where the cloud preview's cost shows); 10 sources per view.
``--images png`` writes the images as PNG (which cannot be decoded at reduced size) instead.

Both sides do the same job end to end on the same run folder: read cameras, pair.txt, depth,
confidence and images, filter (photometric 0.8, 1 px, 0.01, 3 views), fuse, colour, write a PLY
of x y z red green blue.  m3vsnet is timed twice: doing exactly that, and with its default
output, which adds normals (estimated from the depth maps and written as nx ny nz), and as ``m3vsnet
fuse`` runs by default (normals and the cloud preview, ``fuse_and_write``).  The masks of both are
compared at equal thresholds.
``--command`` also times the whole ``m3vsnet fuse RUN`` command in a fresh process (imports, loading,
fusion, the PLY, the preview and the report, as a user runs it: BLAS and OpenCV at their default
thread counts, the images decoded on every core), alternating with the others, on the run as it is
(images only, like depth maps from another tool) and, for PNG images, on the run as ``m3vsnet infer``
writes it (PNG images and ``colors/``, each view's colours at the depth map's pixels, which fusion reads
instead of the images).
The in-process sides run on one thread (OpenCV's and BLAS's pools set to 1).  Wall-clock and CPU seconds are
both reported: on a shared machine the CPU time is the steadier measure of the work done.

    OMP_NUM_THREADS=1 python bench/bench_fusion.py [--case noisy|exact|both] [--images jpg|png] [--command] [--data DIR] [--repeat 3] [--reference-repeat 1]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "bench"))

from conftest_fusion import write_analytic_run  # noqa: E402
from reference_fusion import reference_fusion  # noqa: E402

from m3vsnet.fusion.consistency import filter_depth_map  # noqa: E402
from m3vsnet.fusion.fuse import fuse_and_write, fuse_run
from m3vsnet.fusion.loading import load_run
from m3vsnet.fusion.options import FusionOptions  # noqa: E402
from m3vsnet.runtime.formats.images import depth_colors_map, read_image, write_image  # noqa: E402
from m3vsnet.runtime.formats.pairfile import select_sources  # noqa: E402
from m3vsnet.runtime.formats.pfm import read_pfm  # noqa: E402
from m3vsnet.runtime.formats.runfolder import colors_path  # noqa: E402
from m3vsnet.runtime.formats.ply import write_ply  # noqa: E402


def ensure_scene(data: Path, exact: bool = False, suffix: str = ".jpg") -> Path:
    if (data / "pair.txt").is_file() and len(list((data / "images").glob(f"*{suffix}"))) == 49:
        return data
    print(f"writing the 49-view scene to {data} (once) ...", file=sys.stderr)
    write_analytic_run(data, num_views=49, depth_size=(400, 296), image_scale=4, focal_ratio=1.8, num_sources=10,
                       noise_std=0.0 if exact else 0.3, outlier_fraction=0.0 if exact else 0.02,
                       low_confidence=not exact, seed=7, image_suffix=suffix, gt_points=False)
    return data


def fuse_command(run_dir: Path, out: Path) -> tuple[float, float]:
    """The whole ``m3vsnet fuse`` command in a fresh process, as a user runs it (the environment without
    the benchmark's one-thread settings): its wall and CPU seconds."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    for name in ("proc.ply", "proc.png"):
        (out / name).unlink(missing_ok=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "m3vsnet", "fuse", str(run_dir), "--out", str(out / "proc.ply"),
                    "--preview", str(out / "proc.png"), "--quiet", "--photometric", "0.8"], check=True, env=env,
                   stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def with_color_pictures(run_dir: Path) -> Path:
    """The same run as ``m3vsnet infer`` writes it: RUN-colors/ links to the run's folders and files and adds
    ``colors/``, each view's picture made by the function the run writer uses
    (:func:`~m3vsnet.runtime.formats.images.depth_colors_map`); made once."""
    out = run_dir.with_name(run_dir.name + "-colors")
    if (out / "colors").is_dir() and len(list((out / "colors").glob("*.png"))) == 49:
        return out
    out.mkdir(exist_ok=True)
    for entry in run_dir.iterdir():
        if not (out / entry.name).exists():
            (out / entry.name).symlink_to(entry.resolve())
    for image in sorted((run_dir / "images").iterdir()):
        depth_shape = read_pfm(run_dir / "depth" / f"{image.stem}.pfm").shape
        write_image(colors_path(out, int(image.stem)), depth_colors_map(read_image(image), depth_shape))
    return out


def image_suffix(run_dir: Path) -> str:
    """The suffix of the run's images (lower case)."""
    return next((run_dir / "images").iterdir()).suffix.lower()


def fast_fusion(run_dir: Path, out_ply: Path, options: FusionOptions) -> int:
    cloud = fuse_run(run_dir, options, progress=False)
    write_ply(out_ply, cloud)
    return len(cloud)


def fast_masks(run_dir: Path, options: FusionOptions) -> dict[int, np.ndarray]:
    views, pairs = load_run(run_dir, options)
    masks = {}
    for ref_id, ref in views.items():
        sources = select_sources(pairs, ref_id, options.num_sources, set(views))
        masks[ref_id] = filter_depth_map(ref.depth, ref.camera, [(views[s].depth, views[s].camera) for s in sources],
                                         ref.confidence, options.photometric, options.geo_pixel, options.geo_depth,
                                         options.geo_views).mask
    return masks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", choices=("noisy", "exact", "both"), default="both")
    parser.add_argument("--images", choices=("jpg", "png"), default="jpg", help="the scene's image format")
    parser.add_argument("--command", action="store_true",
                        help="also time the whole `m3vsnet fuse` command in a fresh process")
    parser.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "m3vsnet-bench-fusion-49",
                        help="scene folder (the exact case uses DATA-exact)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the fast fusion (best is reported)")
    parser.add_argument("--reference-repeat", type=int, default=1,
                        help="runs of the reference, alternating with the fast ones (best is reported)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    for case in (("noisy", "exact") if args.case == "both" else (args.case,)):
        data = args.data if case == "noisy" else args.data.with_name(args.data.name + "-exact")
        data = data if args.images == "jpg" else data.with_name(data.name + "-png")
        bench_case(ensure_scene(data, exact=case == "exact", suffix=f".{args.images}"), case, args.repeat,
                   args.reference_repeat, args.command)
        print()
    return 0


def load_average() -> str:
    """The 1-minute load average now (the machine may be shared)."""
    return f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "unknown"


def bench_case(run_dir: Path, case: str, repeat: int, reference_repeat: int = 1, command: bool = False) -> None:
    options = FusionOptions(photometric=0.8, geo_pixel=1.0, geo_depth=0.01, geo_views=3, num_sources=10)
    load_before = load_average()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fast_times, fast_cpu, count = [], [], 0
        plain_times, plain_cpu = [], []
        cli_times, cli_cpu = [], []
        process_times, process_cpu = [], []
        pictures_times, pictures_cpu = [], []
        # `m3vsnet infer` writes PNG images and their colors/; a JPEG run is not one it writes
        pictures_run = with_color_pictures(run_dir) if command and image_suffix(run_dir) == ".png" else None
        plain_options = replace(options, normals=False)

        def time_fast() -> int:
            # Every side writes a fresh file, as the reference does (replacing an existing 80 MB PLY
            # costs the kernel tens of milliseconds that are not fusion's).
            for name in ("fast.ply", "plain.ply", "cli.ply", "cli.png"):
                (tmp / name).unlink(missing_ok=True)
            started, started_cpu = time.perf_counter(), time.process_time()
            points = fast_fusion(run_dir, tmp / "fast.ply", options)
            fast_times.append(time.perf_counter() - started)
            fast_cpu.append(time.process_time() - started_cpu)
            started, started_cpu = time.perf_counter(), time.process_time()
            fast_fusion(run_dir, tmp / "plain.ply", plain_options)
            plain_times.append(time.perf_counter() - started)
            plain_cpu.append(time.process_time() - started_cpu)
            started, started_cpu = time.perf_counter(), time.process_time()
            fuse_and_write(run_dir, options, out=tmp / "cli.ply", preview=tmp / "cli.png", progress=False)
            cli_times.append(time.perf_counter() - started)
            cli_cpu.append(time.process_time() - started_cpu)
            if command:
                wall, cpu = fuse_command(run_dir, tmp)
                process_times.append(wall)
                process_cpu.append(cpu)
                if pictures_run is not None:
                    wall, cpu = fuse_command(pictures_run, tmp)
                    pictures_times.append(wall)
                    pictures_cpu.append(cpu)
            return points

        # The reference and the fast runs alternate, so both see the machine's load of the moment; the
        # best of each is reported.
        reference_times, reference_cpus = [], []
        time_fast()
        for round_ in range(max(repeat - 1, 1)):
            if round_ < max(reference_repeat, 1):
                (tmp / "reference.ply").unlink(missing_ok=True)
                started, started_cpu = time.perf_counter(), time.process_time()
                reference, _ = reference_fusion(run_dir, tmp / "reference.ply", options.photometric,
                                                options.geo_pixel, options.geo_depth, options.geo_views,
                                                options.num_sources)
                reference_times.append(time.perf_counter() - started)
                reference_cpus.append(time.process_time() - started_cpu)
            count = time_fast()
        reference_seconds, reference_cpu = min(reference_times), min(reference_cpus)
        fast_seconds, fast_cpu_seconds = min(fast_times), min(fast_cpu)
        plain_seconds, plain_cpu_seconds = min(plain_times), min(plain_cpu)
    ours = fast_masks(run_dir, options)
    pixels = sum(m.size for m in reference.values())
    identical = sum(int((reference[v] == ours[v]).sum()) for v in reference) / pixels
    union = sum(int((reference[v] | ours[v]).sum()) for v in reference)
    common = sum(int((reference[v] & ours[v]).sum()) for v in reference)
    worst_view = min(float((reference[v] == ours[v]).mean()) for v in reference)
    ref_points = sum(int(m.sum()) for m in reference.values())
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    suffix = next(run_dir.glob("images/*")).suffix.lstrip(".").upper()
    print(f"fusion of 49 views, {case} depth 400x296, {suffix} images 1600x1184, 10 sources each "
          f"(both sides in this process: OMP_NUM_THREADS={threads}, OpenCV threads {cv2.getNumThreads()}; "
          f"{os.cpu_count()} cores; load average {load_before} before, {load_average()} after)")
    print()
    print("| implementation | wall s | CPU s | points | speed-up (wall / CPU) |")
    print("|---|---|---|---|---|")
    print(f"| per-view loop (bench/reference_fusion.py, best of {len(reference_times)}) | {reference_seconds:.2f} | {reference_cpu:.2f} | {ref_points} "
          f"| 1.0x / 1.0x |")
    print(f"| m3vsnet, x y z r g b like the reference (best of {len(plain_times)}) | {plain_seconds:.2f} | "
          f"{plain_cpu_seconds:.2f} | {count} | {reference_seconds / plain_seconds:.1f}x / "
          f"{reference_cpu / plain_cpu_seconds:.1f}x |")
    print(f"| m3vsnet, with normals (best of {len(fast_times)}) | {fast_seconds:.2f} | {fast_cpu_seconds:.2f} "
          f"| {count} | {reference_seconds / fast_seconds:.1f}x / {reference_cpu / fast_cpu_seconds:.1f}x |")
    cli_seconds, cli_cpu_seconds = min(cli_times), min(cli_cpu)
    print(f"| `m3vsnet fuse` default: normals and the cloud preview (best of {len(cli_times)}) | {cli_seconds:.2f} | "
          f"{cli_cpu_seconds:.2f} | {count} | {reference_seconds / cli_seconds:.1f}x / "
          f"{reference_cpu / cli_cpu_seconds:.1f}x |")
    results = [("like the reference", plain_seconds, plain_cpu_seconds),
               ("with normals", fast_seconds, fast_cpu_seconds), ("m3vsnet fuse default", cli_seconds, cli_cpu_seconds)]
    if process_times:
        wall, cpu = min(process_times), min(process_cpu)
        print(f"| the whole `m3vsnet fuse` command, a fresh process, every core (best of {len(process_times)}) | "
              f"{wall:.2f} | {cpu:.2f} | {count} | {reference_seconds / wall:.1f}x / {reference_cpu / cpu:.1f}x |")
    if pictures_times:
        wall, cpu = min(pictures_times), min(pictures_cpu)
        print(f"| the whole command on the run as `m3vsnet infer` writes it (with colors/; best of "
              f"{len(pictures_times)}) | {wall:.2f} | {cpu:.2f} | {count} | {reference_seconds / wall:.1f}x / "
              f"{reference_cpu / cpu:.1f}x |")
    print()
    print(f"masks: {100 * identical:.3f}% of pixels identical (worst view {100 * worst_view:.3f}%), "
          f"kept pixels in common / in either: {100 * common / max(union, 1):.3f}%")
    for name, wall, cpu in results:
        met = min(reference_seconds / wall, reference_cpu / cpu) >= 10 and identical >= 0.99
        print(f"target (>= 10x in wall and CPU time, >= 99% identical masks), {name}: {'met' if met else 'NOT met'}")
    if pictures_times:
        same = np.array_equal(fuse_run(run_dir, options, progress=False).colors,
                              fuse_run(with_color_pictures(run_dir), options, progress=False).colors)
        print(f"colours read from colors/ equal those sampled from the images: {'yes' if same else 'NO'}")
    for name, times in (("the whole `m3vsnet fuse` command", process_times),
                        ("the whole command with colors/", pictures_times)):
        if times:
            met = reference_seconds / min(times) >= 10 and identical >= 0.99
            print(f"target (>= 10x in wall time, >= 99% identical masks), {name}: {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    raise SystemExit(main())
