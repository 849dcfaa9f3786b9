"""Chunked stores: Zarr (v2, v3, OME-Zarr) and HDF5, written by zarr and h5py themselves.

Each test skips when its package is not installed; the core must import and read
other formats without either of them.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from bounded_run import ROOT, run_cli

from core import volume as volume_mod
from core.errors import CvrDependencyError, CvrInputError
from core.io.formats import read

RNG = np.random.default_rng(20240918)


@pytest.fixture(scope="module")
def zarr():
    return pytest.importorskip(
        "zarr", reason="the 'zarr' package is not installed (pip install zarr)"
    )


@pytest.fixture(scope="module")
def h5py():
    return pytest.importorskip(
        "h5py", reason="the 'h5py' package is not installed (pip install h5py)"
    )


def values(shape, dtype) -> np.ndarray:
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return (RNG.integers(-1000, 1000, size=shape) * 0.5).astype(dt)
    info = np.iinfo(dt)
    return RNG.integers(max(info.min, -(2**20)), min(info.max, 2**20), size=shape).astype(dt)


# --------------------------------------------------------------------------- Zarr


def compressors(zarr, fmt: int):
    import numcodecs

    if fmt == 3:
        c = zarr.codecs
        return {"none": None, "gzip": c.GzipCodec(), "blosc": c.BloscCodec(), "zstd": c.ZstdCodec()}
    return {
        "none": None,
        "zlib": numcodecs.Zlib(),
        "gzip": numcodecs.GZip(),
        "bz2": numcodecs.BZ2(),
        "lzma": numcodecs.LZMA(),
        "blosc": numcodecs.Blosc(),
        "lz4": numcodecs.LZ4(),
        "zstd": numcodecs.Zstd(),
    }


@pytest.mark.parametrize("fmt", [2, 3])
def test_zarr_round_trip_every_codec(zarr, tmp_path, fmt):
    for name, comp in compressors(zarr, fmt).items():
        for dtype in ("uint8", "int16", "float32", ">u2"):
            if fmt == 3 and dtype.startswith(">"):
                continue
            a = values((7, 6, 5), dtype)
            path = tmp_path / f"{name}_{dtype.strip('>')}.zarr"
            z = zarr.create_array(
                store=str(path), shape=a.shape, chunks=(3, 4, 2), dtype=dtype,
                zarr_format=fmt, compressors=comp,
            )  # fmt: skip
            z[:] = a
            vol = read(path)
            np.testing.assert_array_equal(vol.data, a.astype(np.float32))
            assert vol.source_dtype == np.dtype(dtype).newbyteorder("=").name
            assert vol.meta["format"] == "Zarr" and vol.meta["zarr_format"] == fmt
            assert vol.spacing == (1.0, 1.0, 1.0) and vol.meta["spacing_source"] == "default"


def test_zarr_missing_chunks_are_fill_value(zarr, tmp_path):
    path = tmp_path / "sparse.zarr"
    z = zarr.create_array(store=str(path), shape=(4, 4, 4), chunks=(2, 2, 2), dtype="u2",
                          fill_value=7)  # fmt: skip
    z[:2, :2, :2] = 1
    vol = read(path)
    expected = np.full((4, 4, 4), 7, np.float32)
    expected[:2, :2, :2] = 1
    np.testing.assert_array_equal(vol.data, expected)


def test_zarr_group_one_array_inner_path_and_ambiguity(zarr, tmp_path):
    a = values((3, 4, 5), "int16")
    path = tmp_path / "g.zarr"
    g = zarr.open_group(str(path), mode="w")
    g.create_array("vol", shape=a.shape, dtype=a.dtype)[:] = a
    g.create_array("flat", shape=(4, 5), dtype="u1")
    np.testing.assert_array_equal(read(path).data, a.astype(np.float32))
    g.create_array("other", shape=(2, 2, 2), dtype="u1")
    with pytest.raises(CvrInputError, match="holds 2 3-D arrays.*other.*vol"):
        read(path)
    vol = read(f"{path}:/vol")
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    assert vol.meta["inner_path"] == "/vol"
    with pytest.raises(CvrInputError, match="no array or group '/nothere' in the store"):
        read(f"{path}:/nothere")
    with pytest.raises(CvrInputError, match="not a store path"):
        read(f"{path}:/../g.zarr")


def ome_attrs(version: str, scale0, shift0, axes=None, extra=None) -> dict:
    axes = axes or [
        {"name": "t", "type": "time"},
        {"name": "c", "type": "channel"},
        {"name": "z", "type": "space", "unit": "micrometer"},
        {"name": "y", "type": "space", "unit": "micrometer"},
        {"name": "x", "type": "space", "unit": "micrometer"},
    ]
    ms = {
        "version": version,
        "axes": axes,
        "datasets": [
            {
                "path": "0",
                "coordinateTransformations": [
                    {"type": "scale", "scale": scale0},
                    {"type": "translation", "translation": shift0},
                ],
            },
            {
                "path": "1",
                "coordinateTransformations": [{"type": "scale", "scale": [1] * len(axes)}],
            },
        ],
        **(extra or {}),
    }
    return (
        {"ome": {"version": version, "multiscales": [ms]}}
        if version == "0.5"
        else {"multiscales": [ms]}
    )


def ome_store(zarr, path, img, attrs, fmt=2):
    g = zarr.open_group(str(path), mode="w", zarr_format=fmt)
    g.create_array("0", shape=img.shape, chunks=(1, 1, 2, 3, 4)[-img.ndim :], dtype=img.dtype)[
        :
    ] = img
    half = tuple(max(1, s // 2) for s in img.shape)
    g.create_array("1", shape=half, dtype=img.dtype)
    g.attrs.update(attrs)
    return path


@pytest.mark.parametrize("version,fmt", [("0.4", 2), ("0.5", 3)])
def test_ome_zarr_scale_translation(zarr, tmp_path, version, fmt):
    img = values((1, 1, 5, 6, 7), "uint16")
    attrs = ome_attrs(version, [1, 1, 2.0, 0.5, 0.25], [0, 0, 10.0, -20.0, 30.5])
    path = ome_store(zarr, tmp_path / "img.ome.zarr", img, attrs, fmt)
    vol = read(path)
    np.testing.assert_array_equal(vol.data, img[0, 0].astype(np.float32))
    assert vol.spacing == (2.0, 0.5, 0.25)
    assert vol.origin == (10.0, -20.0, 30.5)
    assert vol.meta["units"] == ("micrometer",) * 3
    assert vol.meta["ome_axes"] == "zyx"


def test_ome_zarr_multiscale_transformation_composes(zarr, tmp_path):
    img = values((4, 5, 6), "float32")
    axes = [{"name": n, "type": "space"} for n in "zyx"]
    moves = [{"type": "scale", "scale": [2, 2, 2]}, {"type": "translation", "translation": [1] * 3}]
    extra = {"coordinateTransformations": moves}
    attrs = ome_attrs("0.4", [1.0, 0.5, 0.25], [4.0, 2.0, 1.0], axes=axes, extra=extra)
    vol = read(ome_store(zarr, tmp_path / "c.zarr", img, attrs))
    assert vol.spacing == (2.0, 1.0, 0.5)
    assert vol.origin == (9.0, 5.0, 3.0)  # (t0 * s1 + t1)


def test_ome_zarr_refusals(zarr, tmp_path):
    scale, shift = [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]
    two_c = ome_store(zarr, tmp_path / "c2.zarr", values((1, 2, 3, 4, 5), "u1"),
                      ome_attrs("0.4", scale, shift))  # fmt: skip
    with pytest.raises(CvrInputError, match="axis 'c' \\(channel\\) has 2 entries"):
        read(two_c)
    two_t = ome_store(zarr, tmp_path / "t2.zarr", values((3, 1, 3, 4, 5), "u1"),
                      ome_attrs("0.4", scale, shift))  # fmt: skip
    with pytest.raises(CvrInputError, match="axis 't' \\(time\\) has 3 entries"):
        read(two_t)
    axes = [{"name": "c", "type": "channel"}, {"name": "y", "type": "space"},
            {"name": "x", "type": "space"}]  # fmt: skip
    flat = ome_store(zarr, tmp_path / "yx.zarr", values((1, 4, 5), "u1"),
                     ome_attrs("0.4", [1, 1, 1], [0, 0, 0], axes=axes))  # fmt: skip
    with pytest.raises(CvrInputError, match="2 space axes"):
        read(flat)
    bad = ome_store(zarr, tmp_path / "bad.zarr", values((1, 1, 3, 4, 5), "u1"),
                    ome_attrs("0.4", [1, 1, 1], shift))  # fmt: skip
    with pytest.raises(CvrInputError, match="scale must be 5 finite numbers"):
        read(bad)


def test_zarr_refused_codecs_and_sharding(zarr, tmp_path):
    import numcodecs

    p = tmp_path / "delta.zarr"
    zarr.create_array(store=str(p), shape=(4, 4, 4), dtype="i2", zarr_format=2,
                      filters=[numcodecs.Delta(dtype="i2")])[:] = 1  # fmt: skip
    with pytest.raises(CvrInputError, match="filter Delta is not supported"):
        read(p)
    p = tmp_path / "shard.zarr"
    zarr.create_array(store=str(p), shape=(4, 4, 4), chunks=(2, 2, 2), shards=(4, 4, 4),
                      dtype="u1")[:] = 1  # fmt: skip
    with pytest.raises(CvrInputError, match="sharded Zarr arrays are not supported"):
        read(p)


def test_zarr_2d_array_refused(zarr, tmp_path):
    p = tmp_path / "flat.zarr"
    zarr.create_array(store=str(p), shape=(4, 5), dtype="u1")[:] = 1
    with pytest.raises(CvrInputError, match="3 axes longer than 1"):
        read(p)


# --------------------------------------------------------------------------- HDF5


def test_hdf5_named_and_only_dataset(h5py, tmp_path):
    a = values((6, 5, 4), "int16")
    path = tmp_path / "v.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("grp/vol", data=a, chunks=(2, 5, 4), compression="gzip", shuffle=True,
                         fletcher32=True)  # fmt: skip
        f["grp/vol"].attrs["element_size_um"] = [2.0, 1.0, 0.5]
        f.create_dataset("label", data=np.zeros((3, 4)))
    vol = read(path)
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    assert vol.spacing == (2.0, 1.0, 0.5)
    assert vol.meta["dataset"] == "/grp/vol" and vol.meta["format"] == "HDF5"
    vol = read(f"{path}:/grp/vol")
    np.testing.assert_array_equal(vol.data, a.astype(np.float32))
    with pytest.raises(CvrInputError, match="2-D"):
        read(f"{path}:/label")
    with pytest.raises(CvrInputError, match="no object '/nothere'"):
        read(f"{path}:/nothere")


@pytest.mark.parametrize("dtype", ["uint8", ">i2", "<u2", "float32", ">f8", "int32"])
def test_hdf5_dtypes_contiguous_and_4d(h5py, tmp_path, dtype):
    a = values((1, 5, 4, 3), dtype)
    path = tmp_path / "v.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("v", data=a)
    vol = read(path)
    assert vol.shape == (5, 4, 3)
    np.testing.assert_array_equal(vol.data, a[0].astype(np.float32))
    assert vol.meta["spacing_source"] == "default"


def test_hdf5_ambiguous_and_refused(h5py, tmp_path):
    path = tmp_path / "two.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("a", data=np.zeros((2, 3, 4)))
        f.create_dataset("b", data=np.zeros((2, 3, 4)))
        f.create_dataset("lzf", data=np.zeros((2, 3, 4)), compression="lzf")
        f.create_dataset("rec", data=np.zeros((2, 3, 4), dtype=[("x", "f4"), ("y", "f4")]))
        f["ext"] = h5py.ExternalLink("other.h5", "/data")
    with pytest.raises(CvrInputError, match="holds 4 3-D datasets"):
        read(path)
    with pytest.raises(CvrInputError, match="filter 32000"):
        read(f"{path}:/lzf")
    with pytest.raises(CvrInputError, match="structured"):
        read(f"{path}:/rec")
    with pytest.raises(CvrInputError, match="external link"):
        read(f"{path}:/ext")
    notes = tmp_path / "notes.h5"
    notes.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(CvrInputError, match="cannot read notes.h5 as HDF5"):
        read(notes)


def test_hdf5_large_contiguous_is_memory_mapped(h5py, tmp_path, monkeypatch):
    monkeypatch.setattr(volume_mod, "MAP_MIN_VOXELS", 64)
    a = values((4, 5, 6), "uint16")
    path = tmp_path / "big.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("v", data=a)
    vol = read(path)
    assert isinstance(vol.data, np.memmap)
    np.testing.assert_array_equal(np.asarray(vol.data), a)


# --------------------------------------------------------------------------- no packages


def test_missing_packages_give_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)
    monkeypatch.setitem(sys.modules, "zarr", None)
    h5 = tmp_path / "v.h5"
    h5.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(64))
    with pytest.raises(
        CvrDependencyError, match="needs the Python package 'h5py'.*pip install h5py"
    ):
        read(h5)
    store = tmp_path / "v.zarr"
    store.mkdir()
    with pytest.raises(CvrDependencyError, match="pip install zarr"):
        read(store)


def test_core_imports_and_reads_without_optional_packages(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((2, 3, 4), np.uint8))
    code = (
        "import sys\n"
        "for m in ('zarr', 'h5py', 'vtk', 'numcodecs'): sys.modules[m] = None\n"
        "from core.io import read\n"
        f"v = read({str(tmp_path / 'v.npy')!r})\n"
        "assert v.shape == (2, 3, 4)\n"
        "assert not any(m in sys.modules and sys.modules[m] for m in ('zarr', 'h5py', 'vtk'))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_cli_encodes_zarr_hdf5_and_vti(zarr, h5py, tmp_path):
    a = values((8, 8, 8), "uint8")
    zarr.create_array(store=str(tmp_path / "v.zarr"), shape=a.shape, dtype="u1")[:] = a
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f.create_dataset("inner/v", data=a, compression="gzip")
    for name in ("v.zarr", "v.h5:/inner/v"):
        res = run_cli(["encode", str(tmp_path / name), "-o", str(tmp_path / "out.cvr")],
                      cwd=tmp_path)  # fmt: skip
        assert res.returncode == 0, res.stderr
        assert (tmp_path / "out.cvr").stat().st_size > 0
