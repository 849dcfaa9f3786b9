"""Tests of core.io.formats: every reader against files written by an independent writer."""

from __future__ import annotations

import gzip
import os
import sys

import numpy as np
import pytest
from conftest import shared_data_path

from core.errors import CvrDependencyError, CvrInputError, CvrSettingsError
from core.io.formats import (
    MAX_VOXELS,
    SUPPORTED_EXTENSIONS,
    describe_formats,
    natural_sort_key,
    read,
    read_tiff_stack,
)

RNG = np.random.default_rng(20240611)


def full_range(shape, dtype) -> np.ndarray:
    """Random values of ``dtype`` that include its minimum and maximum (floats: +-1e6)."""
    dt = np.dtype(dtype)
    if dt.kind == "b":
        a = RNG.integers(0, 2, size=shape).astype(bool)
    elif dt.kind in "iu":
        info = np.iinfo(dt)
        a = RNG.integers(info.min, info.max, size=shape, dtype=dt, endpoint=True)
        a.flat[0], a.flat[-1] = info.min, info.max
    else:
        a = (RNG.standard_normal(shape) * 1e6).astype(dt)
    return a


def assert_exact(vol, expected: np.ndarray) -> None:
    """Voxels equal ``expected`` rounded to float32; integers up to 16 bits with no rounding."""
    assert vol.data.dtype == np.float32
    assert vol.data.flags.c_contiguous
    assert vol.data.shape == expected.shape
    np.testing.assert_array_equal(vol.data, expected.astype(np.float32))
    if expected.dtype.kind in "biu" and expected.dtype.itemsize <= 2:
        np.testing.assert_array_equal(vol.data.astype(np.float64), expected.astype(np.float64))


# --------------------------------------------------------------------------- generic


def test_supported_extensions_and_description():
    for ext in (".npy", ".raw", ".bin", ".dat", ".nrrd", ".nhdr", ".nii", ".nii.gz"):
        assert ext in SUPPORTED_EXTENSIONS
    for ext in (".mrc", ".map", ".ccp4", ".mrcs", ".tif", ".tiff"):
        assert ext in SUPPORTED_EXTENSIONS
    text = describe_formats()
    for ext in SUPPORTED_EXTENSIONS:
        assert ext in text
    for pkg in ("pynrrd", "nibabel", "mrcfile", "tifffile"):
        assert pkg in text


def test_missing_file(tmp_path):
    with pytest.raises(CvrInputError, match="file not found: .*nothere.nrrd"):
        read(tmp_path / "nothere.nrrd")


def test_unknown_extension_lists_supported(tmp_path):
    p = tmp_path / "vol.xyz"
    p.write_bytes(b"abc")
    with pytest.raises(CvrInputError, match=r"unknown volume file type 'vol.xyz'.*\.nrrd.*\.tiff"):
        read(p)


def test_bad_nan_policy_and_spacing(tmp_path):
    p = tmp_path / "v.npy"
    np.save(p, np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(CvrSettingsError, match="nan_policy"):
        read(p, nan_policy="ignore")
    with pytest.raises(CvrSettingsError, match="spacing"):
        read(p, spacing=(1.0, 0.0, 1.0))
    with pytest.raises(CvrSettingsError, match="spacing"):
        read(p, spacing=(1.0, 2.0))


def test_natural_sort_key():
    names = ["s10.tif", "s2.tif", "S1.tif", "s1b.tif", "s001.tif", "a.tif"]
    assert sorted(names, key=natural_sort_key) == [
        "a.tif",
        "S1.tif",
        "s001.tif",
        "s1b.tif",
        "s2.tif",
        "s10.tif",
    ]
    assert sorted(["x/img_100", "x/img_99", "x/img_9"], key=natural_sort_key) == [
        "x/img_9",
        "x/img_99",
        "x/img_100",
    ]


@pytest.mark.parametrize(
    ("module", "package", "name"),
    [
        ("nrrd", "pynrrd", "v.nrrd"),
        ("nibabel", "nibabel", "v.nii.gz"),
        ("mrcfile", "mrcfile", "v.mrc"),
        ("tifffile", "tifffile", "v.tif"),
    ],
)
def test_missing_dependency(tmp_path, monkeypatch, module, package, name):
    p = tmp_path / name
    p.write_bytes(b"\0" * 64)
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    with pytest.raises(CvrDependencyError, match=f"pip install {package}"):
        read(p)


def test_missing_dependency_for_stack(tmp_path, monkeypatch):
    for k in range(2):
        (tmp_path / f"s{k}.tif").write_bytes(b"\0")
    monkeypatch.setitem(sys.modules, "tifffile", None)
    with pytest.raises(CvrDependencyError, match="pip install tifffile"):
        read(tmp_path)


# --------------------------------------------------------------------------- .npy


@pytest.mark.parametrize("dtype", ["uint8", "int8", "int16", "uint16", "float32", "float64"])
def test_npy_roundtrip(tmp_path, dtype):
    a = full_range((5, 6, 7), dtype)
    p = tmp_path / "vol.npy"
    np.save(p, a)
    vol = read(p)
    assert_exact(vol, a)
    assert vol.source_dtype == dtype
    assert vol.source == "vol.npy"
    assert vol.spacing == (1.0, 1.0, 1.0)
    assert vol.meta["spacing_source"] == "default"
    assert vol.meta["format"] == "NumPy"


def test_npy_fortran_order_uppercase_ext_and_spacing_override(tmp_path):
    a = np.asfortranarray(full_range((3, 4, 5), "int16"))
    p = tmp_path / "VOL.NPY"
    with open(p, "wb") as fh:  # np.save(path) would append ".npy"
        np.save(fh, a)
    vol = read(p, spacing=(2.0, 3.0, 4.0))
    assert_exact(vol, a)
    assert vol.spacing == (2.0, 3.0, 4.0)
    assert vol.meta["spacing_source"] == "user"


def test_npy_bool_becomes_uint8(tmp_path):
    a = full_range((2, 3, 4), bool)
    np.save(tmp_path / "b.npy", a)
    vol = read(tmp_path / "b.npy")
    assert_exact(vol, a.astype(np.uint8))
    assert vol.source_dtype == "uint8"


def test_npy_squeezes_singleton_4d(tmp_path):
    a = full_range((1, 3, 4, 5), "uint8")
    np.save(tmp_path / "s.npy", a)
    assert_exact(read(tmp_path / "s.npy"), a[0])
    b = full_range((3, 1, 4, 5), "uint8")
    np.save(tmp_path / "t.npy", b)
    assert_exact(read(tmp_path / "t.npy"), b[:, 0])


@pytest.mark.parametrize(
    ("shape", "match"),
    [((4, 5), "2-D"), ((2, 3, 4, 5), "4-D"), ((1, 1, 4, 5), "4-D"), ((7,), "1-D")],
)
def test_npy_wrong_dimensionality(tmp_path, shape, match):
    np.save(tmp_path / "w.npy", np.zeros(shape, np.uint8))
    with pytest.raises(CvrInputError, match=match):
        read(tmp_path / "w.npy")


def test_npy_rejects_complex_object_structured(tmp_path):
    np.save(tmp_path / "c.npy", np.zeros((2, 2, 2), np.complex64))
    with pytest.raises(CvrInputError, match="complex"):
        read(tmp_path / "c.npy")
    np.save(tmp_path / "o.npy", np.zeros((2, 2, 2), object), allow_pickle=True)
    with pytest.raises(CvrInputError, match="object"):
        read(tmp_path / "o.npy")
    np.save(tmp_path / "s.npy", np.zeros((2, 2, 2), [("a", "u1"), ("b", "f4")]))
    with pytest.raises(CvrInputError, match="structured"):
        read(tmp_path / "s.npy")


def test_npy_garbage_and_truncated(tmp_path):
    g = tmp_path / "g.npy"
    g.write_bytes(b"this is not an array" * 10)
    with pytest.raises(CvrInputError, match=r"cannot read g\.npy as NumPy \.npy") as info:
        read(g)
    assert "\n" not in str(info.value)
    t = tmp_path / "t.npy"
    np.save(t, np.zeros((10, 10, 10), np.int16))
    t.write_bytes(t.read_bytes()[:500])
    with pytest.raises(CvrInputError, match=r"cannot read t\.npy"):
        read(t)


def test_npy_absurd_header_refused_before_mapping(tmp_path):
    p = tmp_path / "huge.npy"
    with open(p, "wb") as fh:  # a valid header declaring 2**35 voxels, no data at all
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "|u1", "fortran_order": False, "shape": (2**12, 2**12, 2**11)}
        )
    with pytest.raises(CvrInputError, match="MAX_VOXELS"):
        read(p)


def test_nan_policy(tmp_path):
    a = np.ones((2, 3, 4), np.float32)
    a[0, 1, 2] = np.nan
    a[1, 2, 3] = np.inf
    np.save(tmp_path / "n.npy", a)
    with pytest.raises(CvrInputError, match="2 NaN/Inf"):
        read(tmp_path / "n.npy")
    vol = read(tmp_path / "n.npy", nan_policy="zero")
    expected = np.where(np.isfinite(a), a, 0)
    assert_exact(vol, expected)


# --------------------------------------------------------------------------- raw


@pytest.mark.parametrize("ext", [".raw", ".bin", ".dat", ".RAW"])
@pytest.mark.parametrize(
    ("dtype", "endian"),
    [
        ("uint8", "little"),
        ("int16", "little"),
        ("int16", "big"),
        ("uint16", "big"),
        ("float32", "big"),
        ("float64", "little"),
    ],
)
def test_raw_roundtrip(tmp_path, ext, dtype, endian):
    a = full_range((4, 5, 6), dtype)
    p = tmp_path / f"vol{ext}"
    a.astype(np.dtype(dtype).newbyteorder("<" if endian == "little" else ">")).tofile(p)
    vol = read(p, raw_shape=(4, 5, 6), raw_dtype=dtype, raw_endian=endian)
    assert_exact(vol, a)
    assert vol.source_dtype == dtype
    assert vol.source == f"vol{ext}"
    assert vol.meta["spacing_source"] == "default"


def test_raw_int16_full_range_exact_and_byte_order_matters(tmp_path):
    a = np.arange(-32768, 32768, dtype=np.int32).astype(np.int16).reshape(16, 64, 64)
    p = tmp_path / "all.raw"
    a.astype(">i2").tofile(p)
    assert_exact(read(p, raw_shape=(16, 64, 64), raw_dtype="int16", raw_endian="big"), a)
    swapped = read(p, raw_shape=(16, 64, 64), raw_dtype="int16")  # wrong order: not equal
    assert not np.array_equal(swapped.data, a)
    assert_exact(swapped, a.byteswap())


def test_raw_offset_and_numpy_dtype(tmp_path):
    a = full_range((3, 4, 5), "uint16")
    p = tmp_path / "h.dat"
    p.write_bytes(b"HEADER--" + a.astype("<u2").tobytes())
    vol = read(p, raw_shape=[3, 4, 5], raw_dtype=np.uint16, raw_offset=8)
    assert_exact(vol, a)


def test_raw_missing_options(tmp_path):
    p = tmp_path / "v.raw"
    p.write_bytes(bytes(8))
    with pytest.raises(CvrInputError, match="give raw_shape and raw_dtype"):
        read(p)
    with pytest.raises(CvrInputError, match=r"give raw_dtype \("):
        read(p, raw_shape=(2, 2, 2))
    with pytest.raises(CvrInputError, match=r"give raw_shape \("):
        read(p, raw_dtype="uint8")


def test_raw_name_hint(tmp_path):
    p = tmp_path / "head_8x4x2_uint16.raw"
    p.write_bytes(bytes(128))
    with pytest.raises(CvrInputError, match=r"suggests raw_shape=\(2, 4, 8\), raw_dtype='uint16'"):
        read(p)


def test_raw_size_mismatch_gives_both_sizes(tmp_path):
    p = tmp_path / "v.raw"
    p.write_bytes(bytes(1000))
    with pytest.raises(CvrInputError, match=r"has 1,000 bytes .* needs 2,000 bytes"):
        read(p, raw_shape=(10, 10, 10), raw_dtype="int16")
    with pytest.raises(CvrInputError, match=r"has 1,000 bytes .* needs 1,004 bytes"):
        read(p, raw_shape=(10, 10, 10), raw_dtype="uint8", raw_offset=4)
    with pytest.raises(CvrInputError, match="would fit raw_dtype uint8"):
        read(p, raw_shape=(10, 10, 10), raw_dtype="float32")


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"raw_shape": (2, 2), "raw_dtype": "uint8"}, "raw_shape must be 3 positive"),
        ({"raw_shape": (2, 2, -2), "raw_dtype": "uint8"}, "raw_shape must be 3 positive"),
        ({"raw_shape": (2, 2, 2.0), "raw_dtype": "uint8"}, "raw_shape must be 3 positive"),
        ({"raw_shape": 8, "raw_dtype": "uint8"}, "raw_shape must be 3 positive"),
        ({"raw_shape": (2, 2, 2), "raw_dtype": "complex64"}, "not a real numeric"),
        ({"raw_shape": (2, 2, 2), "raw_dtype": "nonsense"}, "not a NumPy dtype"),
        ({"raw_shape": (2, 2, 2), "raw_dtype": "uint8", "raw_endian": "middle"}, "raw_endian"),
        ({"raw_shape": (2, 2, 1), "raw_dtype": ">i2"}, "contradicts raw_endian"),
        ({"raw_shape": (2, 2, 2), "raw_dtype": "uint8", "raw_offset": -1}, "raw_offset"),
        ({"raw_shape": (2, 2, 2), "raw_dtype": "uint8", "raw_offset": 1.5}, "raw_offset"),
    ],
)
def test_raw_bad_options(tmp_path, options, match):
    p = tmp_path / "v.raw"
    p.write_bytes(bytes(8))
    with pytest.raises(CvrSettingsError, match=match):
        read(p, **options)


def test_raw_absurd_shape_refused(tmp_path):
    p = tmp_path / "v.raw"
    p.write_bytes(bytes(8))
    with pytest.raises(CvrInputError, match="MAX_VOXELS"):
        read(p, raw_shape=(2**12, 2**12, 2**11), raw_dtype="uint8")
    assert MAX_VOXELS == 2**34


# --------------------------------------------------------------------------- NRRD


@pytest.fixture
def nrrd():
    return pytest.importorskip("nrrd")


@pytest.mark.parametrize("encoding", ["raw", "gzip", "ascii"])
def test_nrrd_attached_roundtrip(tmp_path, nrrd, encoding):
    a = full_range((4, 5, 6), "int16")
    p = tmp_path / "v.nrrd"
    # NRRD per-axis fields are listed fastest axis first: (axis 2, axis 1, axis 0).
    nrrd.write(str(p), a, {"spacings": [0.5, 0.75, 2.0], "encoding": encoding}, index_order="C")
    vol = read(p)
    assert_exact(vol, a)
    assert vol.spacing == (2.0, 0.75, 0.5)
    assert vol.source_dtype == "int16"
    assert vol.source == "v.nrrd"
    assert vol.meta["spacing_source"] == "file"


def test_nrrd_space_directions_origin_and_affine(tmp_path, nrrd):
    a = full_range((3, 4, 5), "uint16")
    dirs_f = np.array([[0.0, 0.5, 0.0], [-0.8, 0.0, 0.0], [0.0, 0.0, 1.25]])  # rows: file axes
    o = np.array([10.0, -20.0, 30.0])
    p = tmp_path / "s.nrrd"
    header = {"space": "left-posterior-superior", "space directions": dirs_f, "space origin": o}
    nrrd.write(str(p), a, header, index_order="C")
    vol = read(p)
    assert_exact(vol, a)
    np.testing.assert_allclose(vol.spacing, [1.25, 0.8, 0.5])
    # origin[k] = o . d_k / |d_k| with d_k the direction of array axis k (file axis 2 - k)
    np.testing.assert_allclose(vol.origin, [30.0, -10.0, -20.0])
    m = np.array(vol.meta["index_to_world"])
    idx = np.array([2, 3, 4])
    world = o + idx[2] * dirs_f[0] + idx[1] * dirs_f[1] + idx[0] * dirs_f[2]
    np.testing.assert_allclose(m @ np.append(idx, 1.0), np.append(world, 1.0))
    assert vol.meta["world_space"] == "left-posterior-superior"


def test_nrrd_detached_single_file(tmp_path, nrrd):
    a = full_range((3, 4, 5), "float32")
    p = tmp_path / "d.nhdr"
    nrrd.write(str(p), a, {"spacings": [1.0, 2.0, 3.0]}, detached_header=True, index_order="C")
    vol = read(p)
    assert_exact(vol, a)
    assert vol.spacing == (3.0, 2.0, 1.0)
    assert vol.meta["files"] == 1


def _slices_header(tmp_path, a, data_file_line, endian="little", extra=""):
    sizes = " ".join(str(s) for s in a.shape[::-1])
    text = (
        "NRRD0004\n# detached header, one file per block\ntype: short\n"
        f"dimension: {a.ndim}\nsizes: {sizes}\nspacings: 1.1 2.2 3.3\nendian: {endian}\n"
        f"encoding: raw\n{extra}{data_file_line}\n"
    )
    p = tmp_path / "multi.nhdr"
    p.write_text(text)
    return p


def test_nrrd_multi_file_printf_list(tmp_path, nrrd):
    a = full_range((12, 3, 4), "int16")
    for k in range(12):
        a[k].astype("<i2").tofile(tmp_path / f"sl.{k + 1}")
    p = _slices_header(tmp_path, a, "data file: sl.%d 1 12 1")
    vol = read(p)
    assert_exact(vol, a)
    assert vol.spacing == (3.3, 2.2, 1.1)
    assert vol.meta["files"] == 12


def test_nrrd_multi_file_descending_padded_big_endian(tmp_path, nrrd):
    a = full_range((4, 3, 2), "int16")
    for k in range(4):  # file 'b006' holds slice 0, 'b004' slice 1, ...
        a[k].astype(">i2").tofile(tmp_path / f"b{6 - 2 * k:03d}")
    p = _slices_header(tmp_path, a, "data file: b%03d 6 0 -2", endian="big")
    assert_exact(read(p), a)


def test_nrrd_multi_file_list_with_subdim_and_byte_skip(tmp_path, nrrd):
    a = full_range((2, 3, 4), "int16")
    names = []
    for k0 in range(2):
        for k1 in range(3):  # subdim 1: one row of 4 values per file, behind a 6-byte header
            name = f"row {k0}-{k1}.bin"
            (tmp_path / name).write_bytes(b"HDR123" + a[k0, k1].astype("<i2").tobytes())
            names.append(name)
    p = _slices_header(
        tmp_path, a, "data file: LIST 1\n" + "\n".join(names), extra="byte skip: 6\n"
    )
    vol = read(p)
    assert_exact(vol, a)
    assert vol.meta["files"] == 6


def test_nrrd_missing_data_file(tmp_path, nrrd):
    a = np.zeros((3, 2, 2), np.int16)
    for k in (1, 2):
        a[k - 1].tofile(tmp_path / f"sl.{k}")
    p = _slices_header(tmp_path, a, "data file: sl.%d 1 3 1")
    with pytest.raises(CvrInputError, match=r"file not found: .*sl\.3 \(data file 3 of 3"):
        read(p)


def test_nrrd_wrong_file_count_and_bad_range(tmp_path, nrrd):
    a = np.zeros((3, 2, 2), np.int16)
    p = _slices_header(tmp_path, a, "data file: sl.%d 1 2 1")
    with pytest.raises(CvrInputError, match="names 2 data file"):
        read(p)
    p = _slices_header(tmp_path, a, "data file: sl.%d 1 3 0")
    with pytest.raises(CvrInputError, match="step must not be 0"):
        read(p)


def test_nrrd_squeeze_singleton_and_reject_vector(tmp_path, nrrd):
    a = full_range((1, 3, 4, 5), "uint8")
    nrrd.write(str(tmp_path / "s.nrrd"), a, index_order="C")
    assert_exact(read(tmp_path / "s.nrrd"), a[0])
    b = full_range((3, 4, 5, 3), "uint8")
    nrrd.write(str(tmp_path / "rgb.nrrd"), b, index_order="C")
    with pytest.raises(CvrInputError, match="4-D"):
        read(tmp_path / "rgb.nrrd")


def test_nrrd_garbage_and_broken(tmp_path, nrrd):
    g = tmp_path / "g.nrrd"
    g.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(CvrInputError, match="not a NRRD file"):
        read(g)
    b = tmp_path / "b.nrrd"
    b.write_bytes(
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 four 4\nencoding: raw\n\n" + bytes(8)
    )
    with pytest.raises(CvrInputError, match=r"cannot read b\.nrrd as NRRD") as info:
        read(b)
    assert "\n" not in str(info.value)
    t = tmp_path / "t.nrrd"
    t.write_bytes(
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n\n" + bytes(8)
    )
    with pytest.raises(CvrInputError, match=r"t\.nrrd as NRRD"):
        read(t)


def test_nrrd_absurd_sizes_refused(tmp_path, nrrd):
    p = tmp_path / "h.nhdr"
    p.write_text(
        "NRRD0004\ntype: float\ndimension: 3\nsizes: 4096 4096 4096\nencoding: raw\n"
        "data file: nowhere.raw\n"
    )
    with pytest.raises(CvrInputError, match="MAX_VOXELS"):
        read(p)


# --------------------------------------------------------------------------- NIfTI


@pytest.fixture
def nib():
    return pytest.importorskip("nibabel")


@pytest.mark.parametrize("name", ["v.nii", "v.nii.gz", "V.NII.GZ"])
def test_nifti_roundtrip_axes_spacing_affine(tmp_path, nib, name):
    a = full_range((4, 5, 6), "int16")  # array order (k, j, i)
    affine = np.array(
        [[0.0, 0.0, -1.5, 40.0], [0.0, 2.0, 0.0, -30.0], [0.7, 0.0, 0.0, 12.0], [0, 0, 0, 1]]
    )
    img = nib.Nifti1Image(a.T, affine)  # nibabel indexes (i, j, k), i fastest on disk
    img.header.set_zooms((0.7, 2.0, 1.5))  # |affine columns| of i, j, k
    nib.save(img, str(tmp_path / name))
    vol = read(tmp_path / name)
    assert_exact(vol, a)
    np.testing.assert_allclose(vol.spacing, (1.5, 2.0, 0.7))
    assert vol.source_dtype == "int16"
    m = np.array(vol.meta["index_to_world"])
    idx = np.array([3, 1, 2])
    np.testing.assert_allclose(m @ np.append(idx, 1), affine @ np.append(idx[::-1], 1))
    # origin along each array axis' own direction: axis 0 (k) -> -x, 1 (j) -> +y, 2 (i) -> +z
    np.testing.assert_allclose(vol.origin, (-40.0, -30.0, 12.0))
    assert vol.meta["orientation"] == "LAS"


def test_nifti_scaling_applied_and_4d(tmp_path, nib):
    a = full_range((3, 4, 5), "uint8")
    img = nib.Nifti1Image(a.T, np.eye(4))
    img.header.set_slope_inter(2.0, -10.0)
    nib.save(img, str(tmp_path / "s.nii"))
    vol = read(tmp_path / "s.nii")
    assert_exact(vol, 2.0 * a.astype(np.float64) - 10.0)
    assert vol.source_dtype == "uint8"
    assert vol.meta["value_scale"] == (2.0, -10.0)

    nib.save(nib.Nifti1Image(a.T[..., None], np.eye(4)), str(tmp_path / "one.nii"))
    assert_exact(read(tmp_path / "one.nii"), a)
    two = np.stack([a.T, a.T], axis=-1)
    nib.save(nib.Nifti1Image(two, np.eye(4)), str(tmp_path / "two.nii"))
    with pytest.raises(CvrInputError, match="2 volumes"):
        read(tmp_path / "two.nii")


def test_nifti_2d_and_garbage(tmp_path, nib):
    nib.save(nib.Nifti1Image(np.zeros((4, 5), np.int16), np.eye(4)), str(tmp_path / "f.nii"))
    with pytest.raises(CvrInputError, match="2-D"):
        read(tmp_path / "f.nii")
    g = tmp_path / "g.nii.gz"
    g.write_bytes(gzip.compress(b"not a nifti header" * 30))
    with pytest.raises(CvrInputError, match=r"cannot read g\.nii\.gz as NIfTI"):
        read(g)
    h = tmp_path / "h.nii"
    h.write_bytes(b"\x01" * 100)
    with pytest.raises(CvrInputError, match="NIfTI"):
        read(h)


def test_nifti_rgb_rejected(tmp_path, nib):
    rgb = np.zeros((3, 4, 5), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    nib.save(nib.Nifti1Image(rgb, np.eye(4)), str(tmp_path / "rgb.nii"))
    with pytest.raises(CvrInputError, match="structured"):
        read(tmp_path / "rgb.nii")


# --------------------------------------------------------------------------- MRC


@pytest.fixture
def mrcfile():
    return pytest.importorskip("mrcfile")


@pytest.mark.parametrize("ext", [".mrc", ".map", ".ccp4", ".mrcs"])
@pytest.mark.parametrize("dtype", ["int8", "int16", "uint16", "float32"])
def test_mrc_roundtrip(tmp_path, mrcfile, ext, dtype):
    a = full_range((3, 4, 5), dtype)  # mrcfile order: (z, y, x)
    p = tmp_path / f"m{ext}"
    with mrcfile.new(str(p)) as m:
        m.set_data(a)
        m.voxel_size = (0.5, 1.5, 2.5)  # (x, y, z)
        m.header.origin = (10.0, 20.0, 30.0)
    vol = read(p)
    assert_exact(vol, a)
    assert vol.spacing == (2.5, 1.5, 0.5)
    assert vol.origin == (30.0, 20.0, 10.0)
    assert vol.source_dtype == dtype


def test_mrc_nstart_origin_and_unset_voxel_size(tmp_path, mrcfile):
    a = full_range((3, 4, 5), "float32")
    with mrcfile.new(str(tmp_path / "n.mrc")) as m:
        m.set_data(a)
        m.voxel_size = (2.0, 2.0, 4.0)
        m.header.nxstart, m.header.nystart, m.header.nzstart = 1, 2, 3
    vol = read(tmp_path / "n.mrc")
    assert vol.origin == (12.0, 4.0, 2.0)
    with mrcfile.new(str(tmp_path / "z.mrc")) as m:
        m.set_data(a)
        m.voxel_size = 0.0
    vol = read(tmp_path / "z.mrc")
    assert vol.spacing == (1.0, 1.0, 1.0)
    assert vol.meta["spacing_source"] == "default"


def test_mrc_errors(tmp_path, mrcfile):
    with mrcfile.new(str(tmp_path / "c.mrc")) as m:
        m.set_data(np.zeros((2, 3, 4), np.complex64))
    with pytest.raises(CvrInputError, match="complex"):
        read(tmp_path / "c.mrc")
    with mrcfile.new(str(tmp_path / "i.mrc")) as m:
        m.set_data(np.zeros((3, 4), np.float32))
    with pytest.raises(CvrInputError, match="2-D"):
        read(tmp_path / "i.mrc")
    g = tmp_path / "g.mrc"
    g.write_bytes(bytes(2000))
    with pytest.raises(CvrInputError, match=r"cannot read g\.mrc as MRC"):
        read(g)
    with mrcfile.new(str(tmp_path / "t.mrc")) as m:
        m.set_data(np.zeros((8, 8, 8), np.float32))
    t = tmp_path / "t.mrc"
    t.write_bytes(t.read_bytes()[:-100])
    with pytest.raises(CvrInputError, match=r"cannot read t\.mrc as MRC"):
        read(t)


def test_mrc_absurd_header_refused(tmp_path, mrcfile):
    p = tmp_path / "h.mrc"
    with mrcfile.new(str(p)) as m:
        m.set_data(np.zeros((2, 2, 2), np.uint8))
    raw = bytearray(p.read_bytes())
    raw[0:12] = np.array([4096, 4096, 2048], "<i4").tobytes()  # nx, ny, nz
    raw[28:40] = np.array([4096, 4096, 2048], "<i4").tobytes()  # mx, my, mz
    p.write_bytes(bytes(raw))
    with pytest.raises(CvrInputError, match="MAX_VOXELS"):
        read(p)


# --------------------------------------------------------------------------- TIFF


@pytest.fixture
def tifffile():
    return pytest.importorskip("tifffile")


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "int16", "float32"])
def test_tiff_multipage_roundtrip(tmp_path, tifffile, dtype):
    a = full_range((4, 5, 6), dtype)
    tifffile.imwrite(tmp_path / "m.tif", a, photometric="minisblack")
    vol = read(tmp_path / "m.tif")
    assert_exact(vol, a)
    assert vol.source_dtype == dtype
    assert vol.spacing == (1.0, 1.0, 1.0)
    assert vol.meta["spacing_source"] == "default"


def test_tiff_imagej_spacing(tmp_path, tifffile):
    a = full_range((3, 4, 5), "uint16")
    tifffile.imwrite(
        tmp_path / "ij.TIFF",
        a,
        imagej=True,
        resolution=(1 / 0.25, 1 / 0.5),
        metadata={"spacing": 2.0, "unit": "um", "axes": "ZYX"},
    )
    vol = read(tmp_path / "ij.TIFF")
    assert_exact(vol, a)
    assert vol.spacing == (2.0, 0.5, 0.25)
    assert vol.meta["spacing_source"] == "file"


def test_tiff_rejects_2d_rgb_garbage(tmp_path, tifffile):
    tifffile.imwrite(tmp_path / "flat.tif", np.zeros((5, 6), np.uint8))
    with pytest.raises(CvrInputError, match="2-D.*directory or a glob"):
        read(tmp_path / "flat.tif")
    tifffile.imwrite(tmp_path / "rgb.tif", np.zeros((2, 5, 6, 3), np.uint8), photometric="rgb")
    with pytest.raises(CvrInputError, match="4-D"):
        read(tmp_path / "rgb.tif")
    planar = np.zeros((3, 5, 6), np.uint8)  # one RGB page, planes first: not a volume
    tifffile.imwrite(tmp_path / "planar.tif", planar, photometric="rgb", planarconfig="separate")
    with pytest.raises(CvrInputError, match="3 colour/sample channels"):
        read(tmp_path / "planar.tif")
    (tmp_path / "g.tif").write_bytes(b"II*\0garbage" * 20)
    with pytest.raises(CvrInputError, match=r"cannot read g\.tif as TIFF"):
        read(tmp_path / "g.tif")


def _write_slices(tifffile, folder, a, pattern="slice_{}.tif"):
    folder.mkdir(exist_ok=True)
    for k in range(a.shape[0]):  # unpadded numbers: lexical order would put 10 before 2
        tifffile.imwrite(folder / pattern.format(k + 1), a[k])


def test_tiff_stack_directory_natural_order(tmp_path, tifffile):
    a = full_range((12, 4, 5), "uint16")
    _write_slices(tifffile, tmp_path / "stack", a)
    (tmp_path / "stack" / "._slice_3.tif").write_bytes(b"resource fork")  # hidden: ignored
    (tmp_path / "stack" / "notes.txt").write_text("not a slice")
    vol = read(tmp_path / "stack")
    assert_exact(vol, a)
    assert vol.source == "stack"
    assert vol.meta["files"] == 12
    assert vol.meta["first_file"] == "slice_1.tif"
    assert vol.meta["spacing_source"] == "default"


def test_tiff_stack_glob(tmp_path, tifffile):
    a = full_range((11, 3, 4), "float32")
    _write_slices(tifffile, tmp_path / "g", a, "img{}.TIF")
    tifffile.imwrite(tmp_path / "g" / "other_1.tif", np.zeros((3, 4), np.float32))
    vol = read(str(tmp_path / "g" / "img*.TIF"), spacing=(5.0, 1.0, 1.0))
    assert_exact(vol, a)
    assert vol.spacing == (5.0, 1.0, 1.0)
    assert vol.source == "img*.TIF"


def test_tiff_stack_explicit_list_keeps_order(tmp_path, tifffile):
    a = full_range((3, 2, 2), "uint8")
    _write_slices(tifffile, tmp_path / "l", a)
    files = [tmp_path / "l" / f"slice_{k}.tif" for k in (3, 1, 2)]
    assert_exact(read_tiff_stack(files), a[[2, 0, 1]])


def test_tiff_stack_errors(tmp_path, tifffile):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CvrInputError, match="holds no .tif/.tiff files"):
        read(tmp_path / "empty")
    with pytest.raises(CvrInputError, match="no files match"):
        read(str(tmp_path / "empty" / "*.tif"))
    _write_slices(tifffile, tmp_path / "one", np.zeros((1, 3, 3), np.uint8))
    with pytest.raises(CvrInputError, match="at least 2 slice files"):
        read(tmp_path / "one")
    (tmp_path / "one" / "x.png").write_bytes(b"png")
    with pytest.raises(CvrInputError, match="not .tif/.tiff"):
        read(str(tmp_path / "one" / "*"))
    mixed = tmp_path / "mixed"
    _write_slices(tifffile, mixed, np.zeros((2, 3, 3), np.uint8))
    tifffile.imwrite(mixed / "slice_3.tif", np.zeros((3, 4), np.uint8))
    with pytest.raises(CvrInputError, match=r"slice_3\.tif: slice shape \(3, 4\)"):
        read(mixed)
    tifffile.imwrite(mixed / "slice_3.tif", np.zeros((3, 3), np.uint16))
    with pytest.raises(CvrInputError, match="dtype uint16 differs"):
        read(mixed)
    tifffile.imwrite(mixed / "slice_3.tif", np.zeros((2, 3, 3), np.uint8))
    with pytest.raises(CvrInputError, match="one 2-D image"):
        read(mixed)


# --------------------------------------------------------------------------- shared data


def test_shared_headsq_detached_multifile(nrrd):
    path = shared_data_path("headsq_ct", "quarter.nhdr")
    expected = np.load(shared_data_path("headsq_ct", "headsq_ct.npy"))
    vol = read(path)
    assert_exact(vol, expected)
    assert vol.shape == (93, 64, 64)
    assert vol.spacing == (1.5, 3.2, 3.2)
    assert vol.source_dtype == "int16"
    assert vol.source == "quarter.nhdr"
    assert vol.meta["files"] == 93


def test_shared_mni152_nifti(nib):
    path = shared_data_path("mni152_t1", "mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz")
    expected = np.load(shared_data_path("mni152_t1", "mni152_t1.npy"))
    vol = read(path)
    assert_exact(vol, expected)
    assert vol.shape == (189, 233, 197)
    assert vol.spacing == (1.0, 1.0, 1.0)
    assert vol.source_dtype == "uint8"


def test_shared_nucleon_raw():
    path = shared_data_path("nucleon", "nucleon_41x41x41_uint8.raw")
    vol = read(path, raw_shape=(41, 41, 41), raw_dtype="uint8")
    assert_exact(vol, np.load(shared_data_path("nucleon", "nucleon.npy")))
    assert vol.source_dtype == "uint8"
    assert vol.data.max() == 249.0


@pytest.mark.parametrize(("name", "n"), [("neghip", 66), ("ironprot", 68)])
def test_shared_npy(name, n):
    path = shared_data_path(name, f"{name}.npy")
    vol = read(path)
    assert vol.shape == (n, n, n)
    assert vol.source_dtype == "uint8"
    assert vol.nbytes_source == n**3
    assert_exact(vol, np.load(path))


def test_shared_data_dir_fixture(shared_data_dir):
    assert (shared_data_dir / "README.md").is_file()


def test_shared_data_path_env_override_and_skip(tmp_path, monkeypatch):
    (tmp_path / "vol").mkdir()
    (tmp_path / "vol" / "a.npy").write_bytes(b"x")
    monkeypatch.setenv("CVR_SHARED_DATA", str(tmp_path))
    assert shared_data_path("vol", "a.npy") == tmp_path / "vol" / "a.npy"
    with pytest.raises(pytest.skip.Exception, match=r"sample file not found: .*b\.npy"):
        shared_data_path("vol", "b.npy")
    monkeypatch.setenv("CVR_SHARED_DATA", str(tmp_path / "absent"))
    with pytest.raises(
        pytest.skip.Exception, match="sample data folder not found.*CVR_SHARED_DATA"
    ):
        shared_data_path("vol")


def test_detached_nrrd_through_a_relative_path(monkeypatch):
    """Regression: a relative header path used to double the folder of the data files."""
    header = shared_data_path("headsq_ct", "quarter.nhdr")
    monkeypatch.chdir(header.parent.parent)
    vol = read(os.path.join("headsq_ct", "quarter.nhdr"))
    assert vol.shape == (93, 64, 64)


# --------------------------------------------------------------------------- hostile headers


def test_npy_unknown_version_and_header_past_end(tmp_path):
    import struct

    p = tmp_path / "v9.npy"
    p.write_bytes(b"\x93NUMPY\x09\x00" + bytes(40))
    with pytest.raises(CvrInputError, match=r"version 9\.0"):
        read(p)
    hdr = b"{'descr': '<i2', 'fortran_order': False, 'shape': (2, 2, 2), }\n"
    p = tmp_path / "v1.npy"
    p.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", 60000) + hdr + bytes(16))
    with pytest.raises(CvrInputError, match="header length 60,000 bytes runs past the end"):
        read(p)
    a = full_range((2, 3, 4), "int16")  # versions 2.0 and 3.0 still read
    for version in ((2, 0), (3, 0)):
        p = tmp_path / f"ok{version[0]}.npy"
        with open(p, "wb") as fh:
            np.lib.format.write_array(fh, a, version=version)
        assert_exact(read(p), a)


def test_nrrd_bad_subdim_tokens_and_spacings(tmp_path, nrrd):
    a = np.zeros((3, 2, 2), np.int16)
    for k in (1, 2, 3):
        a[k - 1].tofile(tmp_path / f"sl.{k}")
    for line, match in (
        ("data file: sl.%d 1 3 1 0", "subdim 0 must be in 1..3"),
        ("data file: LIST x\nsl.1\nsl.2\nsl.3", "subdim 'x' is not one integer"),
        ("data file: LIST 2 7\nsl.1\nsl.2\nsl.3", "subdim '2 7' is not one integer"),
        ("data file: sl.%d 1 4000000000 1", "names 4,000,000,000 data file"),
    ):
        with pytest.raises(CvrInputError, match=match):
            read(_slices_header(tmp_path, a, line))
    p = _slices_header(tmp_path, a, "data file: sl.%d 1 3 1")
    p.write_text(p.read_text().replace("spacings: 1.1 2.2 3.3", "spacings: 1.1 2.2 3.3 4.4"))
    with pytest.raises(CvrInputError, match="'spacings' has 4 value"):
        read(p)


def test_nifti_truncated_data_refused(tmp_path, nib):
    a = full_range((4, 5, 6), "int16")
    for name in ("t.nii", "t.nii.gz"):
        p = tmp_path / name
        nib.save(nib.Nifti1Image(a, np.eye(4)), str(p))
        raw = gzip.decompress(p.read_bytes()) if name.endswith(".gz") else p.read_bytes()
        raw = raw[:-2]  # one voxel short
        p.write_bytes(gzip.compress(raw) if name.endswith(".gz") else raw)
        with pytest.raises(CvrInputError, match="truncated"):
            read(p)


def test_mrc_big_endian_extended_header_checked(tmp_path, mrcfile):
    import struct

    p = tmp_path / "be.mrc"
    with mrcfile.new(str(p), overwrite=True) as m:
        m.set_data(np.zeros((2, 3, 4), np.int16))
    raw = bytearray(p.read_bytes())
    raw[212:214] = b"\x11\x11"  # big-endian stamp: NSYMBT must be read big-endian
    struct.pack_into(">i", raw, 92, 10**9)
    p.write_bytes(bytes(raw))
    with pytest.raises(CvrInputError, match="NSYMBT = 1,000,000,000"):
        read(p)


def test_bigtiff_and_multipage_tiff_chain_walk(tmp_path, tifffile):
    a = full_range((5, 6, 7), "uint16")
    for big in (False, True):
        p = tmp_path / f"m{int(big)}.tif"
        tifffile.imwrite(str(p), a, bigtiff=big, metadata=None)  # one IFD per page
        assert_exact(read(p), a)


def test_bigtiff_circular_ifd_chain_refused(tmp_path, tifffile):
    import struct

    p = tmp_path / "loop.tif"
    tifffile.imwrite(str(p), np.zeros((4, 5), np.uint8), bigtiff=True, metadata=None)
    raw = bytearray(p.read_bytes())
    (first,) = struct.unpack("<Q", raw[8:16])
    (n,) = struct.unpack("<Q", raw[first : first + 8])
    struct.pack_into("<Q", raw, first + 8 + 20 * n, first)  # next IFD = itself
    p.write_bytes(bytes(raw))
    with pytest.raises(CvrInputError, match="loops back"):
        read(p)


@pytest.mark.parametrize("dtype", ["uint8", "<i2", ">i2", "<f4", ">f4", "<f8"])
def test_nrrd_raw_attached_is_memory_mapped(tmp_path, nrrd, monkeypatch, dtype):
    """A raw-encoded attached NRRD at least MAP_MIN_VOXELS large is mapped, not read, like
    .npy and raw files (the encoder then reads it slab by slab): native-endian types the
    float32 path keeps stay mapped, others are converted; the values are the file's."""
    from core import volume

    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 10)
    a = full_range((6, 5, 7), np.dtype(dtype).newbyteorder("=")).astype(dtype)
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), a, {"encoding": "raw", "spacings": [1.0, 2.0, 3.0]}, index_order="C")
    vol = read(p)
    np.testing.assert_array_equal(np.asarray(vol.data, np.float32), a.astype(np.float32))
    native = np.dtype(dtype).isnative or np.dtype(dtype).itemsize == 1
    mapped = native and np.dtype(dtype).newbyteorder("=").name in volume.MAPPED_DTYPES
    assert isinstance(vol.data, np.memmap) == mapped
    assert vol.spacing == (3.0, 2.0, 1.0)
    assert vol.source_dtype == np.dtype(dtype).name


def test_nrrd_mapping_keeps_the_other_encodings_and_checks_the_size(tmp_path, nrrd, monkeypatch):
    """gzip data and small volumes are read as before; a raw file shorter than its header
    says is refused with both sizes."""
    from core import volume

    a = full_range((6, 5, 7), "uint16")
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), a, {"encoding": "raw"}, index_order="C")
    assert not isinstance(read(p).data, np.memmap)  # under MAP_MIN_VOXELS
    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 10)
    g = tmp_path / "g.nrrd"
    nrrd.write(str(g), a, {"encoding": "gzip"}, index_order="C")
    vol = read(g)
    assert not isinstance(vol.data, np.memmap)
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(CvrInputError, match="truncated"):
        read(p)
