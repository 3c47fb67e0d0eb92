"""C3VD's plain depth TIFFs are read without a decoder; every other TIFF still goes to OpenCV."""

import io

import cv2
import numpy as np
import pytest
import tifffile

from endomd_batch.data.c3vd import decode_depth_raw, plain_depth_pixels
from endomd_batch.data.synth.writer import depth_tiff_bytes
from endomd_batch.errors import InputError

CODE = np.random.default_rng(1).integers(0, 65536, (37, 53), dtype=np.uint16)


def _tiff(arr, **kw) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, metadata=None, **kw)
    return buf.getvalue()


def _opencv(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


PLAIN = {
    "synthetic writer (as TinyTIFFWriter)": depth_tiff_bytes(CODE),
    "big-endian": _tiff(CODE, photometric="minisblack", rowsperstrip=37, byteorder=">"),
    "NUL in the description": _tiff(CODE, photometric="minisblack", rowsperstrip=37,
                                    description="TinyTIFFWriter\x00 1.1"),
}
OTHER = {
    "deflate": _tiff(CODE, photometric="minisblack", compression="zlib"),
    "several strips": _tiff(CODE, photometric="minisblack", rowsperstrip=8),
    "tiled": _tiff(CODE, photometric="minisblack", tile=(16, 16)),
    "white is zero": _tiff(CODE, photometric="miniswhite", rowsperstrip=37),
    "OpenCV's own": cv2.imencode(".tiff", CODE)[1].tobytes(),
}


@pytest.mark.parametrize("name", PLAIN)
def test_plain_depth_tiffs_are_read_in_place_as_opencv_decodes_them(name):
    data = PLAIN[name]
    pixels = plain_depth_pixels(data)
    assert pixels is not None and pixels.dtype == np.uint16
    assert np.array_equal(pixels, CODE) and np.array_equal(pixels, _opencv(data))
    assert np.array_equal(decode_depth_raw(data, None), CODE)


@pytest.mark.parametrize("name", OTHER)
def test_other_tiffs_go_to_opencv(name):
    data = OTHER[name]
    assert plain_depth_pixels(data) is None
    decoded = decode_depth_raw(data, None)
    assert np.array_equal(decoded, _opencv(data))
    if name != "white is zero":  # OpenCV's reading of it, whatever that is, stays
        assert np.array_equal(decoded, CODE)


def test_truncated_or_foreign_bytes_are_not_plain_and_fail_with_the_file(tmp_path):
    path = tmp_path / "0000_depth.tiff"
    data = PLAIN["synthetic writer (as TinyTIFFWriter)"]
    for bad in (data[:-1], data[:6], b"", b"II*\x00\xff\xff\xff\xff",
                cv2.imencode(".png", CODE)[1].tobytes()):
        assert plain_depth_pixels(bad) is None
    with pytest.raises(InputError, match="0000_depth.tiff: corrupt or unreadable depth image"):
        decode_depth_raw(data[:-1], path)
    rgb16 = _tiff(np.stack([CODE] * 3, -1), photometric="rgb", rowsperstrip=37)
    assert plain_depth_pixels(rgb16) is None
    with pytest.raises(InputError, match="single-channel"):
        decode_depth_raw(rgb16, path)
