"""Structure from motion for a plain folder of photos, through pycolmap on the CPU.

The stages are COLMAP's own, kept apart: SIFT feature extraction, feature matching (exhaustive or
sequential), incremental mapping (the largest model is kept), and undistortion to pinhole cameras.
The result is a COLMAP project (``images/`` + ``sparse/``) that :func:`m3vsnet.runtime.sources.convert.
convert_colmap` turns into an MVSNet-layout scene; :func:`images_to_scene` does both.

pycolmap is the optional ``[sfm]`` extra: it is imported inside the functions that need it, so this
module imports (and :func:`similarity_align` works) without it. Torch is never imported.

Layout of ``work_dir`` after :func:`run_sfm`::

    database.db        features and matches
    sparse/0/          the largest reconstruction, as mapped (original camera model)
    dense/images/      undistorted images (pinhole cameras)
    dense/sparse/      the same reconstruction with PINHOLE cameras  <- the returned project is dense/
    sfm.json           summary (images found, registered, unregistered names, options, stage times);
                       written last, so its presence marks a finished run (``resume=True`` reuses it)
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.images import IMAGE_SUFFIXES, exif_rotated, is_image_file, read_image
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM
from m3vsnet.runtime.sources.convert import convert_colmap

log = logging.getLogger("m3vsnet")

#: Fewest images SfM is attempted on, and fewest it must register for a usable scene.
MIN_IMAGES = 3
#: Smallest longer side accepted for ``max_image_size`` (SIFT needs a few octaves).
MIN_IMAGE_SIZE = 64
MATCHERS = ("exhaustive", "sequential")
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
SUMMARY_NAME = "sfm.json"
INSTALL_HINT = "structure from motion needs pycolmap: pip install 'm3vsnet[sfm]'"


def _import_pycolmap(path: Path):
    """pycolmap, or an InputError saying how to install it."""
    try:
        import pycolmap  # noqa: PLC0415 (optional extra, imported lazily)
    except ImportError as err:
        raise InputError(f"{INSTALL_HINT} ({err})", path) from None
    return pycolmap


def list_images(image_dir: Path) -> list[str]:
    """Names of the image files directly in ``image_dir`` (sorted; dot-files skipped)."""
    if not image_dir.is_dir():
        raise InputError("image folder is missing (or is not a folder)", image_dir)
    return sorted(p.name for p in image_dir.iterdir() if is_image_file(p))


def _readable_images(image_dir: Path, names: list[str]) -> tuple[list[str], dict[str, str], set[tuple[int, int]]]:
    """Split ``names`` into readable images and unreadable ones (name -> reason); also the sizes seen."""
    readable: list[str] = []
    unreadable: dict[str, str] = {}
    sizes: set[tuple[int, int]] = set()
    for name in names:
        try:
            height, width = read_image(image_dir / name).shape[:2]
        except InputError as err:
            unreadable[name] = err.message
            continue
        readable.append(name)
        sizes.add((width, height))
    return readable, unreadable, sizes


@contextlib.contextmanager
def _colmap_log_level(pycolmap, verbose: bool) -> Iterator[None]:
    """Silence COLMAP's own (glog) log unless ``verbose``; restore the level after.

    Its failures still arrive, as exceptions or empty results, and become InputErrors here.
    """
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 3
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _stage_bar(progress: bool, total: int):
    return tqdm(total=total, desc="sfm", unit="stage", file=sys.stderr, disable=not progress,
                bar_format="{desc}: {n_fmt}/{total_fmt} stages [{elapsed}] {postfix}")


def run_sfm(
    image_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    *,
    max_image_size: int = 1600,
    camera_model: str = "SIMPLE_RADIAL",
    single_camera: bool = True,
    matcher: str = "exhaustive",
    max_num_features: int = 8192,
    refine_principal_point: bool = False,
    num_threads: int = -1,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    verbose: bool = False,
) -> Path:
    """Run COLMAP's sparse pipeline on the CPU on the photos in ``image_dir``; return the project dir.

    ``max_image_size`` caps the longer side used for features and for the undistorted images.
    ``single_camera`` shares one camera (intrinsics) between all photos when they are all the same
    size (else one camera per photo). ``matcher`` is ``"exhaustive"`` (all pairs; a few hundred
    photos at most) or ``"sequential"`` (video-like order, neighbours by file name).
    ``refine_principal_point`` lets bundle adjustment move the principal point off the image centre
    (COLMAP keeps it fixed by default: it is poorly constrained for ordinary photos; refine it for
    crops or rectified images whose principal points differ from view to view).
    The returned folder (``work_dir/dense``) holds ``images/`` and ``sparse/`` with PINHOLE cameras.
    Raises :class:`InputError` (naming ``image_dir``) for fewer than 3 readable images, or when fewer
    than 3 images are registered.
    """
    image_dir = Path(image_dir)
    work_dir = Path(work_dir)
    _check_options(image_dir, matcher, camera_model, max_image_size)
    project = work_dir / "dense"
    summary_path = work_dir / SUMMARY_NAME
    if resume and summary_path.is_file() and (project / "sparse").is_dir():
        return project
    names = list_images(image_dir)
    readable, unreadable, shared_camera = _usable_images(image_dir, names, single_camera)
    pycolmap = _import_pycolmap(image_dir)
    database, mapping_dir, sparse_dir = _fresh_workspace(work_dir, project, summary_path)
    options = {"max_image_size": max_image_size, "camera_model": camera_model, "single_camera": shared_camera,
               "matcher": matcher, "max_num_features": max_num_features,
               "refine_principal_point": refine_principal_point, "seed": seed}
    cpu = pycolmap.Device.cpu
    times: dict[str, float] = {}
    bar = _stage_bar(progress, 4)
    try:
        with _colmap_log_level(pycolmap, verbose):
            pycolmap.set_random_seed(seed)
            with _stage(bar, times, "features", f"features ({len(readable)} images)"):
                _extract_features(pycolmap, database, image_dir, readable, options, num_threads, cpu)
            with _stage(bar, times, "matching", f"matching ({matcher})"):
                _match_features(pycolmap, database, matcher, num_threads, cpu)
            with _stage(bar, times, "mapping", "incremental mapping"):
                models = _map(pycolmap, database, image_dir, mapping_dir, num_threads, seed, refine_principal_point)
            best = _keep_largest(models, mapping_dir, sparse_dir, len(readable), matcher, image_dir)
            with _stage(bar, times, "undistortion", "undistortion"):
                undistort = pycolmap.UndistortCameraOptions()
                undistort.max_image_size = max_image_size
                pycolmap.undistort_images(project, sparse_dir, image_dir, output_type="COLMAP",
                                          undistort_options=undistort, num_threads=num_threads)
    except InputError:
        raise
    except (RuntimeError, ValueError) as err:
        # COLMAP's own failures (a broken database, an image it cannot decode...): one line, no traceback.
        raise InputError(f"structure from motion failed: {err}", image_dir) from None
    finally:
        bar.close()
    summary = _summary(image_dir, names, readable, unreadable, models, best, options, times, pycolmap.__version__)
    if summary["unregistered"]:
        log.warning("%s: %d image(s) not registered: %s", image_dir, len(summary["unregistered"]),
                    ", ".join(summary["unregistered"]))
    atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    return project


def _check_options(image_dir: Path, matcher: str, camera_model: str, max_image_size: int) -> None:
    """:class:`InputError` for an unknown matcher or camera model, or too small a ``max_image_size``."""
    if matcher not in MATCHERS:
        raise InputError(f"unknown matcher {matcher!r}; choose one of {', '.join(MATCHERS)}", image_dir)
    if camera_model not in CAMERA_MODELS:
        raise InputError(f"unknown camera model {camera_model!r}; choose one of {', '.join(CAMERA_MODELS)}",
                         image_dir)
    if max_image_size < MIN_IMAGE_SIZE:
        raise InputError(f"max_image_size must be at least {MIN_IMAGE_SIZE} pixels, not {max_image_size}",
                         image_dir)


def _usable_images(image_dir: Path, names: list[str], single_camera: bool
                   ) -> tuple[list[str], dict[str, str], bool]:
    """The readable images among ``names``, the unreadable ones (name -> reason) and whether they can
    share one camera; :class:`InputError` when fewer than :data:`MIN_IMAGES` are readable."""
    if len(names) < MIN_IMAGES:
        raise InputError(f"structure from motion needs at least {MIN_IMAGES} images, found {len(names)}"
                         f" (image files: {' '.join(IMAGE_SUFFIXES)})", image_dir)
    readable, unreadable, sizes = _readable_images(image_dir, names)
    if not readable:
        raise InputError(f"none of the {len(names)} image files could be read", image_dir)
    if len(readable) < MIN_IMAGES:
        raise InputError(f"structure from motion needs at least {MIN_IMAGES} readable images, only "
                         f"{len(readable)} of {len(names)} could be read "
                         f"(unreadable: {', '.join(sorted(unreadable))})", image_dir)
    if unreadable:
        log.warning("%s: skipping %d unreadable image(s): %s", image_dir, len(unreadable),
                    ", ".join(sorted(unreadable)))
    rotated = [name for name in readable if exif_rotated(image_dir / name)]
    if rotated:
        log.warning("%s: %d photo(s) carry an EXIF rotation (%s%s); they are used as stored, unrotated, for the "
                    "cameras and the images alike, so the outputs look turned against a photo viewer", image_dir,
                    len(rotated), ", ".join(rotated[:3]), ", ..." if len(rotated) > 3 else "")
    shared_camera = single_camera and len(sizes) == 1
    if single_camera and not shared_camera:
        log.warning("%s: the images have %d different sizes; using one camera per image instead of "
                    "one shared camera", image_dir, len(sizes))
    return readable, unreadable, shared_camera


def _fresh_workspace(work_dir: Path, project: Path, summary_path: Path) -> tuple[Path, Path, Path]:
    """``work_dir`` emptied of an earlier run's results; returns the database, mapping and model paths."""
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    mapping_dir = work_dir / ".mapping"
    summary_path.unlink(missing_ok=True)
    # A fresh run: features from an earlier, different run must not leak into this one.
    for stale in (database, mapping_dir, work_dir / "sparse", project):
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    return database, mapping_dir, work_dir / "sparse" / "0"


@contextlib.contextmanager
def _stage(bar, times: dict[str, float], key: str, label: str) -> Iterator[None]:
    """One SfM stage: shown on the bar as ``label``, its seconds recorded as ``times[key]`` once it is done."""
    start = time.perf_counter()
    bar.set_postfix_str(label)
    yield
    times[key] = time.perf_counter() - start
    bar.update()


def _extract_features(pycolmap, database: Path, image_dir: Path, readable: list[str], options: dict,
                      num_threads: int, device) -> None:
    """SIFT features of the readable images into the database (one camera, or one per image)."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.max_image_size = options["max_image_size"]
    extraction.num_threads = num_threads
    extraction.sift.max_num_features = options["max_num_features"]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options["camera_model"]
    pycolmap.extract_features(
        database, image_dir, image_names=readable,
        camera_mode=pycolmap.CameraMode.SINGLE if options["single_camera"] else pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader, extraction_options=extraction, device=device)


def _match_features(pycolmap, database: Path, matcher: str, num_threads: int, device) -> None:
    """Feature matches of every pair (exhaustive) or of neighbours in file-name order (sequential)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = num_threads
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=matching, device=device)
    else:
        pycolmap.match_sequential(database, matching_options=matching, device=device)


def _map(pycolmap, database: Path, image_dir: Path, mapping_dir: Path, num_threads: int, seed: int,
         refine_principal_point: bool) -> dict:
    """COLMAP's incremental mapping: every reconstruction it makes, by index."""
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = num_threads
    mapping.random_seed = seed
    mapping.ba_use_gpu = False
    mapping.ba_refine_principal_point = refine_principal_point
    # Small sets (a handful of photos) are still worth a model.
    mapping.min_model_size = MIN_IMAGES
    mapping_dir.mkdir(parents=True)
    return pycolmap.incremental_mapping(database, image_dir, mapping_dir, options=mapping)


def _keep_largest(models: dict, mapping_dir: Path, sparse_dir: Path, num_readable: int, matcher: str,
                  image_dir: Path):
    """The reconstruction with the most registered images, written to ``sparse_dir``; :class:`InputError`
    when it registers fewer than :data:`MIN_IMAGES`."""
    best = max(models.values(), key=lambda rec: rec.num_reg_images(), default=None)
    registered = 0 if best is None else best.num_reg_images()
    if registered < MIN_IMAGES:
        shutil.rmtree(mapping_dir, ignore_errors=True)
        hint = " (or use the exhaustive matcher)" if matcher == "sequential" else ""
        raise InputError(
            f"structure from motion registered {registered} of {num_readable} images "
            f"(at least {MIN_IMAGES} are needed); the photos need more overlap and texture{hint}",
            image_dir)
    sparse_dir.mkdir(parents=True)
    best.write(sparse_dir)
    shutil.rmtree(mapping_dir)
    return best


def _summary(image_dir: Path, names: list[str], readable: list[str], unreadable: dict[str, str], models: dict,
             best, options: dict, times: dict[str, float], version: str) -> dict[str, Any]:
    """What ``sfm.json`` records of a finished run."""
    registered_names = sorted(img.name for img in best.images.values() if img.has_pose)
    return {
        "image_dir": str(image_dir.resolve()),
        "images_found": len(names),
        "images_readable": len(readable),
        "unreadable": unreadable,
        "registered": len(registered_names),
        "unregistered": sorted(set(readable) - set(registered_names)),
        "models": len(models),
        "points3D": best.num_points3D(),
        "mean_reprojection_error_px": best.compute_mean_reprojection_error(),
        "options": options,
        "seconds": times,
        "pycolmap_version": version,
    }


def similarity_align(src_points: np.ndarray, dst_points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ scale * R @ src + t`` (Umeyama 1991); returns ``(scale, R, t)``.

    ``src_points`` and ``dst_points`` are ``(N, 3)`` corresponding points, N >= 3 and not collinear.
    ``R`` is a proper rotation (det +1), ``scale`` > 0.
    """
    src = np.asarray(src_points, dtype=np.float64)
    dst = np.asarray(dst_points, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"similarity_align needs two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    src_mean = src.mean(axis=0)
    dst_mean = dst.mean(axis=0)
    src_c = src - src_mean
    dst_c = dst - dst_mean
    src_var = (src_c ** 2).sum() / len(src)
    if src_var <= 0:
        raise ValueError("similarity_align: the source points all coincide")
    cov = dst_c.T @ src_c / len(src)
    u, sing, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(sing) @ sign) / src_var)
    translation = dst_mean - scale * rotation @ src_mean
    return scale, rotation, translation


def images_to_scene(
    image_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    work_dir: str | os.PathLike | None = None,
    max_image_size: int = 1600,
    camera_model: str = "SIMPLE_RADIAL",
    single_camera: bool = True,
    matcher: str = "exhaustive",
    num_threads: int = -1,
    seed: int = 0,
    max_sources: int = 10,
    depth_num: int = DEFAULT_DEPTH_NUM,
    margin: float = 0.25,
    image_format: str = "jpg",
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """A plain folder of photos to an MVSNet-layout scene at ``out_dir``: :func:`run_sfm`, then
    :func:`m3vsnet.runtime.sources.convert.convert_colmap` (depth ranges from the sparse points, view selection).

    The SfM workspace goes to ``work_dir`` (default ``out_dir/sfm``; scene loaders ignore it).
    The scene is scale-free: its units are those of the SfM reconstruction.
    ``resume=True`` reuses a finished SfM run and a finished conversion (``image_names.txt``,
    written last by the converter).
    """
    out = Path(out_dir)
    work = Path(work_dir) if work_dir is not None else out / "sfm"
    sfm_done = (work / SUMMARY_NAME).is_file()
    if resume and sfm_done and (out / "image_names.txt").is_file() and (out / "pair.txt").is_file():
        return out
    project = run_sfm(image_dir, work, max_image_size=max_image_size, camera_model=camera_model,
                      single_camera=single_camera, matcher=matcher, num_threads=num_threads, seed=seed,
                      resume=resume, progress=progress)
    # A fresh SfM run has new poses and view numbering: nothing converted earlier may survive.
    for stale in ("images", "cams"):
        if (out / stale).is_dir():
            shutil.rmtree(out / stale)
    for stale in ("pair.txt", "image_names.txt"):
        (out / stale).unlink(missing_ok=True)
    return convert_colmap(project, out, max_sources=max_sources, depth_num=depth_num, margin=margin,
                          image_format=image_format, progress=progress, into_existing=True)
