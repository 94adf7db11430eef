"""Round trips of every file format: cam, pair, PFM, images."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import format_cam, read_cam, write_cam
from m3vsnet.runtime.formats.images import read_image, write_image
from m3vsnet.runtime.formats.pairfile import format_pairs, read_pairs, write_pairs
from m3vsnet.runtime.formats.pfm import encode_pfm, parse_pfm, read_pfm, write_pfm
from m3vsnet.runtime.geometry.cameras import Camera


def rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def sample_camera(depth_num=192, depth_max=902.5, seed=0) -> Camera:
    ext = np.eye(4)
    ext[:3, :3] = rotation(seed)
    ext[:3, 3] = [-191.019601, 3.28830311, 22.5401201]
    k = np.array([[1446.16523, 0, 331.602648], [0, 1441.58762, 265.535448], [0, 0, 1]])
    return Camera(ext, k, 425.0, 2.5, depth_num, depth_max)


# --- cam files --------------------------------------------------------------------------------
@pytest.mark.parametrize("depth_num,depth_max", [(None, None), (192, None), (192, 902.5)])
def test_cam_round_trip(tmp_path, depth_num, depth_max):
    cam = sample_camera(depth_num, depth_max)
    write_cam(tmp_path / "c_cam.txt", cam)
    back = read_cam(tmp_path / "c_cam.txt")
    np.testing.assert_allclose(back.extrinsic, cam.extrinsic, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(back.intrinsic, cam.intrinsic, rtol=1e-8)
    assert (back.depth_min, back.depth_interval, back.depth_num, back.depth_max) == (425.0, 2.5, depth_num, depth_max)
    depth_line = format_cam(cam).strip().splitlines()[-1].split()
    assert len(depth_line) == 2 + (depth_num is not None) + (depth_max is not None)
    assert not list(tmp_path.glob(".*"))  # atomic write left no temporary file


def test_cam_reads_the_real_dtu_file(dtu_scan37_640):
    cam = read_cam(dtu_scan37_640 / "cams" / "00000000_cam.txt")
    assert cam.problems((640, 512)) == []
    assert (cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max) == (425.0, 2.5, 192, 902.5)
    assert cam.intrinsic[0, 0] == pytest.approx(1446.16523)


# --- pair files -------------------------------------------------------------------------------
def test_pair_round_trip(tmp_path):
    pairs = {0: [(10, 2346.41), (1, 2036.53)], 1: [(9, 2850.87)], 7: [], 12: [(0, 0.5), (7, 1e-3)]}
    write_pairs(tmp_path / "pair.txt", pairs)
    assert read_pairs(tmp_path / "pair.txt") == pairs
    assert format_pairs(pairs).splitlines()[:3] == ["4", "0", "2 10 2346.41 1 2036.53"]


def test_pair_reads_the_real_dtu_file(dtu_scan37_640):
    pairs = read_pairs(dtu_scan37_640 / "pair.txt")
    assert len(pairs) == 49 and all(len(v) == 10 for v in pairs.values())
    assert pairs[0][0] == (10, 2346.41)


# --- PFM --------------------------------------------------------------------------------------
@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip(tmp_path, shape, little_endian):
    array = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    array.flat[0] = np.inf  # PFM holds any float32, including inf and nan
    array.flat[1] = np.nan
    write_pfm(tmp_path / "a.pfm", array, little_endian=little_endian)
    back = read_pfm(tmp_path / "a.pfm")
    assert back.dtype == np.float32 and back.shape == shape
    np.testing.assert_array_equal(back, array)
    header = (tmp_path / "a.pfm").read_bytes()[:3]
    assert header == (b"PF\n" if len(shape) == 3 else b"Pf\n")


def test_pfm_rows_are_bottom_up_on_disk():
    # Written by hand: 2 columns, 3 rows, little endian; the first stored row is the bottom one.
    data = b"Pf\n2 3\n-1.0\n" + struct.pack("<6f", 1, 2, 3, 4, 5, 6)
    np.testing.assert_array_equal(parse_pfm(data), [[5, 6], [3, 4], [1, 2]])
    big = b"PF\n1 2\n1.0\n" + struct.pack(">6f", 1, 2, 3, 4, 5, 6)
    np.testing.assert_array_equal(parse_pfm(big), [[[4, 5, 6]], [[1, 2, 3]]])
    assert encode_pfm(np.array([[5, 6], [3, 4], [1, 2]], np.float32)) == data
    assert encode_pfm(np.array([[[4, 5, 6]], [[1, 2, 3]]], np.float32), little_endian=False) == big


def test_pfm_faults(tmp_path):
    with pytest.raises(InputError, match="truncated"):
        parse_pfm(b"Pf\n2 3\n-1.0\n" + b"\0" * 20, "d.pfm")
    with pytest.raises(InputError, match="not a PFM"):
        parse_pfm(b"P6\n2 3\n255\n")
    with pytest.raises(InputError, match="missing"):
        read_pfm(tmp_path / "none.pfm")


# --- images -----------------------------------------------------------------------------------
def test_image_round_trip_keeps_rgb_order(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (13, 17, 3), dtype=np.uint8)
    rgb[0, 0] = [255, 0, 0]
    write_image(tmp_path / "a.png", rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgb)
    assert cv2.imread(str(tmp_path / "a.png"))[0, 0].tolist() == [0, 0, 255]  # on disk it is BGR red


def test_grayscale_is_promoted(tmp_path):
    gray = np.arange(12 * 9, dtype=np.uint8).reshape(9, 12)
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    image = read_image(tmp_path / "g.png")
    assert image.shape == (9, 12, 3) and image.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(image[..., c], gray)


def test_sixteen_bit_is_reduced_to_eight(tmp_path):
    deep = (np.arange(6 * 4, dtype=np.uint16).reshape(4, 6) * 2711).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), np.dstack([deep] * 3))
    image = read_image(tmp_path / "d.png")
    assert image.dtype == np.uint8 and image.shape == (4, 6, 3)
    np.testing.assert_array_equal(image[..., 0], (deep >> 8).astype(np.uint8))


def test_alpha_is_dropped(tmp_path):
    bgra = np.zeros((5, 5, 4), np.uint8)
    bgra[..., 0], bgra[..., 1], bgra[..., 2], bgra[..., 3] = 10, 20, 30, 0  # fully transparent
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png")[2, 2], [30, 20, 10])


def exif_with_orientation(orientation: int) -> bytes:
    """A minimal little-endian EXIF block (TIFF header + one IFD entry: Orientation)."""
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    return b"Exif\x00\x00" + b"II*\x00" + struct.pack("<I", 8) + ifd


def jpeg_with_orientation(path, rgb: np.ndarray, orientation: int, pillow: bool = True) -> None:
    try:
        if not pillow:
            raise ImportError
        from PIL import Image
    except ImportError:  # cv2 + a hand-made APP1 segment
        ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        exif = exif_with_orientation(orientation)
        app1 = b"\xff\xe1" + struct.pack(">H", len(exif) + 2) + exif
        path.write_bytes(data[:2].tobytes() + app1 + data[2:].tobytes())
        return
    image = Image.fromarray(rgb)
    exif = image.getexif()
    exif[0x0112] = orientation
    image.save(path, quality=100, exif=exif.tobytes())


@pytest.mark.parametrize("pillow", [True, False], ids=["pillow", "manual-exif"])
@pytest.mark.parametrize("orientation", [6, 3, 8])
def test_exif_orientation_is_ignored(tmp_path, orientation, pillow):
    rgb = np.zeros((24, 40, 3), np.uint8)
    rgb[:8, :8] = [250, 250, 250]  # a white top-left corner shows any rotation
    jpeg_with_orientation(tmp_path / "e.jpg", rgb, orientation, pillow)
    data = (tmp_path / "e.jpg").read_bytes()
    assert b"Exif" in data[:200]
    assert cv2.imread(str(tmp_path / "e.jpg")).shape[:2] != (24, 40) or orientation == 3  # OpenCV would rotate
    image = read_image(tmp_path / "e.jpg")
    assert image.shape == (24, 40, 3)  # pixels as stored, like the camera that was calibrated on them
    assert image[:8, :8].mean() > 200 and image[-8:, -8:].mean() < 50
    plain = tmp_path / "p.jpg"
    cv2.imwrite(str(plain), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert np.abs(image.astype(int) - read_image(plain).astype(int)).max() <= 3  # consistent with no EXIF


def test_image_faults(tmp_path):
    with pytest.raises(InputError, match="missing"):
        read_image(tmp_path / "none.png")
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 garbage")
    with pytest.raises(InputError, match="unreadable") as err:
        read_image(tmp_path / "bad.jpg")
    assert err.value.path == str(tmp_path / "bad.jpg")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError):
        read_image(tmp_path / "empty.png")
