"""Volume readers on hostile files: refused in one line, in bounded time and memory.

Every hostile file is built here, at test time, by a small generator (compressed
"bombs" are written by a streaming compressor, so the test itself stays small in
memory).  The CLI runs in a child process bounded in address space and time
(``bounded_run``); where memory is the point, the reader also runs in this process
under ``tracemalloc``, whose peak must stay far below what the stream inflates to.
Valid files of the same formats are read and compared with the format's library.
"""

from __future__ import annotations

import bz2
import gzip
import os
import struct
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from bounded_run import assert_one_line_error, run_cli

from core.errors import CvrInputError
from core.io import formats as io_formats

MIB = 1 << 20
BOMB = 200 * MIB  # what each compressed bomb inflates to (its file is ~0.2-1 MB)
PEAK = 48 * MIB  # allocation peak allowed while a reader refuses a bomb in this process
ZEROS = bytes(16 * MIB)


def encode(path: Path, tmp_path: Path, **kw):
    return run_cli(["encode", str(path), "-o", str(tmp_path / "out.cvr")], cwd=tmp_path, **kw)


def peak_of(fn, *args):
    """(result or exception, tracemalloc peak in bytes) of ``fn(*args)``."""
    tracemalloc.start()
    try:
        try:
            out = fn(*args)
        except Exception as exc:  # noqa: BLE001 - the caller looks at what came out
            out = exc
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def refused_small(path: Path, *fragments: str) -> str:
    """``io_formats.read`` raises a one-line CvrInputError naming ``fragments``, with a
    small allocation peak."""
    out, peak = peak_of(io_formats.read, path)
    assert isinstance(out, CvrInputError), out
    assert peak < PEAK, f"peak {peak / MIB:.0f} MiB while refusing {path.name}"
    text = str(out)
    assert "\n" not in text
    for frag in fragments:
        assert frag in text, (frag, text)
    return text


# --------------------------------------------------------------------------- generators


def write_zeros(fh, compressor, nbytes: int) -> None:
    """Compress ``nbytes`` zero bytes into ``fh`` a chunk at a time (``compressor`` is a
    zlib compressobj or a BZ2Compressor)."""
    left = nbytes
    while left > 0:
        n = min(left, len(ZEROS))
        fh.write(compressor.compress(memoryview(ZEROS)[:n]))
        left -= n


def gzip_with_tail(data: bytes, extra: int, wbits: int = 31) -> bytes:
    """One zlib/gzip stream of ``data`` followed by ``extra`` zero bytes (level 1)."""
    import io

    out = io.BytesIO()
    c = zlib.compressobj(1, zlib.DEFLATED, wbits)
    out.write(c.compress(data))
    write_zeros(out, c, extra)
    out.write(c.flush())
    return out.getvalue()


def nrrd_text(fields: dict) -> bytes:
    body = "".join(f"{k}: {v}\n" for k, v in fields.items())
    return f"NRRD0004\n{body}".encode()


BASE = {"type": "uint8", "dimension": 3, "sizes": "4 4 4"}


def nrrd_file(path: Path, fields: dict, data: bytes = b"", blank: bool = True) -> Path:
    path.write_bytes(nrrd_text(fields) + (b"\n" if blank else b"") + data)
    return path


def gzip_nrrd_bomb(path: Path, inflate: int = BOMB) -> Path:
    """A gzip NRRD whose header says 4x4x4 uint8 (64 bytes) and whose stream inflates to
    ``inflate`` bytes of zeros."""
    with open(path, "wb") as fh:
        fh.write(nrrd_text({**BASE, "encoding": "gzip"}) + b"\n")
        c = zlib.compressobj(1, zlib.DEFLATED, 31)
        write_zeros(fh, c, inflate)
        fh.write(c.flush())
    return path


def bzip2_nrrd_bomb(path: Path, inflate: int = BOMB) -> Path:
    with open(path, "wb") as fh:
        fh.write(nrrd_text({**BASE, "encoding": "bzip2"}) + b"\n")
        c = bz2.BZ2Compressor(9)
        write_zeros(fh, c, inflate)
        fh.write(c.flush())
    return path


def nii_gz_bomb(path: Path, nib, inflate: int = BOMB) -> Path:
    """A .nii.gz of a 4x4x4 int16 volume whose gzip stream continues with ``inflate``
    zero bytes after the declared data."""
    img = nib.Nifti1Image(np.zeros((4, 4, 4), np.int16), np.eye(4))
    plain = path.with_name("plain.nii")
    nib.save(img, str(plain))
    path.write_bytes(gzip_with_tail(plain.read_bytes(), inflate))
    return path


def zlib_tiff_bomb(path: Path, tifffile, inflate: int = BOMB, pages: int = 3) -> Path:
    """A zlib TIFF of ``pages`` 4x4 uint8 pages whose first strip is replaced by a zlib
    stream inflating to ``inflate`` bytes (tifffile's fallback inflates a strip whole)."""
    a = np.zeros((pages, 4, 4) if pages > 1 else (4, 4), np.uint8)
    tifffile.imwrite(str(path), a, compression="zlib", photometric="minisblack")
    with tifffile.TiffFile(str(path)) as tif:
        page = tif.pages[0]
        at_off = page.tags["StripOffsets"].valueoffset
        at_cnt = page.tags["StripByteCounts"].valueoffset
    raw = bytearray(path.read_bytes())
    bomb = gzip_with_tail(b"", inflate, wbits=15)
    struct.pack_into("<I", raw, at_off, len(raw))
    struct.pack_into("<I", raw, at_cnt, len(bomb))
    path.write_bytes(bytes(raw) + bomb)
    return path


def mrc_gz(path: Path, mrcfile, a: np.ndarray, compression: str = "gzip") -> Path:
    with mrcfile.new(str(path), compression=compression, overwrite=True) as m:
        m.set_data(a)
        m.voxel_size = (0.5, 1.5, 2.5)
    return path


# --------------------------------------------------------------------------- fixtures


@pytest.fixture
def nrrd():
    return pytest.importorskip("nrrd")


@pytest.fixture
def nib():
    return pytest.importorskip("nibabel")


@pytest.fixture
def mrcfile():
    return pytest.importorskip("mrcfile")


@pytest.fixture
def tifffile():
    return pytest.importorskip("tifffile")


# --------------------------------------------------------------------------- bombs


@pytest.mark.parametrize("make", [gzip_nrrd_bomb, bzip2_nrrd_bomb], ids=["gzip", "bzip2"])
def test_nrrd_compressed_bomb_is_refused_at_the_first_extra_byte(tmp_path, nrrd, make):
    p = make(tmp_path / "bomb.nrrd")
    assert p.stat().st_size < 2 * MIB
    assert_one_line_error(encode(p, tmp_path), "bomb.nrrd", "more than the 64 bytes")
    refused_small(p, "more than the 64 bytes")


def test_nrrd_gzip_bomb_larger_than_the_address_space_is_refused(tmp_path, nrrd):
    """3 GiB of zeros in a 4.5 MB file: inflating it whole cannot fit under the 2 GiB limit."""
    p = gzip_nrrd_bomb(tmp_path / "big.nrrd", inflate=3 << 30)
    assert_one_line_error(encode(p, tmp_path), "more than the 64 bytes")


def test_nii_gz_bomb_is_refused(tmp_path, nib):
    p = nii_gz_bomb(tmp_path / "bomb.nii.gz", nib)
    assert_one_line_error(encode(p, tmp_path), "bomb.nii.gz", "more than")
    refused_small(p, "more than")


def test_nii_gz_declaring_more_than_memory_is_refused_up_front(tmp_path, nib):
    """A few hundred bytes declaring 2048^3 float32 (32 GiB): refused before inflating."""
    p = tmp_path / "huge.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((2, 2, 2), np.float32), np.eye(4)), str(p))
    raw = bytearray(gzip.decompress(p.read_bytes()))
    struct.pack_into("<4h", raw, 40, 3, 2048, 2048, 2048)
    p.write_bytes(gzip.compress(bytes(raw)))
    t0 = time.perf_counter()
    assert_one_line_error(encode(p, tmp_path), "huge.nii.gz", "memory")
    assert time.perf_counter() - t0 < 30


def test_nii_gz_hostile_extension_size_is_not_read(tmp_path, nib):
    """An extension claiming 2 GiB is skipped (only the fixed header is parsed)."""
    a = np.arange(64, dtype=np.int16).reshape(4, 4, 4)
    p = tmp_path / "ext.nii"
    nib.save(nib.Nifti1Image(a, np.eye(4)), str(p))
    raw = bytearray(p.read_bytes())
    raw[348:352] = b"\x01\0\0\0"  # "extensions follow" ...
    struct.pack_into("<f", raw, 108, 352 + 16)  # ... in 16 bytes before the data
    ext = struct.pack("<ii", 2**31 - 8, 0) + bytes(8)  # whose first claims 2 GiB
    data = raw[352:]
    g = tmp_path / "ext.nii.gz"
    g.write_bytes(gzip.compress(bytes(raw[:352]) + ext + bytes(data)))
    out, peak = peak_of(io_formats.read, g)
    assert not isinstance(out, Exception), out
    np.testing.assert_array_equal(out.data, a.T.astype(np.float32))
    assert peak < PEAK


def test_zlib_tiff_bomb_is_refused(tmp_path, tifffile):
    p = zlib_tiff_bomb(tmp_path / "bomb.tif", tifffile)
    assert p.stat().st_size < 2 * MIB
    with tifffile.TiffFile(str(p)) as tif:  # the declared pages are small
        assert tif.series[0].shape == (3, 4, 4)
    assert_one_line_error(encode(p, tmp_path), "bomb.tif", "inflates to more than")
    refused_small(p, "inflates to more than the 16 bytes")


def test_zlib_tiff_stack_slice_bomb_is_refused(tmp_path, tifffile):
    d = tmp_path / "stack"
    d.mkdir()
    for k in range(2):
        tifffile.imwrite(str(d / f"s{k}.tif"), np.zeros((4, 4), np.uint8), compression="zlib")
    bomb = zlib_tiff_bomb(tmp_path / "b.tif", tifffile, pages=1)
    with tifffile.TiffFile(str(bomb)) as tif:
        assert tif.pages[0].shape == (4, 4)
    os.replace(bomb, d / "s1.tif")
    refused_small(d, "inflates to more than")


def test_mrc_gz_bomb_and_extended_header_are_refused(tmp_path, mrcfile):
    a = np.zeros((4, 4, 4), np.int16)
    plain = tmp_path / "plain.mrc"
    with mrcfile.new(str(plain)) as m:
        m.set_data(a)
    p = tmp_path / "bomb.map.gz"
    p.write_bytes(gzip_with_tail(plain.read_bytes(), BOMB))
    assert_one_line_error(encode(p, tmp_path), "bomb.map.gz", "more than")
    refused_small(p, "more than")
    raw = bytearray(plain.read_bytes())
    struct.pack_into("<i", raw, 92, 2_000_000_000)  # NSYMBT: 2 GB of extended header
    q = tmp_path / "ext.mrc.bz2"
    q.write_bytes(bz2.compress(bytes(raw)))
    assert_one_line_error(encode(q, tmp_path), "ext.mrc.bz2", "NSYMBT")


# --------------------------------------------------------------------------- NRRD data files


def detached(tmp_path: Path, data_file: str, **extra) -> Path:
    return nrrd_file(
        tmp_path / "d.nhdr", {**BASE, "encoding": "raw", **extra, "data file": data_file}
    )


def test_detached_data_file_larger_than_declared_is_read_only_as_far_as_declared(tmp_path, nrrd):
    """A sparse 3 GiB data file for a 64-byte volume: the first 64 bytes are read, no more."""
    data = tmp_path / "big.raw"
    with open(data, "wb") as fh:
        fh.write(bytes(range(64)))
        fh.truncate(3 << 30)
    p = detached(tmp_path, "big.raw")
    res = encode(p, tmp_path)
    assert res.returncode == 0, res.stderr
    out, peak = peak_of(io_formats.read, p)
    np.testing.assert_array_equal(out.data.ravel(), np.arange(64, dtype=np.float32))
    assert peak < 8 * MIB


def test_detached_data_file_shorter_than_declared_is_refused(tmp_path, nrrd):
    (tmp_path / "short.raw").write_bytes(bytes(60))
    res = encode(detached(tmp_path, "short.raw"), tmp_path)
    assert_one_line_error(res, "short.raw", "64 bytes", "truncated")


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda d: "/dev/zero", "/dev/zero is a device"),
        (lambda d: (os.mkfifo(d / "fifo"), "fifo")[1], "fifo is a FIFO"),
        (lambda d: ((d / "sub").mkdir(), "sub")[1], "sub is a folder"),
    ],
    ids=["dev-zero", "fifo", "folder"],
)
def test_detached_data_file_that_is_no_regular_file_is_refused(tmp_path, nrrd, make, fragment):
    if not hasattr(os, "mkfifo") or not os.path.exists("/dev/zero"):
        pytest.skip("needs POSIX FIFOs and /dev/zero")
    p = detached(tmp_path, make(tmp_path))
    line = assert_one_line_error(encode(p, tmp_path, timeout=30), fragment, "data file 1 of 1")
    assert "not found" not in line


def test_line_skip_beyond_the_file_is_refused_at_once(tmp_path, nrrd):
    p = nrrd_file(tmp_path / "s.nrrd", {**BASE, "encoding": "raw", "line skip": 999999999})
    p.write_bytes(p.read_bytes() + bytes(64))
    t0 = time.perf_counter()
    assert_one_line_error(encode(p, tmp_path, timeout=30), "line skip: 999999999")
    assert time.perf_counter() - t0 < 20
    q = nrrd_file(tmp_path / "q.nrrd", {**BASE, "encoding": "raw", "line skip": 30}, b"a\nb\n" * 8)
    refused_small(q, "runs past the end of the file after 16 lines")
    detached_skip = detached(tmp_path, "/dev/null", **{"line skip": 3})
    refused_small(detached_skip, "/dev/null is a device")


def test_line_skip_within_the_file_still_works(tmp_path, nrrd):
    p = nrrd_file(
        tmp_path / "ok.nrrd", {**BASE, "encoding": "raw", "line skip": 2}, b"x\ny\n" + bytes(64)
    )
    assert io_formats.read(p).shape == (4, 4, 4)


def test_file_name_range_of_a_billion_is_refused_before_building_names(tmp_path, nrrd):
    fields = {**BASE, "sizes": "1 1 1000000000", "encoding": "raw"}
    p = nrrd_file(tmp_path / "r.nhdr", {**fields, "data file": "s%d.raw 1 1000000000 1 2"})
    t0 = time.perf_counter()
    out, peak = peak_of(io_formats.read, p)
    assert isinstance(out, CvrInputError) and "1,000,000,000 data files" in str(out), out
    assert time.perf_counter() - t0 < 1 and peak < 4 * MIB
    assert_one_line_error(encode(p, tmp_path, timeout=30), "more than the 131,072")
    wide = nrrd_file(
        tmp_path / "w.nhdr", {**BASE, "data file": "s%999999999d 1 4 1", "encoding": "raw"}
    )
    refused_small(wide, "one integer conversion")


def test_long_data_file_list_is_refused(tmp_path, nrrd):
    n = 140_000
    names = "".join(f"f{k}\n" for k in range(n))
    p = tmp_path / "l.nhdr"
    p.write_bytes(
        nrrd_text({**BASE, "sizes": f"1 1 {n}", "encoding": "raw", "data file": "LIST"})
        + names.encode()
        + b"\n"
    )
    refused_small(p, "140,000 data files")


def test_huge_sizes_are_reported_as_too_large_not_negative(tmp_path, nrrd):
    p = nrrd_file(
        tmp_path / "h.nrrd", {**BASE, "sizes": "99999999999999999999 1 1", "encoding": "raw"}
    )
    line = assert_one_line_error(encode(p, tmp_path), "99999999999999999999", "MAX_VOXELS")
    assert "negative" not in line
    zero = nrrd_file(tmp_path / "z.nrrd", {**BASE, "sizes": "4 0 4", "encoding": "raw"})
    refused_small(zero, "empty axis")
    text = nrrd_file(tmp_path / "t.nrrd", {**BASE, "sizes": "4 -4 4", "encoding": "raw"})
    refused_small(text, "t.nrrd")


def test_ascii_data_declaring_more_values_than_the_file_holds(tmp_path, nrrd):
    big = {**BASE, "sizes": "1000 1000 100", "encoding": "ascii"}
    refused_small(nrrd_file(tmp_path / "a.nrrd", big, b"1 2 3\n"), "cannot fit")
    short = nrrd_file(tmp_path / "b.nrrd", {**BASE, "encoding": "ascii"}, b"1    " * 40)
    refused_small(short, "only 40 of the 64 values")
    wide = nrrd_file(tmp_path / "c.nrrd", {**BASE, "encoding": "ascii"}, b"300 " * 64)
    refused_small(wide, "outside uint8")


def test_byte_skip_minus_one_needs_raw_encoding(tmp_path, nrrd):
    p = nrrd_file(tmp_path / "g.nrrd", {**BASE, "encoding": "gzip", "byte skip": -1})
    refused_small(p, "only valid with raw encoding")


def test_unit_singleton_4d_nrrd_gives_the_real_reason(tmp_path, nrrd):
    p = nrrd_file(
        tmp_path / "one.nrrd",
        {"type": "uint8", "dimension": 4, "sizes": "1 1 1 1", "encoding": "raw"},
        b"\x07",
    )
    line = assert_one_line_error(encode(p, tmp_path), "shape (1, 1, 1, 1)", "only 0 axes")
    assert "accepted only when they have length 1" not in line
    q = nrrd_file(tmp_path / "one3.nrrd", {**BASE, "sizes": "1 1 1", "encoding": "raw"}, b"\x07")
    res = encode(q, tmp_path)  # a 1x1x1 volume is within what the codec accepts
    assert res.returncode == 0, res.stderr
    assert io_formats.read(q).data.tolist() == [[[7.0]]]


# --------------------------------------------------------------------------- inputs and messages


def test_folder_as_input_says_it_is_a_folder(tmp_path):
    d = tmp_path / "vol.nrrd"
    d.mkdir()
    line = assert_one_line_error(
        encode(d, tmp_path), "vol.nrrd holds no .tif/.tiff files; give a volume file"
    )
    assert "not found" not in line


def test_fifo_as_input_is_refused_unopened(tmp_path):
    if not hasattr(os, "mkfifo"):
        pytest.skip("needs POSIX FIFOs")
    f = tmp_path / "v.nrrd"
    os.mkfifo(f)
    assert_one_line_error(encode(f, tmp_path, timeout=30), "is a FIFO")


def test_newline_in_a_file_name_gives_one_line(tmp_path, nrrd):
    p = tmp_path / "bad\nname.nrrd"
    p.write_bytes(b"garbage")
    assert_one_line_error(encode(p, tmp_path), "bad\\nname.nrrd", "not a NRRD file")
    q = nrrd_file(
        tmp_path / "two\nlines.nrrd", {**BASE, "sizes": "9999999 9999999 9", "encoding": "raw"}
    )
    assert_one_line_error(encode(q, tmp_path), "two\\nlines.nrrd", "MAX_VOXELS")


def test_python2_npy_header_reads_without_warnings(tmp_path):
    """An old .npy (Python 2 'L' integers) is read and nothing is printed before the result."""
    hdr = b"{'descr': '<i2', 'fortran_order': False, 'shape': (2L, 3L, 4L), }"
    hdr += b" " * (64 - 10 - len(hdr) - 1) + b"\n"
    p = tmp_path / "old.npy"
    p.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr + bytes(48))
    res = encode(p, tmp_path)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert io_formats.read(p).shape == (2, 3, 4)


def test_cifti2_is_named_as_unsupported(tmp_path, nib):
    from nibabel import cifti2

    axes = (
        cifti2.ScalarAxis(["a"]),
        cifti2.BrainModelAxis.from_mask(np.ones((2, 2, 2), bool), affine=np.eye(4)),
    )
    p = tmp_path / "c.dscalar.nii"
    cifti2.Cifti2Image(np.zeros((1, 8), np.float32), header=axes).to_filename(str(p))
    line = assert_one_line_error(encode(p, tmp_path), "c.dscalar.nii", "CIFTI-2")
    assert "AttributeError" not in line


# --------------------------------------------------------------------------- readers added


def test_ome_tiff_physical_sizes_become_spacing_in_mm(tmp_path, tifffile):
    a = np.arange(60, dtype=np.uint16).reshape(3, 4, 5)
    p = tmp_path / "o.ome.tif"
    meta = {
        "axes": "ZYX",
        "PhysicalSizeX": 0.5,  # no unit: micrometres (the OME default)
        "PhysicalSizeY": 250.0,
        "PhysicalSizeYUnit": "nm",
        "PhysicalSizeZ": 2.0,
        "PhysicalSizeZUnit": "mm",
    }
    tifffile.imwrite(str(p), a, metadata=meta)
    vol = io_formats.read(p)
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    np.testing.assert_allclose(vol.spacing, (2.0, 250e-6, 0.5e-3))
    assert vol.meta["spacing_source"] == "file"


@pytest.mark.parametrize(
    ("name", "compression"),
    [
        ("m.map.gz", "gzip"),
        ("m.map.bz2", "bzip2"),
        ("m.mrc.gz", "gzip"),
        ("m.mrc.bz2", "bzip2"),
    ],
)
def test_compressed_mrc_reads_like_mrcfile(tmp_path, mrcfile, name, compression):
    a = (np.arange(60, dtype=np.float32).reshape(3, 4, 5) - 7) / 3
    p = mrc_gz(tmp_path / name, mrcfile, a, compression)
    vol = io_formats.read(p)
    with mrcfile.open(str(p)) as m:
        ref = np.array(m.data)
    np.testing.assert_array_equal(vol.data, ref)
    assert vol.spacing == (2.5, 1.5, 0.5)
    assert io_formats.read(p).source_dtype == "float32"


def test_truncated_compressed_mrc_is_refused(tmp_path, mrcfile):
    plain = tmp_path / "t.mrc"
    with mrcfile.new(str(plain)) as m:
        m.set_data(np.zeros((4, 4, 4), np.int16))
    p = tmp_path / "t.mrc.gz"
    p.write_bytes(gzip.compress(plain.read_bytes()[:-10]))
    refused_small(p, "truncated")


def test_nifti_pair_reads_like_nibabel(tmp_path, nib):
    a = np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4)
    img = nib.Nifti1Pair(a, np.diag([0.5, 0.75, 2.0, 1.0]))
    img.header.set_slope_inter(2.0, -1.0)
    nib.save(img, str(tmp_path / "p.hdr"))
    ref = nib.load(str(tmp_path / "p.hdr")).get_fdata()
    for name in ("p.hdr", "p.img"):
        vol = io_formats.read(tmp_path / name)
        np.testing.assert_array_equal(vol.data, ref.T.astype(np.float32))
        assert vol.spacing == (2.0, 0.75, 0.5)
        assert vol.source_dtype == "int16"
    img_file = tmp_path / "p.img"
    img_file.write_bytes(img_file.read_bytes()[:-4])
    refused_small(tmp_path / "p.hdr", "truncated")
    img_file.unlink()
    refused_small(tmp_path / "p.hdr", "file not found")


def test_analyze_pair_is_named(tmp_path, nib):
    nib.save(nib.AnalyzeImage(np.zeros((2, 3, 4), np.int16), np.eye(4)), str(tmp_path / "a.hdr"))
    refused_small(tmp_path / "a.hdr", "Analyze")


# --------------------------------------------------------------------------- valid files still read


def test_gzip_and_bzip2_nrrd_read_like_pynrrd(tmp_path, nrrd):
    a = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6) * 97
    for enc in ("gzip", "bzip2"):
        p = tmp_path / f"v_{enc}.nrrd"
        nrrd.write(str(p), a, {"encoding": enc, "spacings": [1.0, 2.0, 3.0]}, index_order="C")
        ref, _ = nrrd.read(str(p), index_order="C")
        vol = io_formats.read(p)
        np.testing.assert_array_equal(vol.data, ref.astype(np.float32))
        assert vol.spacing == (3.0, 2.0, 1.0)


def test_gzip_nrrd_byte_skip_is_applied_after_decompression(tmp_path, nrrd):
    a = np.arange(64, dtype=np.uint8)
    p = nrrd_file(
        tmp_path / "s.nrrd",
        {**BASE, "encoding": "gzip", "byte skip": 5},
        gzip.compress(b"HEAD!" + a.tobytes()),
    )
    np.testing.assert_array_equal(io_formats.read(p).data.ravel(), a.astype(np.float32))


def test_detached_gzip_multi_file_nrrd(tmp_path, nrrd):
    a = np.arange(3 * 4 * 5, dtype=np.uint16).reshape(3, 4, 5)
    for k in range(3):
        (tmp_path / f"s{k}.raw.gz").write_bytes(gzip.compress(a[k].astype("<u2").tobytes()))
    p = nrrd_file(
        tmp_path / "m.nhdr",
        {
            "type": "uint16",
            "dimension": 3,
            "sizes": "5 4 3",
            "endian": "little",
            "encoding": "gzip",
            "data file": "s%d.raw.gz 0 2 1",
        },
    )
    vol = io_formats.read(p)
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    assert vol.meta["files"] == 3


def test_nii_gz_reads_like_nibabel(tmp_path, nib):
    rng = np.random.default_rng(7)
    a = rng.uniform(-1000.5, 3000.25, size=(5, 6, 7))
    for name, klass in (("v.nii.gz", nib.Nifti1Image), ("v2.nii.gz", nib.Nifti2Image)):
        img = klass(a, np.diag([0.5, 0.75, 2.0, 1.0]))
        img.set_data_dtype(np.int16)  # nibabel stores scaled int16 (scl_slope, scl_inter)
        p = tmp_path / name
        nib.save(img, str(p))
        back = nib.load(str(p))
        ref = back.get_fdata()
        vol = io_formats.read(p)
        np.testing.assert_allclose(vol.data, ref.T.astype(np.float32), rtol=1e-6)
        assert vol.spacing == (2.0, 0.75, 0.5)
        assert vol.meta["value_scale"] == (float(back.dataobj.slope), float(back.dataobj.inter))
        assert vol.source_dtype == "int16"


def test_zlib_tiff_still_reads(tmp_path, tifffile):
    a = np.arange(3 * 40 * 50, dtype=np.uint16).reshape(3, 40, 50)
    p = tmp_path / "z.tif"
    tifffile.imwrite(str(p), a, compression="zlib", photometric="minisblack", rowsperstrip=7)
    np.testing.assert_array_equal(io_formats.read(p).data, tifffile.imread(str(p)))
    tifffile.imwrite(str(p), a, compression="zlib", photometric="minisblack", tile=(16, 16))
    np.testing.assert_array_equal(io_formats.read(p).data, tifffile.imread(str(p)))


def test_core_imports_with_numpy_alone(tmp_path):
    """The readers' libraries are imported only when a file of their format is read."""
    import subprocess

    code = (
        "import sys\n"
        "for m in ('nrrd', 'nibabel', 'mrcfile', 'tifffile'):\n"
        "    sys.modules[m] = None\n"
        "import core.io.formats, core.files.guards\n"
        "print('ok')\n"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr


# --------------------------------------------------------------------------- VTK, Zarr, HDF5


def zlib_bomb(inflate: int = BOMB, wbits: int = 15) -> bytes:
    """A zlib (or gzip, ``wbits=31``) stream of ``inflate`` zero bytes (level 9, ~1000:1)."""
    import io

    out = io.BytesIO()
    c = zlib.compressobj(9, zlib.DEFLATED, wbits)
    write_zeros(out, c, inflate)
    out.write(c.flush())
    return out.getvalue()


def vti_text(extent: str, array: str, appended: bytes = b"", top: str = "") -> bytes:
    head = (
        f'<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" '
        f'header_type="UInt32"{top}>\n'
        f'<ImageData WholeExtent="{extent}" Origin="0 0 0" Spacing="1 1 1">\n'
        f'<Piece Extent="{extent}"><PointData>{array}</PointData></Piece>\n</ImageData>\n'
    )
    tail = b""
    if appended:
        tail = b'<AppendedData encoding="raw">\n_' + appended + b"\n</AppendedData>\n"
    return head.encode() + tail + b"</VTKFile>\n"


def test_vti_zlib_block_bomb_is_refused(tmp_path):
    """A 4x4x4 uint8 array whose one zlib block inflates to 200 MiB."""
    bomb = zlib_bomb()
    header = struct.pack("<4I", 1, 64, 0, len(bomb))
    array = '<DataArray type="UInt8" Name="a" format="appended" offset="0"/>'
    p = tmp_path / "bomb.vti"
    p.write_bytes(
        vti_text("0 3 0 3 0 3", array, header + bomb, ' compressor="vtkZLibDataCompressor"')
    )
    assert p.stat().st_size < 2 * MIB
    refused_small(p, "inflates past its declared 64 bytes")
    assert_one_line_error(encode(p, tmp_path), "bomb.vti", "inflates past")


def test_vti_and_vtk_sizes_checked_against_the_file(tmp_path):
    array = '<DataArray type="Float32" Name="a" format="appended" offset="0"/>'
    p = tmp_path / "short.vti"
    p.write_bytes(vti_text("0 999 0 999 0 999", array, struct.pack("<I", 4 * 10**9 % 2**32)))
    refused_small(p, "4,000,000,000 bytes", "truncated")
    p = tmp_path / "huge.vti"
    p.write_bytes(vti_text("0 99999999 0 99999999 0 99999999", array, b"\0" * 8))
    refused_small(p, "MAX_VOXELS")
    p = tmp_path / "short.vtk"
    p.write_bytes(
        b"# vtk DataFile Version 3.0\nt\nBINARY\nDATASET STRUCTURED_POINTS\n"
        b"DIMENSIONS 1000 1000 1000\nPOINT_DATA 1000000000\nSCALARS s float\n"
        b"LOOKUP_TABLE default\n" + bytes(64)
    )
    refused_small(p, "4,000,000,000 bytes of data", "truncated")
    assert_one_line_error(encode(p, tmp_path), "short.vtk", "truncated")


def test_vti_entity_expansion_is_refused(tmp_path):
    lol = "".join(f'<!ENTITY l{k} "{f"&l{k - 1};" * 10}">' for k in range(1, 10))
    p = tmp_path / "laughs.vti"
    p.write_text(
        f'<?xml version="1.0"?>\n<!DOCTYPE VTKFile [<!ENTITY l0 "lol">{lol}]>\n'
        '<VTKFile type="ImageData"><ImageData WholeExtent="0 0 0 0 0 0">&l9;</ImageData>'
        "</VTKFile>\n"
    )
    refused_small(p, "document type declaration")


def test_zarr_gzip_chunk_bomb_is_refused(tmp_path):
    zarr = pytest.importorskip("zarr")
    import numcodecs

    store = tmp_path / "bomb.zarr"
    zarr.create_array(store=str(store), shape=(64, 64, 64), chunks=(64, 64, 64), dtype="u1",
                      zarr_format=2, compressors=numcodecs.GZip())[:] = 1  # fmt: skip
    (store / "0.0.0").write_bytes(zlib_bomb(wbits=31))
    refused_small(store, "holds more than the 262,144 bytes")
    assert_one_line_error(encode(store, tmp_path), "bomb.zarr", "holds more than")


def test_zarr_chunk_that_is_a_device_is_refused(tmp_path):
    zarr = pytest.importorskip("zarr")
    store = tmp_path / "dev.zarr"
    zarr.create_array(store=str(store), shape=(4, 4, 4), chunks=(4, 4, 4), dtype="u1",
                      zarr_format=2, compressors=None)[:] = 1  # fmt: skip
    (store / "0.0.0").unlink()
    (store / "0.0.0").symlink_to("/dev/zero")
    refused_small(store, "a device")


def test_zarr_metadata_bounded(tmp_path):
    pytest.importorskip("zarr")
    store = tmp_path / "deep.zarr"
    store.mkdir()
    (store / ".zarray").write_text("[" * 100000 + "]" * 100000)
    out, _ = peak_of(io_formats.read, store)
    assert type(out).__name__ in ("CvrFormatError", "CvrInputError"), out
    assert "nested deeper" in str(out)


def test_hdf5_deflate_chunk_bomb_is_refused(tmp_path):
    h5py = pytest.importorskip("h5py")
    p = tmp_path / "bomb.h5"
    with h5py.File(p, "w") as f:
        ds = f.create_dataset("v", shape=(64, 64, 64), chunks=(64, 64, 64), dtype="u1",
                              compression="gzip")  # fmt: skip
        ds.id.write_direct_chunk((0, 0, 0), zlib_bomb())
    assert p.stat().st_size < 2 * MIB
    refused_small(p, "holds more than the 262,144 bytes")
    assert_one_line_error(encode(p, tmp_path), "bomb.h5", "holds more than")


def test_hdf5_external_storage_is_refused(tmp_path):
    h5py = pytest.importorskip("h5py")
    p = tmp_path / "ext.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("v", shape=(64, 64, 64), dtype="u1",
                         external=[("/dev/zero", 0, h5py.h5f.UNLIMITED)])  # fmt: skip
    refused_small(p, "external files")
