"""Tests of core.image.exr (OpenEXR output), core.image.exr_numpy (the same files written with
NumPy and zlib, checked against the OpenEXR package) and core.files.atomic (atomic replacement)."""

from __future__ import annotations

import os
import stat
import struct
import sys
import zlib

import numpy as np
import pytest

from core.errors import CvrFormatError, CvrInputError, CvrSettingsError
from core.files.atomic import atomic_write
from core.image import exr, exr_numpy

pytest.importorskip("OpenEXR")


def _image(h=5, w=7, seed=0):
    rng = np.random.default_rng(seed)
    rgba = rng.random((h, w, 4)).astype(np.float32)
    rgba[..., :3] *= rgba[..., 3:]
    return rgba


def _raw_zip_scanlines(path):
    """Independent decoder of a ZIP-compressed single-part scanline EXR with <= 16 rows.

    Returns {channel: (H, W) float32} straight from the file bytes (OpenEXR 2.x layout:
    header attributes, offset table, chunks of 16 scanlines: zlib, predictor, interleave).
    """
    b = open(path, "rb").read()
    assert b[:4] == b"\x76\x2f\x31\x01"
    pos, attrs = 8, {}
    while b[pos] != 0:
        name_end = b.index(b"\0", pos)
        type_end = b.index(b"\0", name_end + 1)
        (size,) = struct.unpack_from("<i", b, type_end + 1)
        start = type_end + 5
        attrs[b[pos:name_end].decode()] = (
            b[name_end + 1 : type_end].decode(),
            b[start : start + size],
        )
        pos = start + size
    pos += 1
    assert attrs["compression"][1] == b"\x03"  # ZIP_COMPRESSION (16 scanlines per chunk)
    assert attrs["lineOrder"][1] == b"\x00"  # INCREASING_Y: first scanline = top row
    x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"][1])
    w, h = x1 - x0 + 1, y1 - y0 + 1
    assert h <= 16
    chl, names, types = attrs["channels"][1], [], []
    p = 0
    while chl[p] != 0:
        e = chl.index(b"\0", p)
        names.append(chl[p:e].decode())
        types.append(struct.unpack_from("<i", chl, e + 1)[0])  # 1 = HALF, 2 = FLOAT
        p = e + 1 + 16
    (offset,) = struct.unpack_from("<Q", b, pos)
    y, size = struct.unpack_from("<ii", b, offset)
    assert y == y0
    raw = np.frombuffer(zlib.decompress(b[offset + 8 : offset + 8 + size]), np.uint8)
    # Undo the predictor d[i] = t[i] - t[i-1] + 128 (d[0] = t[0]).
    t = np.cumsum(raw.astype(np.int64) - 128) + 128
    t = (t % 256).astype(np.uint8)
    half = (t.size + 1) // 2
    data = np.empty_like(t)
    data[0::2], data[1::2] = t[:half], t[half:]
    out, off = {}, 0
    rows = {n: [] for n in names}
    for _ in range(h):  # per scanline: each channel's row, channels in name order
        for n, ty in zip(names, types, strict=True):
            dt = np.float16 if ty == 1 else np.float32
            nb = w * np.dtype(dt).itemsize
            rows[n].append(np.frombuffer(data[off : off + nb].tobytes(), dt))
            off += nb
    for n in names:
        out[n] = np.stack(rows[n]).astype(np.float32)
    return out


def test_roundtrip_float_single_layer(tmp_path):
    rgba = _image()
    depth = np.arange(35, dtype=np.float32).reshape(5, 7) * 0.5
    p = tmp_path / "a.exr"
    exr.write_exr(p, rgba, depth=depth)
    ch, attrs = exr.read_exr(p)
    assert set(ch) == {"R", "G", "B", "A", "Z"}
    for i, c in enumerate("RGBA"):
        assert ch[c].dtype == np.float32
        np.testing.assert_array_equal(ch[c], rgba[..., i])
    np.testing.assert_array_equal(ch["Z"], depth)
    assert "ZIP" in str(attrs["compression"])


def test_file_bytes_decode_independently_with_row0_on_top(tmp_path):
    rgba = _image(6, 3)
    rgba[0] = 1.0  # top row white, distinctive
    p = tmp_path / "raw.exr"
    exr.write_exr(p, rgba)
    raw = _raw_zip_scanlines(p)
    for i, c in enumerate("RGBA"):
        np.testing.assert_array_equal(raw[c], rgba[..., i])


def test_half_and_multilayer(tmp_path):
    rgba = _image(4, 9) * 3
    depth = np.full((4, 9), 1e10, np.float32)
    p = tmp_path / "m.exr"
    exr.write_exr(p, rgba, depth=depth, half=True, multilayer=True)
    ch, attrs = exr.read_exr(p)
    assert set(ch) == {f"ViewLayer.Combined.{c}" for c in "RGBA"} | {"ViewLayer.Depth.Z"}
    for i, c in enumerate("RGBA"):
        v = ch[f"ViewLayer.Combined.{c}"]
        assert v.dtype == np.float16
        np.testing.assert_array_equal(v, rgba[..., i].astype(np.float16))
    assert ch["ViewLayer.Depth.Z"].dtype == np.float32
    np.testing.assert_array_equal(ch["ViewLayer.Depth.Z"], depth)
    assert attrs["BlenderMultiChannel"].startswith("Blender")
    raw = _raw_zip_scanlines(p)
    np.testing.assert_array_equal(raw["ViewLayer.Depth.Z"], depth)


def test_attributes(tmp_path):
    rng = np.random.default_rng(1)
    m = np.eye(4)
    m[:3] = rng.standard_normal((3, 4))
    attrs_in = {
        "cvr.pixel_to_index": m,
        "cvr.view_dir": "[0.48, 0.1, 0.95]",
        "cvr.method": "fourier",
        "cvr.tf": "exponential",
        "cvr.k": 0.25,
        "cvr.block": 8,
        "cvr.source": "head.nrrd",
        "cvr.render_seconds": np.float64(1.5),
    }
    p = tmp_path / "h.exr"
    exr.write_exr(p, _image(), attributes=attrs_in)
    _, attrs = exr.read_exr(p)
    assert attrs["cvr.pixel_to_index"].dtype == np.float64
    np.testing.assert_array_equal(attrs["cvr.pixel_to_index"], m)
    text = attrs["cvr.pixel_to_index_text"]
    np.testing.assert_array_equal(np.array([float(x) for x in text.split()]).reshape(4, 4), m)
    for key in ("cvr.view_dir", "cvr.method", "cvr.tf", "cvr.source"):
        assert attrs[key] == attrs_in[key]
    assert attrs["cvr.block"] == 8 and isinstance(attrs["cvr.block"], int)
    assert attrs["cvr.k"] == 0.25 and attrs["cvr.render_seconds"] == 1.5


@pytest.mark.parametrize(
    "attributes",
    [
        {"compression": "none"},
        {"": "x"},
        {1: "x"},
        {"a": True},
        {"a": [1, 2, 3]},
        {"a": np.full((4, 4), np.nan)},
        {"a": float("inf")},
        {"a": 2**40},
        {"a": np.eye(4), "a_text": "x"},
        {"a": None},
    ],
)
def test_bad_attributes(tmp_path, attributes):
    with pytest.raises(CvrSettingsError):
        exr.write_exr(tmp_path / "x.exr", _image(), attributes=attributes)
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize(
    "rgba, depth",
    [
        (np.zeros((4, 4, 3)), None),
        (np.zeros((4, 4)), None),
        (np.zeros((0, 4, 4)), None),
        (np.full((4, 4, 4), np.nan), None),
        (np.full((4, 4, 4), np.inf), None),
        (np.zeros((4, 4, 4)), np.zeros((4, 5))),
        (np.zeros((4, 4, 4)), np.full((4, 4), np.inf)),
        (np.zeros((4, 4, 4), complex), None),
    ],
)
def test_bad_input(tmp_path, rgba, depth):
    with pytest.raises(CvrInputError):
        exr.write_exr(tmp_path / "x.exr", rgba, depth=depth)


def test_half_overflow_is_refused(tmp_path):
    img = _image()
    img[0, 0, 0] = 1e5
    with pytest.raises(CvrSettingsError, match="half"):
        exr.write_exr(tmp_path / "x.exr", img, half=True)
    exr.write_exr(tmp_path / "x.exr", img)  # full float is fine


def test_missing_openexr_falls_back_to_the_numpy_writer(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "OpenEXR", None)
    rgba = _image()
    exr.write_exr(tmp_path / "x.exr", rgba, multilayer=True)
    ch, attrs = exr.read_exr(tmp_path / "x.exr")
    np.testing.assert_array_equal(ch["ViewLayer.Combined.G"], rgba[..., 1])
    assert attrs["BlenderMultiChannel"].startswith("Blender")


def test_inside_blender_openexr_is_never_used(tmp_path, monkeypatch):
    """With ``bpy`` loaded (a Blender process) the OpenEXR package is not touched."""
    import OpenEXR

    def refuse(*_a, **_k):
        raise AssertionError("OpenEXR used inside Blender")

    monkeypatch.setattr(OpenEXR, "File", refuse)
    monkeypatch.setitem(sys.modules, "bpy", type(sys)("bpy"))
    rgba = _image(3, 4)
    exr.write_exr(tmp_path / "b.exr", rgba, depth=np.ones((3, 4)), attributes={"cvr.k": 2})
    ch, attrs = exr.read_exr(tmp_path / "b.exr")
    np.testing.assert_array_equal(ch["A"], rgba[..., 3])
    assert attrs["cvr.k"] == 2


def test_read_errors(tmp_path):
    with pytest.raises(CvrInputError):
        exr.read_exr(tmp_path / "nope.exr")
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an exr at all")
    with pytest.raises(CvrFormatError):
        exr.read_exr(bad)


def test_failed_write_keeps_existing_file(tmp_path, monkeypatch):
    p = tmp_path / "keep.exr"
    exr.write_exr(p, _image(seed=1))
    before = p.read_bytes()

    class Failing:
        def __init__(self, *args):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, fh):
            fh.write(b"\x76\x2f\x31\x01 partial data")
            raise RuntimeError("disk on fire")

    import OpenEXR

    monkeypatch.setattr(OpenEXR, "File", Failing)
    with pytest.raises(CvrFormatError, match="disk on fire"):
        exr.write_exr(p, _image(seed=2))
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["keep.exr"]


# -- core.image.exr_numpy, read back by the OpenEXR package -----------------------------------


def _openexr_read(path):
    """Channels and header of ``path`` as the OpenEXR package reads them."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        header = dict(f.header())
        channels = {n: np.array(c.pixels) for n, c in f.channels().items()}
    return channels, header


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (16, 3), (17, 3), (40, 33)])
@pytest.mark.parametrize("compression", [exr_numpy.ZIP_COMPRESSION, exr_numpy.NO_COMPRESSION])
@pytest.mark.parametrize("half", [False, True])
def test_numpy_writer_is_read_by_openexr(tmp_path, shape, compression, half):
    rng = np.random.default_rng(sum(shape))
    rgba = _image(*shape, seed=shape[0])
    rgba[0, 0] = (3.0, -2.0, 100.0, 1.0)  # values outside [0, 1] survive too
    depth = rng.uniform(0.1, 500, shape).astype(np.float32)
    depth[-1, -1] = 1e10
    m = rng.standard_normal((4, 4))
    attrs_in = {
        "cvr.pixel_to_index": m,
        "cvr.tf": "exponential",
        "cvr.frame": -7,
        "cvr.k": 2.5,
        "cvr.volumes": '[{"name": "h\u00e9ad"}]',
        "cvr.an_attribute_name_longer_than_31_characters": "long names flag",
    }
    p = tmp_path / "n.exr"
    exr_numpy.write_exr(
        p,
        rgba,
        depth=depth,
        attributes=attrs_in,
        half=half,
        multilayer=True,
        compression=compression,
    )
    ch, header = _openexr_read(p)
    ctype = np.float16 if half else np.float32
    assert set(ch) == {f"ViewLayer.Combined.{c}" for c in "RGBA"} | {"ViewLayer.Depth.Z"}
    for i, c in enumerate("RGBA"):
        assert ch[f"ViewLayer.Combined.{c}"].dtype == ctype
        np.testing.assert_array_equal(ch[f"ViewLayer.Combined.{c}"], rgba[..., i].astype(ctype))
    np.testing.assert_array_equal(ch["ViewLayer.Depth.Z"], depth)
    assert header["BlenderMultiChannel"].startswith("Blender")
    np.testing.assert_array_equal(header["cvr.pixel_to_index"], m)
    assert [float(v) for v in header["cvr.pixel_to_index_text"].split()] == list(m.ravel())
    for key in (
        "cvr.tf",
        "cvr.frame",
        "cvr.volumes",
        "cvr.an_attribute_name_longer_than_31_characters",
    ):
        assert header[key] == attrs_in[key]
    assert header["cvr.k"] == pytest.approx(2.5)
    assert int(header["lineOrder"].value) == 0  # INCREASING_Y: row 0 is the top
    # and the NumPy reader gives the same channels and attributes back
    ch2, attrs2 = exr_numpy.read_exr(p)
    assert set(ch2) == set(ch)
    for name in ch:
        assert ch2[name].dtype == ch[name].dtype
        np.testing.assert_array_equal(ch2[name], ch[name])
    np.testing.assert_array_equal(attrs2["cvr.pixel_to_index"], m)
    assert attrs2["cvr.volumes"] == attrs_in["cvr.volumes"] and attrs2["cvr.frame"] == -7


def test_numpy_zip_blocks_decode_independently(tmp_path):
    rgba = _image(6, 3)
    rgba[0] = 1.0
    p = tmp_path / "z.exr"
    exr_numpy.write_exr(p, rgba)
    raw = _raw_zip_scanlines(p)
    for i, c in enumerate("RGBA"):
        np.testing.assert_array_equal(raw[c], rgba[..., i])


def test_numpy_reader_reads_openexr_files(tmp_path):
    rgba = _image(21, 5)
    depth = np.linspace(1, 2, 105, dtype=np.float32).reshape(21, 5)
    p = tmp_path / "o.exr"
    exr.write_exr(p, rgba, depth=depth, attributes={"cvr.pixel_to_index": np.eye(4)})
    ch, attrs = exr_numpy.read_exr(p)
    for i, c in enumerate("RGBA"):
        np.testing.assert_array_equal(ch[c], rgba[..., i])
    np.testing.assert_array_equal(ch["Z"], depth)
    np.testing.assert_array_equal(attrs["cvr.pixel_to_index"], np.eye(4))
    assert attrs["compression"] == exr_numpy.ZIP_COMPRESSION


def test_numpy_writer_checks_like_the_openexr_writer(tmp_path):
    with pytest.raises(CvrInputError):
        exr_numpy.write_exr(tmp_path / "x.exr", np.zeros((2, 2, 3)))
    with pytest.raises(CvrInputError):
        exr_numpy.write_exr(tmp_path / "x.exr", np.full((2, 2, 4), np.nan))
    with pytest.raises(CvrSettingsError):
        exr_numpy.write_exr(tmp_path / "x.exr", np.zeros((2, 2, 4)), attributes={"channels": "x"})
    with pytest.raises(CvrSettingsError):
        exr_numpy.write_exr(tmp_path / "x.exr", np.full((2, 2, 4), 1e6), half=True)
    assert not (tmp_path / "x.exr").exists()


def test_numpy_reader_refuses_damaged_files(tmp_path):
    p = tmp_path / "d.exr"
    exr_numpy.write_exr(p, _image(20, 4))
    good = p.read_bytes()
    with pytest.raises(CvrInputError):
        exr_numpy.read_exr(tmp_path / "missing.exr")
    for bad in (b"not an exr", good[:40], good[:-10], good[:8] + b"\xff" * 30):
        p.write_bytes(bad)
        with pytest.raises(CvrFormatError):
            exr_numpy.read_exr(p)
    tiled = bytearray(good)
    tiled[5] |= 0x02  # the tiled flag
    p.write_bytes(bytes(tiled))
    with pytest.raises(CvrFormatError, match="scanline"):
        exr_numpy.read_exr(p)


# -- core.files.atomic ---------------------------------------------------------------------------


def test_atomic_write_creates_and_replaces(tmp_path):
    p = tmp_path / "f.bin"
    atomic_write(p, lambda f: f.write(b"one"))
    assert p.read_bytes() == b"one"
    os.chmod(p, 0o640)
    atomic_write(str(p), lambda f: f.write(b"two"))
    assert p.read_bytes() == b"two"
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o640  # permissions of the replaced file
    assert os.listdir(tmp_path) == ["f.bin"]


def test_atomic_write_new_file_mode_follows_umask(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write(tmp_path / "n.bin", lambda f: f.write(b"x"))
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "n.bin").st_mode) == 0o640


def test_atomic_write_failure_midway(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(b"original")

    def writer(f):
        f.write(b"half of the new cont")
        raise OSError("No space left on device")

    with pytest.raises(OSError, match="No space"):
        atomic_write(p, writer)
    assert p.read_bytes() == b"original"
    assert os.listdir(tmp_path) == ["f.bin"]
    with pytest.raises(KeyboardInterrupt):
        atomic_write(
            tmp_path / "new.bin",
            lambda f: (f.write(b"x"), (_ for _ in ()).throw(KeyboardInterrupt()))[0],
        )
    assert os.listdir(tmp_path) == ["f.bin"]


def test_atomic_write_bad_destinations(tmp_path):
    with pytest.raises(CvrSettingsError, match="does not exist"):
        atomic_write(tmp_path / "missing" / "f.bin", lambda f: f.write(b"x"))
    with pytest.raises(CvrSettingsError, match="folder"):
        atomic_write(tmp_path, lambda f: f.write(b"x"))


def test_atomic_write_unwritable_folder(tmp_path, monkeypatch):
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(CvrSettingsError, match="cannot write into"):
        atomic_write(tmp_path / "f.bin", lambda f: f.write(b"x"))
    assert not os.listdir(tmp_path)
