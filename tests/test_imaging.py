"""Image probing: header sizes, broken files, warnings captured, hashes, the process pool."""

from __future__ import annotations

import hashlib
import struct
import zlib

import cv2
import numpy as np
import pytest

from bddoia_tools import imaging
from bddoia_tools.imaging import (
    CORRUPT,
    MISSING,
    THUMB_SIZE,
    phash_from_gray,
    pixel_hash_file,
    probe_bytes,
    probe_file,
    probe_files,
    probe_header,
    truncation_reason,
)


def _scene(w: int = 320, h: int = 180, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (200, 160, 120)  # sky
    img[h // 2 :] = (70, 70, 70)  # road
    for _ in range(4):
        x, y = int(rng.integers(0, w - 40)), int(rng.integers(h // 2, h - 20))
        cv2.rectangle(img, (x, y), (x + 40, y + 20), tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
    return img


def _jpeg(img: np.ndarray, q: int = 90) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes()


def _png(img: np.ndarray, level: int = 3) -> bytes:
    return cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes()


def _png_header_only(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    chunk += struct.pack(">I", zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF)
    return b"\x89PNG\r\n\x1a\n" + chunk + b"\0\0\0\0IEND\xaeB`\x82"


def test_header_sizes_without_decoding():
    img = _scene(320, 180)
    assert probe_header(_jpeg(img)) == ("jpeg", 320, 180)
    assert probe_header(_png(img)) == ("png", 320, 180)
    assert probe_header(b"GIF89a....") == ("other", None, None)
    assert probe_header(b"\xff\xd8\xff") == ("jpeg", None, None)


def test_good_jpeg_probe():
    data = _jpeg(_scene())
    p = probe_bytes(data)
    assert p.error is None and p.detail == ""
    assert (p.fmt, p.width, p.height, p.n_bytes) == ("jpeg", 320, 180, len(data))
    assert p.sha256 == hashlib.sha256(data).hexdigest()
    assert 0 <= p.phash < 2**64
    assert len(p.thumb) == THUMB_SIZE[0] * THUMB_SIZE[1]
    assert p.thumb_array().shape == (THUMB_SIZE[1], THUMB_SIZE[0])
    assert p.warnings == []


@pytest.mark.parametrize(
    ("data", "detail"),
    [
        (b"", "file is empty (0 bytes)"),
        (b"hello, world", "not a decodable image (starts with b'hello, w')"),
        (b"\xff\xd8\xff", "JPEG header is cut short or has no frame header"),
    ],
)
def test_broken_bytes(data, detail):
    p = probe_bytes(data)
    assert (p.error, p.detail) == (CORRUPT, detail)
    assert p.phash is None and p.thumb is None


def test_truncated_jpeg_and_png():
    data = _jpeg(_scene())
    p = probe_bytes(data[: len(data) // 2])
    assert p.error == CORRUPT
    assert p.detail == "JPEG is truncated (no end-of-image marker FFD9 after the last scan)"
    assert truncation_reason(data, "jpeg") is None
    png = _png(_scene())
    assert probe_bytes(png[:-20]).detail == "PNG is truncated (no IEND chunk at the end)"


def test_decompression_bomb_is_not_decoded():
    p = probe_bytes(_png_header_only(100_000, 100_000), max_pixels=64_000_000)
    assert p.error == CORRUPT
    assert p.detail == ("header states 100000x100000 = 10,000,000,000 pixels, above the limit of "
                        "64,000,000; not decoded (possible decompression bomb)")


def test_damaged_jpeg_warning_is_captured_not_printed(capfd):
    data = bytearray(_jpeg(_scene(640, 360)))
    mid = len(data) // 2
    data[mid : mid + 3000] = b"\0" * 3000
    p = probe_bytes(bytes(data))
    out, err = capfd.readouterr()
    assert err == "" and out == ""
    assert p.warnings, "libjpeg's warning should be captured"
    assert any("Corrupt JPEG data" in w for w in p.warnings)


def test_missing_and_folder(tmp_path):
    assert probe_file(tmp_path / "nope.jpg").error == MISSING
    (tmp_path / "d.jpg").mkdir()
    p = probe_file(tmp_path / "d.jpg")
    assert (p.error, p.detail) == (MISSING, "d.jpg is a folder, not an image file")


def test_phash_exact_values():
    grad = np.tile(np.arange(64, dtype=np.uint8) * 4, (64, 1))
    # a horizontal ramp has energy only in the DC and the first row of the DCT
    assert phash_from_gray(grad) == 0x8000000000000000
    assert phash_from_gray(grad.T.copy()) == 0x8000800000000000
    assert phash_from_gray(np.zeros((32, 32), np.uint8)) == 0
    rng = np.random.default_rng(0)
    noise = (rng.random((64, 64)) * 255).astype(np.uint8)
    assert phash_from_gray(noise) == 0xFCE490DC7D9087C2


def test_jpeg_reencode_is_close_in_phash():
    img = _scene(640, 360)
    a, b = probe_bytes(_jpeg(img, 95)), probe_bytes(_jpeg(img, 40))
    assert bin(a.phash ^ b.phash).count("1") <= 6


def test_pixel_hash_same_pixels_different_bytes(tmp_path):
    img = _scene()
    (tmp_path / "a.png").write_bytes(_png(img, 1))
    (tmp_path / "b.png").write_bytes(_png(img, 9))
    assert (tmp_path / "a.png").read_bytes() != (tmp_path / "b.png").read_bytes()
    ha, hb = pixel_hash_file(tmp_path / "a.png"), pixel_hash_file(tmp_path / "b.png")
    assert ha == hb and len(ha) == 64
    (tmp_path / "c.png").write_bytes(_png(_scene(seed=1)))
    assert pixel_hash_file(tmp_path / "c.png") != ha
    assert pixel_hash_file(tmp_path / "missing.png") is None


def test_pool_equals_in_process(tmp_path):
    paths = []
    for i in range(6):
        p = tmp_path / f"{i}.jpg"
        p.write_bytes(_jpeg(_scene(seed=i)) if i != 3 else b"")
        paths.append(p)
    one = list(probe_files(paths, workers=1))
    two = list(probe_files(paths, workers=2, chunksize=2))
    assert [(p.sha256, p.phash, p.error) for p in one] == [(p.sha256, p.phash, p.error) for p in two]
    assert [p.error for p in one] == [None, None, None, CORRUPT, None, None]


def test_reduced_decode_factor():
    assert imaging._reduced_flag(1280)[1] == 8
    assert imaging._reduced_flag(640)[1] == 4
    assert imaging._reduced_flag(320)[1] == 2
    assert imaging._reduced_flag(100)[1] == 1
