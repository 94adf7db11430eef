"""A run's ``colors/`` pictures (the image's colour at each depth-map pixel, written with each view by
``infer``/``reconstruct``): fusion reads them instead of decoding the whole image and colours every point
exactly as the image gives it; a picture that is stale, of another size or broken is not used."""

from __future__ import annotations

import os

import numpy as np

from conftest_fusion import write_analytic_run
from m3vsnet.fusion.colors import COLORS_STALE_AFTER
from m3vsnet.fusion.fuse import fuse_run
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.formats.images import depth_colors_map, read_image, write_image
from m3vsnet.runtime.formats.runfolder import colors_path
from m3vsnet.runtime.synthetic import make_synthetic_scene


def _run_with_pictures(tmp_path, suffix: str = ".png"):
    run = tmp_path / "run"
    write_analytic_run(run, num_views=5, depth_size=(64, 48), image_scale=4, num_sources=4, noise_std=0.2,
                       outlier_fraction=0.02, seed=5, image_suffix=suffix, gt_points=False)
    for image in sorted((run / "images").iterdir()):
        view_id = int(image.stem)
        write_image(colors_path(run, view_id), depth_colors_map(read_image(image), (48, 64)))
    return run


def test_pictures_colour_the_cloud_as_the_png_images_do(tmp_path):
    run = _run_with_pictures(tmp_path)
    options = FusionOptions(geo_views=2, num_sources=4)
    with_pictures = fuse_run(run, options, progress=False)
    for picture in (run / "colors").iterdir():
        picture.rename(tmp_path / picture.name)                       # the same run without them
    from_images = fuse_run(run, options, progress=False)
    assert len(with_pictures) > 1000
    for name in ("points", "normals", "colors", "view_ids"):
        np.testing.assert_array_equal(getattr(with_pictures, name), getattr(from_images, name), err_msg=name)


def test_stale_wrong_size_or_broken_pictures_are_not_used(tmp_path):
    run = _run_with_pictures(tmp_path)
    options = FusionOptions(geo_views=2, num_sources=4)
    truth = fuse_run(run, options, progress=False).colors
    black = np.zeros((48, 64, 3), np.uint8)
    write_image(colors_path(run, 0), black)                            # stale: its image is newer
    image = run / "images" / "00000000.png"
    later = colors_path(run, 0).stat().st_mtime + COLORS_STALE_AFTER + 5
    os.utime(image, (later, later))
    write_image(colors_path(run, 1), np.zeros((24, 32, 3), np.uint8))  # not the depth map's size
    colors_path(run, 2).write_bytes(b"\x89PNG\r\n\x1a\n broken")       # does not decode
    np.testing.assert_array_equal(fuse_run(run, options, progress=False).colors, truth)
    write_image(colors_path(run, 3), black)                            # current, and used: black points
    cloud = fuse_run(run, options, progress=False)
    assert (cloud.colors[cloud.view_ids == 3] == 0).all() and (cloud.colors[cloud.view_ids == 4] != 0).any()


def test_infer_writes_the_pictures_fusion_reads(tmp_path):
    """``m3vsnet infer`` writes each view's picture; it holds the image's colours at the depth map's pixels."""
    from m3vsnet.runtime.engine.driver import InferOptions, infer_scene

    scene = make_synthetic_scene(tmp_path / "scene", num_views=3, width=128, height=96, seed=4)
    infer_scene(scene, tmp_path / "run", InferOptions(threads=1, progress=False, backend="onnxruntime",
                                                      precision="fp32"))
    for view_id in range(3):
        picture = read_image(colors_path(tmp_path / "run", view_id))
        image = read_image(tmp_path / "run" / "images" / f"{view_id:08d}.png")
        assert picture.shape == (24, 32, 3)
        np.testing.assert_array_equal(picture, image[::4, ::4])      # ratio 4: the pixel at 4 (u, v)
