"""Fusion on every CPU (fusion/fuse.py): images decoded on a pool of threads (ParallelColors) and the views
filtered and gathered in threads; the cloud's points, normals and colours are the ones the one-thread path
gives, bit for bit, for PNG and JPEG images; a bad image is still the one-line error naming it; and
``m3vsnet fuse`` does not import the network's engine."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest_fusion import write_analytic_run
from m3vsnet.fusion import colors, fuse
from m3vsnet.fusion.colors import read_image_reduced, view_colors
from m3vsnet.fusion.fuse import fuse_run
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.errors import InputError


class SerialColors:
    """The one-thread colouring (each view's image read by read_image_reduced where it is needed)."""

    def __init__(self, workers=None):
        self.jobs = {}

    def submit(self, key, image_path, depth_shape, rows, cols, colors_path=None):
        self.jobs[key] = (image_path, depth_shape, rows, cols)   # always from the image

    def result(self, key):
        return view_colors(*self.jobs.pop(key))

    def close(self):
        pass


@pytest.fixture(scope="module", params=[".png", ".jpg"])
def run_dir(request, tmp_path_factory):
    out = tmp_path_factory.mktemp("parallel") / "run"
    write_analytic_run(out, num_views=6, depth_size=(64, 48), image_scale=4, num_sources=4, noise_std=0.2,
                       outlier_fraction=0.02, seed=3, image_suffix=request.param, gt_points=False)
    return out


def test_parallel_colours_equal_the_one_thread_path(run_dir, monkeypatch):
    options = FusionOptions(geo_views=2, num_sources=4)
    parallel = fuse_run(run_dir, options, progress=False)
    monkeypatch.setattr(fuse, "ParallelColors", SerialColors)
    serial = fuse_run(run_dir, options, progress=False)
    assert len(parallel) > 1000
    for name in ("points", "normals", "colors", "view_ids"):
        np.testing.assert_array_equal(getattr(parallel, name), getattr(serial, name), err_msg=name)


def test_the_threads_decode_exactly_what_read_image_reduced_does(run_dir):
    path = sorted((run_dir / "images").iterdir())[0]
    for ratio in (1.0, 2.0, 4.0, 5.0):
        threaded, factor = colors.decode_reduced(path, ratio)
        plain, plain_factor = read_image_reduced(path, ratio)
        assert factor == plain_factor and (factor == 1 or path.suffix == ".jpg")
        np.testing.assert_array_equal(threaded, plain)


def test_a_corrupt_image_is_still_the_error_naming_it(run_dir, tmp_path):
    import shutil

    broken = tmp_path / "run"
    shutil.copytree(run_dir, broken)
    image = sorted((broken / "images").iterdir())[2]
    image.write_bytes(image.read_bytes()[:200])           # the header survives, the pixels do not
    with pytest.raises(InputError, match="unreadable or corrupt") as caught:
        fuse_run(broken, FusionOptions(geo_views=2, num_sources=4), progress=False)
    assert image.name in str(caught.value)


def test_fuse_does_not_import_the_engine():
    """The command line and fusion load neither the engines nor the network's runtime (the light list of
    backends for --help is all): imports a fuse does not need cost it a third of a second."""
    code = ("import sys; from m3vsnet.cli import build_parser; build_parser('fuse'); import m3vsnet.fusion.fuse; "
            "print(sorted(m for m in sys.modules if m.startswith(('m3vsnet.runtime.engine.driver', 'm3vsnet.reconstruct', "
            "'m3vsnet.runtime.engine.estimator', 'm3vsnet.runtime.engine.costvolume', 'scipy.sparse', "
            "'onnxruntime', 'openvino', 'torch'))))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "[]", loaded


def test_fusion_runs_blas_on_one_thread_and_restores_it():
    """BLAS on one thread during fusion only (its tiny projections), the caller's setting restored."""
    from threadpoolctl import threadpool_info

    before = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    with fuse.one_blas_thread():
        assert all(pool["num_threads"] == 1 for pool in threadpool_info() if pool["user_api"] == "blas")
    assert [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"] == before


def test_views_filtered_and_gathered_in_threads_give_the_one_thread_cloud(run_dir, monkeypatch):
    """The filter and the gathering of points, normals and colours run over the views on every CPU; the
    cloud (and each point's views) is the one a single thread makes, bit for bit."""
    options = FusionOptions(geo_views=2, num_sources=4)
    monkeypatch.setattr(fuse, "filter_workers", lambda views: 3)
    threaded = fuse_run(run_dir, options, progress=False, record_views=True)
    monkeypatch.setattr(fuse, "filter_workers", lambda views: 1)
    single = fuse_run(run_dir, options, progress=False, record_views=True)
    assert len(threaded) > 1000
    for name in ("points", "normals", "colors", "view_ids"):
        np.testing.assert_array_equal(getattr(threaded, name), getattr(single, name), err_msg=name)
    for point in (0, len(single) // 2, len(single) - 1):
        np.testing.assert_array_equal(threaded.point_views[point], single.point_views[point])
