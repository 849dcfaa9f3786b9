"""Tests of core.image.png, decoding the files with an independent zlib-based PNG reader."""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np
import pytest

from core.errors import CvrInputError, CvrSettingsError
from core.image.png import auto_exposure, write_png


def _decode_png(data: bytes):
    """Minimal independent PNG decoder (8-bit RGBA, any filter); checks every CRC."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (n,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + n]
        (crc,) = struct.unpack_from(">I", data, pos + 8 + n)
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        pos += 12 + n
    assert chunks[0][0] == b"IHDR" and chunks[-1] == (b"IEND", b"")
    w, h, depth, ctype, comp, filt, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (depth, ctype, comp, filt, interlace) == (8, 6, 0, 0, 0)
    raw = zlib.decompress(b"".join(b for k, b in chunks if k == b"IDAT"))
    assert len(raw) == h * (1 + 4 * w)
    out = np.zeros((h, 4 * w), np.int64)
    bpp = 4
    for y in range(h):
        f = raw[y * (1 + 4 * w)]
        line = np.frombuffer(raw, np.uint8, 4 * w, y * (1 + 4 * w) + 1).astype(np.int64)
        prev = out[y - 1] if y else np.zeros(4 * w, np.int64)
        cur = out[y]
        for x in range(4 * w):
            a = cur[x - bpp] if x >= bpp else 0
            b, c = prev[x], (prev[x - bpp] if x >= bpp else 0)
            if f == 0:
                pred = 0
            elif f == 1:
                pred = a
            elif f == 2:
                pred = b
            elif f == 3:
                pred = (a + b) // 2
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            else:
                raise AssertionError(f"bad filter {f}")
            cur[x] = (line[x] + pred) % 256
    text = dict(b.split(b"\0", 1) for k, b in chunks if k == b"tEXt")
    return out.reshape(h, w, 4).astype(np.uint8), text


def _expected(rgba, scale):
    """Straight-alpha 8-bit pixels computed directly (float64)."""
    rgba = rgba.astype(np.float64)
    a = np.clip(rgba[..., 3:], 0, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(a > 0, rgba[..., :3] * scale / a, 0.0)
    return np.concatenate([np.rint(np.clip(s, 0, 1) * 255), np.rint(a * 255)], -1).astype(np.uint8)


def test_roundtrip_premultiplied(tmp_path):
    rng = np.random.default_rng(0)
    straight = rng.random((6, 5, 4)).astype(np.float32)
    rgba = straight.copy()
    rgba[..., :3] *= rgba[..., 3:]
    rgba[0, 0] = [0.5, 0.5, 0.5, 0.0]  # alpha 0 with colour (emission): colour 0
    rgba[0, 1] = [0.0, 0.0, 0.0, 0.0]
    rgba[1, 0] = [0.9, 0.1, 0.2, 0.5]  # colour > alpha: clipped
    p = tmp_path / "a.png"
    assert write_png(p, rgba) == 1.0
    px, text = _decode_png(p.read_bytes())
    np.testing.assert_array_equal(px, _expected(rgba, 1.0))
    assert tuple(px[0, 0]) == (0, 0, 0, 0) and tuple(px[1, 0]) == (255, 51, 102, 128)
    # Straight colour survives the premultiply/un-premultiply round trip.
    ok = straight[..., 3] > 0.2
    ok[0, 0] = ok[0, 1] = ok[1, 0] = False  # the pixels overwritten above
    assert np.abs(px[..., :3][ok] / 255.0 - straight[..., :3][ok]).max() <= 0.5 / 255 + 0.01
    assert text[b"cvr.exposure"] == b"1.0"


def test_exposure_number_and_auto_for_xray_values(tmp_path):
    rng = np.random.default_rng(1)
    c = rng.random((8, 9)) * 200.0  # X-ray sums way above 1
    c[:2] = 0  # empty background does not enter the percentile
    rgba = np.stack([c, c, c, 1 - np.exp(-c)], axis=-1).astype(np.float32)
    pos = rgba[..., :3][rgba[..., :3] > 0]
    want_scale = 1 / np.percentile(pos, 99.5)
    assert auto_exposure(rgba) == pytest.approx(want_scale)
    p = tmp_path / "x.png"
    scale = write_png(p, rgba, exposure="auto")
    assert scale == pytest.approx(want_scale)
    px, text = _decode_png(p.read_bytes())
    np.testing.assert_array_equal(px, _expected(rgba, scale))
    assert float(text[b"cvr.exposure"]) == scale
    assert px[..., 0].max() == 255 and np.count_nonzero(px[..., 0] == 255) <= 3
    write_png(p, rgba, exposure=0.01)
    np.testing.assert_array_equal(_decode_png(p.read_bytes())[0], _expected(rgba, 0.01))


def test_auto_exposure_of_black_image(tmp_path):
    rgba = np.zeros((3, 3, 4), np.float32)
    assert write_png(tmp_path / "b.png", rgba, exposure="auto") == 1.0
    assert np.all(_decode_png((tmp_path / "b.png").read_bytes())[0] == 0)


def test_single_pixel_and_wide_image(tmp_path):
    for shape in [(1, 1, 4), (2, 300, 4)]:
        rgba = np.full(shape, 0.5, np.float32)
        write_png(tmp_path / "s.png", rgba)
        px, _ = _decode_png((tmp_path / "s.png").read_bytes())
        assert px.shape == shape and np.all(px == [255, 255, 255, 128])


@pytest.mark.parametrize(
    "rgba",
    [
        np.zeros((3, 3, 3)),
        np.zeros((3, 3)),
        np.zeros((0, 3, 4)),
        np.full((2, 2, 4), np.nan),
        np.full((2, 2, 4), -np.inf),
        np.zeros((2, 2, 4), complex),
    ],
)
def test_bad_input(tmp_path, rgba):
    with pytest.raises(CvrInputError):
        write_png(tmp_path / "x.png", rgba)
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize("exposure", ["bright", 0.0, -1.0, np.nan, np.inf, [1.0]])
def test_bad_exposure(tmp_path, exposure):
    with pytest.raises(CvrSettingsError):
        write_png(tmp_path / "x.png", np.zeros((2, 2, 4), np.float32), exposure=exposure)


def test_atomic_replacement(tmp_path):
    p = tmp_path / "a.png"
    write_png(p, np.zeros((2, 2, 4), np.float32))
    before = p.read_bytes()
    with pytest.raises(CvrInputError):
        write_png(p, np.full((2, 2, 4), np.nan, np.float32))
    assert p.read_bytes() == before
    with pytest.raises(CvrSettingsError):
        write_png(tmp_path / "no" / "a.png", np.zeros((2, 2, 4), np.float32))
