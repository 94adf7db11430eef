"""Fuzz the parsers: on any text or bytes, nothing but InputError ever escapes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import format_cam, parse_cam
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pairfile import parse_pairs
from m3vsnet.runtime.formats.pfm import encode_pfm, parse_pfm
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.layouts import colmap
from m3vsnet.runtime.sources import undistort

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

VALID_CAM = format_cam(Camera(np.eye(4), np.array([[100, 0, 32], [0, 100, 24], [0, 0, 1.0]]), 425, 2.5, 192, 902.5))
VALID_PAIR = "2\n0\n1 1 3.5\n1\n1 0 3.5\n"
VALID_PFM = encode_pfm(np.arange(6, dtype=np.float32).reshape(2, 3))
NUMBERS = st.sampled_from(["0", "1", "-1", "nan", "inf", "-inf", "1e308", "1e400", "2.5", "192", "1_0", "0x10",
                           "", " ", "\n", "extrinsic", "intrinsic", "-0", "9" * 30, "\x00", "١"])


def tokens_text(tokens: list[str]) -> str:
    return " ".join(tokens)


def mutate(text: str, data: st.DataObject) -> str:
    """Replace, delete or insert a few whitespace-separated tokens of a valid file."""
    words = text.replace("\n", " \n ").split(" ")
    for _ in range(data.draw(st.integers(1, 4))):
        if not words:
            break
        i = data.draw(st.integers(0, len(words) - 1))
        action = data.draw(st.sampled_from(["replace", "delete", "insert"]))
        if action == "replace":
            words[i] = data.draw(NUMBERS)
        elif action == "delete":
            del words[i]
        else:
            words.insert(i, data.draw(NUMBERS))
    return " ".join(words)


def only_input_errors(call, *args, **kwargs):
    try:
        call(*args, **kwargs)
    except InputError as err:
        assert str(err) and "\n" not in str(err)


@FUZZ
@given(st.text(max_size=400))
@example("extrinsic\nintrinsic\n")
@example("intrinsic\n1 0 0\n0 1 0\n0 0 1\nextrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n425 2.5\n")
def test_parse_cam_arbitrary_text(text):
    for mode in ("auto", "interval", "minmax"):
        only_input_errors(parse_cam, text, "x_cam.txt", mode)


@FUZZ
@given(st.data())
def test_parse_cam_mutated(data):
    text = mutate(VALID_CAM, data)
    for mode in ("auto", "interval", "minmax"):
        only_input_errors(parse_cam, text, "x_cam.txt", mode)


@FUZZ
@given(st.text(max_size=300))
@example("1\n0\n99999999999999999999 1 2\n")
@example("1\n0\n-3 1 2\n")
def test_parse_pairs_arbitrary_text(text):
    only_input_errors(parse_pairs, text, "pair.txt")


@FUZZ
@given(st.data())
def test_parse_pairs_mutated(data):
    only_input_errors(parse_pairs, mutate(VALID_PAIR, data), "pair.txt")


@FUZZ
@given(st.binary(max_size=300))
@example(b"Pf\n99999999 99999999\n-1\n")
@example(b"PF\n1 1\n1e999\n")
@example(b"Pf\n1 1\n-1\n\x00\x00\x80\x7f")
def test_parse_pfm_arbitrary_bytes(data):
    only_input_errors(parse_pfm, data, "x.pfm")


@FUZZ
@given(st.data())
def test_parse_pfm_mutated(data):
    raw = bytearray(VALID_PFM)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    only_input_errors(parse_pfm, bytes(raw[:cut]), "x.pfm")


@FUZZ
@given(st.binary(max_size=200))
def test_read_image_arbitrary_bytes(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("img") / "x.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + data if data[:1] == b"\x00" else data)
    only_input_errors(read_image, path)


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    import struct
    import zlib

    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _valid_images() -> dict[str, bytes]:
    import cv2

    pixels = np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    return {ext: cv2.imencode(ext, pixels)[1].tobytes() for ext in (".png", ".jpg", ".bmp", ".tif")}


VALID_IMAGES = _valid_images()


def test_image_headers_claiming_huge_sizes(tmp_path):
    import struct
    import zlib

    png = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 200000, 200000, 8, 2, 0, 0, 0))
           + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 100)) + _png_chunk(b"IEND", b""))
    bmp = b"BM" + struct.pack("<IHHI", 0, 0, 0, 54) + struct.pack("<IiiHHIIiiII", 40, 70000, 70000, 1, 24, 0, 0, 0,
                                                                  0, 0, 0)
    for name, data in (("big.png", png), ("big.bmp", bmp)):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match="unreadable or corrupt"):
            read_image(tmp_path / name)
    with pytest.raises(InputError, match="not a file"):
        read_image(tmp_path)


@FUZZ
@given(st.sampled_from(sorted(VALID_IMAGES)), st.data())
def test_read_image_mutated(tmp_path_factory, ext, data):
    raw = bytearray(VALID_IMAGES[ext])
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    path = tmp_path_factory.mktemp("img") / f"x{ext}"
    path.write_bytes(bytes(raw[:cut]))
    only_input_errors(read_image, path)


UNDISTORTED_MODELS = sorted(undistort.UNDISTORTABLE_MODELS)


@FUZZ
@given(st.sampled_from(UNDISTORTED_MODELS), st.data())
def test_undistortion_of_arbitrary_parameters(model, data):
    count = colmap.MODEL_PARAM_COUNTS[model]
    params = data.draw(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=count, max_size=count))
    size = data.draw(st.tuples(st.integers(1, 40), st.integers(1, 40)))
    try:
        undistortion = undistort.Undistortion(colmap.ColmapCamera(1, model, size[0], size[1], np.array(params)))
        undistortion.undistort_image(np.zeros((size[1], size[0], 3), np.uint8))
    except InputError:
        pass


COLMAP_TEXT = {
    "cameras": (colmap.parse_cameras_text, "1 OPENCV 96 72 80 82 48 35 0.1 0.01 0 0\n2 PINHOLE 10 10 5 5 5 5\n"),
    "images": (colmap.parse_images_text, "1 1 0 0 0 0 0 5 1 a.png\n10 20 1 30 20 -1\n"
                                         "2 0.99 0.09 0 0 1 0 5 1 b.png\n\n"),
    "points3D": (colmap.parse_points3d_text, "1 0 0 1 255 0 0 0.5 1 0 2 1\n2 1 1 1 0 0 0 -1\n"),
}


@FUZZ
@given(st.sampled_from(sorted(COLMAP_TEXT)), st.text(max_size=300))
@example("images", "1 1 0 0 0 0 0 5 1 a.png\n1 2 99999999999999999999999\n")
@example("points3D", "1 0 0 1 255 0 0 0.5 99999999999999999999999 1\n")
@example("cameras", "1 SIMPLE_PINHOLE 0 10 5 5 5\n")
def test_colmap_text_arbitrary(which, text):
    only_input_errors(COLMAP_TEXT[which][0], text, f"{which}.txt")


@FUZZ
@given(st.sampled_from(sorted(COLMAP_TEXT)), st.data())
def test_colmap_text_mutated(which, data):
    parser, valid = COLMAP_TEXT[which]
    only_input_errors(parser, mutate(valid, data), f"{which}.txt")


def _valid_binaries() -> dict[str, bytes]:
    import struct

    cameras = struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 4, 96, 72) + struct.pack("<8d", 80, 82, 48, 35, .1, 0, 0, 0)
    images = (struct.pack("<Q", 1) + struct.pack("<I7dI", 1, 1, 0, 0, 0, 0, 0, 5, 1) + b"a.png\x00"
              + struct.pack("<Q", 2) + struct.pack("<ddq", 10, 20, 1) + struct.pack("<ddq", 30, 20, -1))
    points = (struct.pack("<Q", 1) + struct.pack("<Q3d3BdQ", 1, 0, 0, 1, 255, 0, 0, 0.5, 1)
              + struct.pack("<II", 1, 0))
    return {"cameras": cameras, "images": images, "points3D": points}


COLMAP_BINARY = {"cameras": colmap.parse_cameras_binary, "images": colmap.parse_images_binary,
                 "points3D": colmap.parse_points3d_binary}
VALID_BINARY = _valid_binaries()


def test_valid_binaries_parse():
    assert colmap.parse_cameras_binary(VALID_BINARY["cameras"])[1].model == "OPENCV"
    assert colmap.parse_images_binary(VALID_BINARY["images"])[1].point3d_ids.tolist() == [1, -1]
    assert colmap.parse_points3d_binary(VALID_BINARY["points3D"]).tracks[0].tolist() == [[1, 0]]


@FUZZ
@given(st.sampled_from(sorted(COLMAP_BINARY)), st.binary(max_size=300))
def test_colmap_binary_arbitrary(which, data):
    only_input_errors(COLMAP_BINARY[which], data, f"{which}.bin")


@FUZZ
@given(st.sampled_from(sorted(COLMAP_BINARY)), st.data())
def test_colmap_binary_mutated(which, data):
    raw = bytearray(VALID_BINARY[which])
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    only_input_errors(COLMAP_BINARY[which], bytes(raw[:cut]), f"{which}.bin")
