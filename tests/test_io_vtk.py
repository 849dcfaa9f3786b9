"""VTK readers (legacy ``.vtk``, XML ``.vti``) against files written and read by VTK itself.

Each volume is written with VTK's own writers in every data mode, then read by the
core and by VTK's readers; the stored values must agree exactly (the same raw values
read two ways) and spacing / origin as array-order reversals of VTK's.  Tests that
need the ``vtk`` package skip when it is not installed.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_data_path

from core.errors import CvrInputError
from core.io.formats import read

RNG = np.random.default_rng(20240917)

DTYPES = ("uint8", "int8", "int16", "uint16", "int32", "uint32", "float32", "float64")
SPACING_F = (0.5, 1.25, 2.0)  # x, y, z: exactly representable
ORIGIN_F = (-3.0, 0.75, 12.5)


@pytest.fixture(scope="module")
def vtk():
    return pytest.importorskip("vtk", reason="the 'vtk' package is not installed (pip install vtk)")


def sample(shape, dtype) -> np.ndarray:
    """Values of ``dtype`` spanning a range float32 and decimal text hold exactly."""
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return (RNG.integers(-4000, 4000, size=shape) * 0.25).astype(dt)
    info = np.iinfo(dt)
    lo, hi = max(info.min, -(2**24)), min(info.max, 2**24)
    a = RNG.integers(lo, hi, size=shape, endpoint=True).astype(dt)
    a.flat[0], a.flat[-1] = lo, hi
    return a


def image(vtk, a: np.ndarray, spacing=SPACING_F, origin=ORIGIN_F, comps: int = 1):
    """vtkImageData of the (z, y, x) array ``a`` (x fastest), as VTK lays it out."""
    from vtk.util import numpy_support

    img = vtk.vtkImageData()
    img.SetDimensions(a.shape[2], a.shape[1], a.shape[0])
    img.SetSpacing(*spacing)
    img.SetOrigin(*origin)
    flat = a.reshape(-1, comps) if comps > 1 else a.reshape(-1)
    arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(flat), deep=1)
    arr.SetName("density")
    img.GetPointData().SetScalars(arr)
    return img


def vtk_read(vtk, path):
    """(values as (z, y, x), spacing, origin, first point) as VTK's own reader returns them."""
    from vtk.util import numpy_support

    legacy = path.suffix == ".vtk"
    reader = vtk.vtkStructuredPointsReader() if legacy else vtk.vtkXMLImageDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    out = reader.GetOutput()
    nx, ny, nz = out.GetDimensions()
    values = numpy_support.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(nz, ny, nx)
    return values, out.GetSpacing(), out.GetOrigin(), out.GetPoint(0)


def assert_matches_vtk(vtk, path, expected: np.ndarray) -> None:
    vol = read(path)
    values, spacing, _origin, first = vtk_read(vtk, path)
    np.testing.assert_array_equal(values, expected)
    assert vol.data.shape == values.shape
    np.testing.assert_array_equal(vol.data, values.astype(np.float32))
    assert vol.source_dtype == np.dtype(expected.dtype).name
    assert vol.spacing == pytest.approx(spacing[::-1], rel=1e-12)
    assert vol.origin == pytest.approx(first[::-1], rel=1e-12, abs=1e-12)


# --------------------------------------------------------------------------- legacy


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("binary", [True, False], ids=["binary", "ascii"])
def test_legacy_structured_points_match_vtk(vtk, tmp_path, dtype, binary):
    a = sample((5, 4, 3), dtype)
    path = tmp_path / "v.vtk"
    w = vtk.vtkStructuredPointsWriter()
    w.SetInputData(image(vtk, a))
    w.SetFileName(str(path))
    w.SetFileTypeToBinary() if binary else w.SetFileTypeToASCII()
    assert w.Write() == 1
    assert_matches_vtk(vtk, path, a)
    assert read(path).meta["vtk_encoding"] == ("binary" if binary else "ascii")


def test_legacy_aspect_ratio_and_blank_lines(tmp_path):
    """The older header: blank lines between the first ones and ASPECT_RATIO for SPACING."""
    a = np.arange(24, dtype=">i2").reshape(2, 3, 4)
    head = (
        "# vtk DataFile Version 1.0\nold\n\nBINARY\n\nDATASET STRUCTURED_POINTS\n"
        "DIMENSIONS 4 3 2\nASPECT_RATIO 1.5 2 4\nORIGIN 1 2 3\n\nPOINT_DATA 24\n"
        "SCALARS s short\nLOOKUP_TABLE default\n"
    )
    path = tmp_path / "old.vtk"
    path.write_bytes(head.encode() + a.tobytes())
    vol = read(path)
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    assert vol.spacing == (4.0, 2.0, 1.5)
    assert vol.origin == (3.0, 2.0, 1.0)


def test_ironprot_sample_reads():
    path = shared_data_path("ironprot", "ironProt.vtk")
    vol = read(path)
    assert vol.shape == (68, 68, 68)
    assert vol.source_dtype == "uint8"
    assert vol.spacing == (1.0, 1.0, 1.0)
    npy = shared_data_path("ironprot", "ironprot.npy")
    np.testing.assert_array_equal(vol.data, np.load(npy).astype(np.float32))


# --------------------------------------------------------------------------- XML


XML_MODES = [
    ("Ascii", "None", False, 32),
    ("Binary", "None", False, 32),
    ("Binary", "None", False, 64),
    ("Binary", "ZLib", False, 32),
    ("Binary", "ZLib", False, 64),
    ("Appended", "None", False, 32),
    ("Appended", "None", True, 32),
    ("Appended", "None", False, 64),
    ("Appended", "ZLib", False, 32),
    ("Appended", "ZLib", True, 32),
    ("Appended", "ZLib", True, 64),
]


def write_vti(vtk, path, img, mode, compressor, encode, header, big=False, block=None):
    w = vtk.vtkXMLImageDataWriter()
    w.SetInputData(img)
    w.SetFileName(str(path))
    getattr(w, f"SetDataModeTo{mode}")()
    getattr(w, f"SetCompressorTypeTo{compressor}")()
    w.SetEncodeAppendedData(encode)
    w.SetHeaderTypeToUInt64() if header == 64 else w.SetHeaderTypeToUInt32()
    if big:
        w.SetByteOrderToBigEndian()
    if block:
        w.SetBlockSize(block)
    assert w.Write() == 1


@pytest.mark.parametrize("mode,compressor,encode,header", XML_MODES)
@pytest.mark.parametrize("dtype", ["uint8", "int16", "float32", "float64", "uint32"])
def test_vti_modes_match_vtk(vtk, tmp_path, mode, compressor, encode, header, dtype):
    a = sample((6, 5, 4), dtype)
    path = tmp_path / "v.vti"
    write_vti(vtk, path, image(vtk, a), mode, compressor, encode, header)
    assert_matches_vtk(vtk, path, a)


@pytest.mark.parametrize("mode,compressor,encode", [
    ("Binary", "ZLib", False), ("Appended", "None", False), ("Appended", "ZLib", True),
])  # fmt: skip
def test_vti_big_endian_and_many_blocks(vtk, tmp_path, mode, compressor, encode):
    a = sample((9, 7, 5), "int16")
    path = tmp_path / "big.vti"
    write_vti(vtk, path, image(vtk, a), mode, compressor, encode, 32, big=True, block=64)
    assert b'byte_order="BigEndian"' in path.read_bytes()[:400]
    assert_matches_vtk(vtk, path, a)


def test_vti_extent_and_direction_place_voxels_like_vtk(vtk, tmp_path):
    """A WholeExtent starting away from 0 and a Direction matrix: every voxel lands at
    the world point VTK computes for it."""
    a = sample((3, 4, 5), "uint8")
    img = image(vtk, a)
    img.SetExtent(2, 6, -1, 2, 4, 6)
    img.SetDirectionMatrix(0, -1, 0, 1, 0, 0, 0, 0, 1)  # x -> +y, y -> -x
    path = tmp_path / "placed.vti"
    write_vti(vtk, path, img, "Appended", "None", False, 32)
    vol = read(path)
    reader = vtk.vtkXMLImageDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    back = reader.GetOutput()
    m = np.asarray(vol.meta["index_to_world"])
    for i0, i1, i2 in [(0, 0, 0), (2, 3, 4), (1, 0, 3)]:
        world = m @ np.array([i0, i1, i2, 1.0])
        expected = [0.0, 0.0, 0.0]
        back.TransformIndexToPhysicalPoint(i2 + 2, i1 - 1, i0 + 4, expected)
        assert world[:3] == pytest.approx(expected, abs=1e-12)
    assert vol.spacing == pytest.approx(SPACING_F[::-1])


def test_same_volume_from_nrrd_and_vtk(vtk, tmp_path):
    nrrd = pytest.importorskip("nrrd", reason="pynrrd is not installed")
    a = sample((4, 5, 6), "int16")
    nrrd.write(
        str(tmp_path / "v.nrrd"),
        a,
        {
            "space": "left-posterior-superior",
            "space directions": np.diag(SPACING_F),
            "space origin": np.array(ORIGIN_F),
        },
        index_order="C",
    )
    w = vtk.vtkStructuredPointsWriter()
    w.SetInputData(image(vtk, a))
    w.SetFileName(str(tmp_path / "v.vtk"))
    w.SetFileTypeToBinary()
    w.Write()
    write_vti(vtk, tmp_path / "v.vti", image(vtk, a), "Appended", "ZLib", False, 64)
    ref = read(tmp_path / "v.nrrd")
    for name in ("v.vtk", "v.vti"):
        vol = read(tmp_path / name)
        np.testing.assert_array_equal(vol.data, ref.data)
        assert vol.spacing == ref.spacing
        assert vol.origin == ref.origin
        assert vol.meta["index_to_world"] == ref.meta["index_to_world"]


# --------------------------------------------------------------------------- refusals


def test_vectors_and_multicomponent_refused(vtk, tmp_path):
    from vtk.util import numpy_support

    a = sample((2, 3, 4), "float32")
    img = image(vtk, np.stack([a, a, a], axis=-1), comps=3)
    w = vtk.vtkStructuredPointsWriter()
    w.SetInputData(img)
    w.SetFileName(str(tmp_path / "m.vtk"))
    w.Write()
    with pytest.raises(CvrInputError, match="3 components; only one-component"):
        read(tmp_path / "m.vtk")
    write_vti(vtk, tmp_path / "m.vti", img, "Appended", "None", False, 32)
    with pytest.raises(CvrInputError, match="3 components; only one-component"):
        read(tmp_path / "m.vti")
    img2 = vtk.vtkImageData()
    img2.SetDimensions(4, 3, 2)
    vec = numpy_support.numpy_to_vtk(np.zeros((24, 3), np.float32), deep=1)
    vec.SetName("v")
    img2.GetPointData().SetVectors(vec)
    w.SetInputData(img2)
    w.SetFileName(str(tmp_path / "vec.vtk"))
    w.Write()
    with pytest.raises(CvrInputError, match="VECTORS"):
        read(tmp_path / "vec.vtk")


def test_legacy_refusals(tmp_path):
    base = "# vtk DataFile Version 3.0\nt\nASCII\n"
    cases = {
        "DATASET POLYDATA\nPOINTS 1 float\n0 0 0\n": "not image data",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nPOINT_DATA 9\nSCALARS s float\n"
        "LOOKUP_TABLE default\n1 2 3 4 5 6 7 8 9\n": "does not match DIMENSIONS",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nPOINT_DATA 8\nSCALARS s bit\n"
        "LOOKUP_TABLE default\n0 1 0 1 0 1 0 1\n": "type 'bit' is not supported",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nCELL_DATA 1\nSCALARS s float\n"
        "LOOKUP_TABLE default\n1\n": "CELL_DATA",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nPOINT_DATA 8\nSCALARS s float\n"
        "LOOKUP_TABLE default\n1 2 3\n": "cannot fit",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nPOINT_DATA 8\nSCALARS s float\n"
        "LOOKUP_TABLE default\n1 2 3" + " " * 40: "only 3 of the 8",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nPOINT_DATA 8\nSCALARS s uchar\n"
        "LOOKUP_TABLE default\n1 2 3 4 5 6 7 300\n": "not supported",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nPOINT_DATA 8\nSCALARS s unsigned_char\n"
        "LOOKUP_TABLE default\n1 2 3 4 5 6 7 300\n": "outside uint8",
        "DATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 0\nPOINT_DATA 0\n": "empty axis",
    }
    for k, (body, fragment) in enumerate(cases.items()):
        p = tmp_path / f"bad{k}.vtk"
        p.write_text(base + body)
        with pytest.raises(CvrInputError, match=fragment):
            read(p)
    p = tmp_path / "notvtk.vtk"
    p.write_text("hello\n")
    with pytest.raises(CvrInputError, match="not a legacy VTK file"):
        read(p)


def test_vti_refusals(tmp_path):
    def vti(body: str, top: str = 'type="ImageData"') -> str:
        return f'<?xml version="1.0"?>\n<VTKFile {top} version="1.0">{body}</VTKFile>\n'

    image_open = '<ImageData WholeExtent="0 1 0 1 0 1" Origin="0 0 0" Spacing="1 1 1">'
    arr = '<DataArray type="Float32" Name="a" format="ascii">{}</DataArray>'
    piece = '<Piece Extent="0 1 0 1 0 1"><PointData>{}</PointData></Piece>'
    one = image_open + piece.format(arr.format("1 2 3 4 5 6 7 8")) + "</ImageData>"
    cases = {
        vti(one, 'type="PolyData"'): "not ImageData",
        vti(one.replace('"0 1 0 1 0 1" Origin', '"0 1 0 1" Origin')): "WholeExtent must be 6",
        vti(image_open + piece.format(arr.format("1 2 3")) + "</ImageData>"): "only 3 of the 8",
        vti(image_open + piece.format(arr.format("1 " * 9)) + "</ImageData>"): "more than",
        vti(image_open + piece.format(arr.format("1 2 3 4 5 6 7 8")) * 2 + "</ImageData>").replace(
            "</ImageData>", "", 0
        ): "2 pieces",
        vti(image_open + piece.format("") + "</ImageData>"): "no point-data array",
        vti(one.replace("Float32", "String")): "type 'String' is not supported",
        vti(one, 'type="ImageData" compressor="vtkLZ4DataCompressor"'): "vtkLZ4DataCompressor",
        vti(one.replace('format="ascii"', 'format="ascii" NumberOfComponents="2"')): "2 components",
        '<?xml version="1.0"?>\n<!DOCTYPE x [<!ENTITY a "aaaa">]>\n' + vti(one): "document type",
        vti(one)[:-20]: "not well-formed",
    }
    for k, (text, fragment) in enumerate(cases.items()):
        p = tmp_path / f"bad{k}.vti"
        p.write_text(text)
        with pytest.raises(CvrInputError, match=fragment):
            read(p)
    good = tmp_path / "good.vti"
    good.write_text(vti(one))
    vol = read(good)
    np.testing.assert_array_equal(vol.data.ravel(), np.arange(1, 9, dtype=np.float32))
