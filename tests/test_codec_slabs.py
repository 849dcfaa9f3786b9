"""The encoder in slabs: volumes larger than memory (memory maps), a sampled step search,
and the pieces they rest on (slab windows, joined bit streams, token parts)."""

import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core import codec, volume
from core.codec import bitstream, blocks, encoder, entropy, rle
from core.errors import CvrCancelled, CvrInputError
from core.format import cvrfile
from core.volume import as_volume


def blobs(shape, seed=0):
    rng = np.random.default_rng(seed)
    g = np.meshgrid(*[np.linspace(0, 1, s) for s in shape], indexing="ij")
    c = rng.random((5, 3))
    a = sum(np.exp(-sum((g[k] - c[i, k]) ** 2 for k in range(3)) * 30) for i in range(5))
    a = 200 * a + rng.normal(0, 2, shape)
    a[: shape[0] // 3] = 0  # empty subcubes too
    return a.astype(np.float32)


@pytest.mark.parametrize("shape", [(17, 9, 12), (8, 8, 8), (3, 20, 5)])
@pytest.mark.parametrize("n", [2, 4, 8])
@pytest.mark.parametrize("overlap", [0, 1])
def test_slab_windows_equal_split(shape, n, overlap):
    a = np.random.default_rng(1).normal(size=shape).astype(np.float32)
    whole = blocks.split(a.astype(np.float64) - 0.25, n, overlap)
    grid = blocks.block_grid(shape, n)
    per_row = grid[1] * grid[2]
    for rows in blocks.slab_rows(shape, n, 2 * n * shape[1] * shape[2]) + [(0, grid[0])]:
        win = blocks.slab_windows(a, n, overlap, rows, 0.25)
        m = n + 2 * overlap
        np.testing.assert_array_equal(
            win.reshape(-1, m, m, m), whole[rows[0] * per_row : rows[1] * per_row]
        )


def test_slab_rows_cover_the_grid_in_order():
    rows = blocks.slab_rows((100, 30, 30), 8, 8 * 30 * 30 * 3)
    assert rows[0][0] == 0 and rows[-1][1] == 13
    assert all(a[1] == b[0] for a, b in zip(rows, rows[1:], strict=False))
    assert all(b - a <= 3 for a, b in rows)
    assert blocks.slab_rows((100, 30, 30), 8, 1) == [(i, i + 1) for i in range(13)]
    with pytest.raises(Exception, match="outside the grid"):
        blocks.slab_windows(np.zeros((8, 8, 8), np.float32), 4, 0, (1, 3))


def test_concat_bits_equals_one_pack():
    rng = np.random.default_rng(2)
    parts, vals, widths = [], [], []
    for size in (0, 1, 7, 100, 0, 33):
        w = rng.integers(0, 65, size)
        v = rng.integers(0, 2**63, size, dtype=np.uint64)
        parts.append(bitstream.pack_bits(v, w))
        vals.append(v)
        widths.append(w)
    joined, total = bitstream.concat_bits(parts)
    ref, ref_total = bitstream.pack_bits(np.concatenate(vals), np.concatenate(widths))
    assert total == ref_total
    np.testing.assert_array_equal(joined, ref)


def test_token_parts_equal_encode_rows():
    rng = np.random.default_rng(3)
    rows = rng.integers(-40, 40, (50, 65)) * (rng.random((50, 65)) < 0.2)
    ref = entropy.encode_rows(rows)
    cuts = [0, 1, 1, 17, 49, 50]
    parts = [rle.tokenize_rows(rows[a:b]) for a, b in zip(cuts, cuts[1:], strict=False)]
    got = entropy.encode_token_parts(parts, 65)
    np.testing.assert_array_equal(got.payload, ref.payload)
    np.testing.assert_array_equal(got.bit_lengths, ref.bit_lengths)
    np.testing.assert_array_equal(got.table.lengths, ref.table.lengths)
    empty = entropy.encode_token_parts([], 65)
    assert empty.payload.size == 0 and empty.bit_lengths.size == 0


def _same(a, b):
    assert a.step_base == b.step_base and a.dc_step == b.dc_step
    np.testing.assert_array_equal(a.empty, b.empty)
    np.testing.assert_array_equal(a.encoded.payload, b.encoded.payload)
    np.testing.assert_array_equal(a.encoded.bit_lengths, b.encoded.bit_lengths)


@pytest.mark.parametrize(
    "settings",
    [
        codec.EncodeSettings(block=8),
        codec.EncodeSettings(block=4, overlap=1),
        codec.EncodeSettings(block=4, bits=7),
    ],
)
def test_many_slabs_give_the_same_file(monkeypatch, settings):
    vol = as_volume(blobs((41, 30, 27)))
    one = codec.encode(vol, settings)
    monkeypatch.setattr(encoder, "SLAB_VOXELS", 1)  # one block row per slab
    many = codec.encode(vol, settings)
    _same(one, many)
    if one.stats["psnr_db"] is None:  # exact (constant or lossless)
        assert many.stats["psnr_db"] is None
    else:
        assert many.stats["psnr_db"] == pytest.approx(one.stats["psnr_db"], rel=1e-12)


def test_overlap_counts_diagonal_neighbours():
    """A block is empty only if its whole expanded region is: a corner voxel makes all
    eight blocks around it non-empty with overlap, one without."""
    a = np.zeros((16, 16, 16), np.float32)
    a[8, 8, 8] = 5.0
    a[0, 0, 0] = 1.0  # vmin stays 0
    cv1 = codec.encode(as_volume(a), codec.EncodeSettings(block=8, overlap=1, bits=8))
    cv0 = codec.encode(as_volume(a), codec.EncodeSettings(block=8, bits=8))
    assert int((~cv1.empty).sum()) == 8
    assert int((~cv0.empty).sum()) == 2
    np.testing.assert_allclose(codec.decode(cv1), a, atol=0.05)


@pytest.mark.parametrize("overlap", [0, 1])
def test_sampled_step_search_meets_the_target(monkeypatch, overlap):
    vol = as_volume(blobs((48, 40, 40), seed=4))
    s = codec.EncodeSettings(block=4, overlap=overlap, psnr=42.0)
    whole = codec.encode(vol, s)
    monkeypatch.setattr(encoder, "SEARCH_COEFFICIENTS", 100 * (4 + 2 * overlap) ** 3)
    monkeypatch.setattr(encoder, "SAMPLE_COEFFICIENTS", 40 * (4 + 2 * overlap) ** 3)
    monkeypatch.setattr(encoder, "SLAB_VOXELS", 4 * 40 * 40 * 3)
    sampled = codec.encode(vol, s)
    dec = codec.decode(sampled).astype(np.float64)
    vrange = float(vol.data.max() - vol.data.min())
    p = 10 * np.log10(vrange**2 / np.mean((dec - vol.data) ** 2))
    assert p >= 42.0
    assert sampled.stats["psnr_db"] == pytest.approx(p, abs=1e-6)
    # a 40-subcube sample picks a step within a few codes of the full search, and its
    # Huffman table codes every slab almost as well (real volumes, 512+ sampled subcubes:
    # the same step and 0.1-0.3 % larger payloads)
    assert abs(sampled.step_base - whole.step_base) <= 2
    size = lambda cv: cv.encoded.payload.size  # noqa: E731
    assert 0.9 < size(sampled) / size(whole) < 1.1


@pytest.mark.parametrize("token_bytes", [1 << 28, 1])
def test_sampled_path_tables(monkeypatch, token_bytes):
    """Kept tokens get the optimal table: the same file as the whole-volume search when the
    step agrees; packed with the sample's table, a slightly larger file that decodes the
    same."""
    vol = as_volume(blobs((64, 48, 48), seed=7))
    s = codec.EncodeSettings(block=4, psnr=40.0, transform="dht")
    whole = codec.encode(vol, s)
    monkeypatch.setattr(encoder, "SEARCH_COEFFICIENTS", 100)
    monkeypatch.setattr(encoder, "SAMPLE_COEFFICIENTS", 1500 * 64)
    monkeypatch.setattr(encoder, "TOKEN_BYTES", token_bytes)
    sampled = codec.encode(vol, s)
    assert sampled.step_base == whole.step_base
    if token_bytes > 1:
        _same(sampled, whole)
    else:
        np.testing.assert_array_equal(codec.decode(sampled), codec.decode(whole))
        assert 1.0 < sampled.encoded.payload.size / whole.encoded.payload.size < 1.05


@pytest.mark.parametrize("token_bytes", [1 << 28, 1])
def test_dct_sampled_search_lands_within_a_tenth_of_a_db(monkeypatch, token_bytes):
    """The DCT's step searched on a sample of subcubes (packed with the sample's table or
    not): the measured PSNR of the decoded volume meets the target and lies within 0.1 dB
    of it, and the file is near the whole-volume search's (the MSE is not monotone in the
    step on this synthetic volume, so either search may find the larger step)."""
    vol = as_volume(blobs((64, 48, 48), seed=7))
    s = codec.EncodeSettings(block=4, psnr=40.0)
    whole = codec.encode(vol, s)
    monkeypatch.setattr(encoder, "DCT_SEARCH_COEFFICIENTS", 300 * 64)
    monkeypatch.setattr(encoder, "TOKEN_BYTES", token_bytes)
    sampled = codec.encode(vol, s)
    for cv in (whole, sampled):
        p = codec.psnr(vol.data, codec.decode(cv), float(np.ptp(vol.data)))
        assert 40.0 <= p <= 40.1 and cv.stats["psnr_db"] == pytest.approx(p, abs=1e-3)
    assert 0.8 < sampled.encoded.payload.size / whole.encoded.payload.size < 1.25


def test_sampled_misses_are_recalibrated_and_progress_never_goes_back(monkeypatch):
    """A sample that misjudges the error: the step is searched once more against the
    measured error, the target is met in a few coding passes, progress stays monotone."""
    rng = np.random.default_rng(8)
    a = np.zeros((48, 48, 48), np.float32)
    g = np.indices(a.shape).sum(0).astype(np.float32)
    a[:] = 50 + 20 * np.sin(g / 9)
    a[16:32, 16:32, 16:32] += rng.normal(0, 40, (16, 16, 16))  # one textured subcube
    vol = as_volume(a)
    s = codec.EncodeSettings(block=16, psnr=45.0, transform="dht")
    monkeypatch.setattr(encoder, "SEARCH_COEFFICIENTS", 100)
    monkeypatch.setattr(encoder, "SAMPLE_COEFFICIENTS", 4 * 16**3)
    passes, seen = [], []
    real = encoder._code_slab
    monkeypatch.setattr(encoder, "_code_slab", lambda *a, **k: passes.append(1) or real(*a, **k))
    cv = codec.encode(vol, s, progress=lambda f, m: seen.append(f))
    assert cv.stats["psnr_db"] >= 45.0
    assert len(passes) <= 3 * len(blocks.slab_rows(a.shape, 16, encoder.SLAB_VOXELS))
    assert seen == sorted(seen) and seen[-1] == 1.0


def test_sampled_bits_mode_decodes_the_same(monkeypatch):
    """In bits mode the sample only sets the base code the per-subcube codes are stored
    against: the decoded volume is the same."""
    vol = as_volume(blobs((40, 24, 24), seed=5))
    s = codec.EncodeSettings(block=4, bits=6)
    whole = codec.decode(codec.encode(vol, s))
    monkeypatch.setattr(encoder, "SEARCH_COEFFICIENTS", 10 * 64)
    monkeypatch.setattr(encoder, "SAMPLE_COEFFICIENTS", 10 * 64)
    np.testing.assert_array_equal(codec.decode(codec.encode(vol, s)), whole)


@pytest.mark.parametrize("dtype", ["float32", "uint16", "int8"])
def test_memory_mapped_volume_stays_mapped_and_encodes_the_same(tmp_path, monkeypatch, dtype):
    a = blobs((33, 20, 24), seed=6)
    a = np.clip(a, -100, 120).astype(dtype)
    path = tmp_path / "v.npy"
    np.save(path, a)
    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 1000)
    mapped = as_volume(np.load(path, mmap_mode="r"))
    assert isinstance(mapped.data, np.memmap) and mapped.data.dtype == np.dtype(dtype)
    assert mapped.source_dtype == dtype
    ref = as_volume(a)
    assert not isinstance(ref.data, np.memmap)
    s = codec.EncodeSettings(block=4, psnr=40.0)
    _same(codec.encode(mapped, s), codec.encode(ref, s))


def test_small_or_unsupported_maps_are_read_into_float32(tmp_path):
    path = tmp_path / "v.npy"
    np.save(path, np.ones((4, 5, 6), np.uint16))
    v = as_volume(np.load(path, mmap_mode="r"))  # under MAP_MIN_VOXELS
    assert v.data.dtype == np.float32 and not isinstance(v.data, np.memmap)
    with pytest.raises(CvrInputError, match="must be float32"):
        volume.Volume(np.ones((2, 2, 2), np.uint16))


def test_mapped_nan_is_rejected_with_its_count(tmp_path, monkeypatch):
    a = np.ones((10, 10, 10), np.float32)
    a[3, 4, 5] = np.nan
    a[9, 9, 9] = np.inf
    path = tmp_path / "v.npy"
    np.save(path, a)
    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 10)
    monkeypatch.setattr(volume, "_CHECK_VOXELS", 150)  # several check slabs
    with pytest.raises(CvrInputError, match="2 NaN/Inf"):
        as_volume(np.load(path, mmap_mode="r"))


def _encode_peak(tmp_path, depth):
    shape = (depth, 64, 64)
    g = np.indices(shape, dtype=np.float32)
    a = (100 + 80 * np.sin(g[0] / 5) * np.cos(g[1] / 7) + g[2]).astype(np.uint8)
    path = tmp_path / f"big{depth}.npy"
    np.save(path, a)
    del g, a
    vol = as_volume(np.load(path, mmap_mode="r"))
    assert isinstance(vol.data, np.memmap)
    tracemalloc.start()
    try:
        # one slab in flight (each further thread holds one more slab's working set)
        cv = codec.encode(vol, codec.EncodeSettings(block=8, psnr=40.0), threads=1)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert cv.stats["psnr_db"] >= 40.0
    return peak


def test_encoding_a_mapped_volume_stays_in_bounded_memory(tmp_path, monkeypatch):
    """With the slab and sample sizes fixed, the encoder's traced peak does not grow with
    the volume (the whole-volume encoder held float64 copies of it and of every spectrum:
    over 12 bytes per voxel)."""
    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 1000)
    monkeypatch.setattr(encoder, "SLAB_VOXELS", 8 * 64 * 64)
    monkeypatch.setattr(encoder, "SEARCH_COEFFICIENTS", 64 * 512)
    monkeypatch.setattr(encoder, "SAMPLE_COEFFICIENTS", 64 * 512)
    monkeypatch.setattr(encoder, "DCT_SEARCH_COEFFICIENTS", 64 * 512)
    monkeypatch.setattr(blocks, "BATCH_VOXELS", 64 * 512)
    monkeypatch.setattr(encoder, "TOKEN_BYTES", 1)  # pack every slab at once (sample's table)
    small, large = _encode_peak(tmp_path, 64), _encode_peak(tmp_path, 512)
    assert large < 1.3 * small, f"peak {small / 1e6:.2f} MB -> {large / 1e6:.2f} MB"
    assert large < 2 * 512 * 64 * 64  # under half a byte per voxel of the large volume


def test_raw_files_are_mapped(tmp_path, monkeypatch):
    from core.io import formats as io_formats

    a = np.arange(6 * 7 * 8, dtype=np.uint16).reshape(6, 7, 8)
    path = tmp_path / "v.raw"
    a.tofile(path)
    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 10)
    v = io_formats.read(path, raw_shape=(6, 7, 8), raw_dtype="uint16")
    assert isinstance(v.data, np.memmap)
    np.testing.assert_array_equal(v.data, a)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    shape=st.tuples(*[st.integers(1, 21)] * 3),
    n=st.sampled_from([2, 3, 4, 8]),
    overlap=st.sampled_from([0, 1]),
    bits=st.one_of(st.none(), st.integers(2, 10)),
    seed=st.integers(0, 2**16),
    offset=st.sampled_from([0.0, -7.5, 1e4]),
)
def test_property_slabs_never_change_the_file(monkeypatch, shape, n, overlap, bits, seed, offset):
    """Any slab size codes exactly the same file (payload, steps, empty flags, PSNR)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(0, 30, shape) * (rng.random(shape) < 0.6) + offset
    vol = as_volume(a.astype(np.float32))
    s = codec.EncodeSettings(block=n, overlap=overlap, bits=bits, psnr=None if bits else 40.0)
    one = codec.encode(vol, s)
    monkeypatch.setattr(encoder, "SLAB_VOXELS", 1)
    many = codec.encode(vol, s)
    monkeypatch.undo()
    _same(one, many)
    # (the squared errors are summed slab by slab: the last digit may differ)
    if one.stats["psnr_db"] is None:  # exact (constant or lossless)
        assert many.stats["psnr_db"] is None
    else:
        assert many.stats["psnr_db"] == pytest.approx(one.stats["psnr_db"], rel=1e-12)
    assert many.stats["max_abs_error"] == one.stats["max_abs_error"]


def test_constant_and_cancelled_mapped_volumes(tmp_path, monkeypatch):
    monkeypatch.setattr(volume, "MAP_MIN_VOXELS", 10)
    monkeypatch.setattr(encoder, "SLAB_VOXELS", 1)
    path = tmp_path / "c.npy"
    np.save(path, np.full((9, 10, 11), 7, np.uint8))
    cv = codec.encode(as_volume(np.load(path, mmap_mode="r")), codec.EncodeSettings(block=4))
    assert cv.empty.all() and cv.value_min == 7.0
    np.testing.assert_array_equal(codec.decode(cv), np.full((9, 10, 11), 7, np.float32))
    np.save(path, blobs((24, 10, 11)))
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3  # mid-way through the slabs

    with pytest.raises(CvrCancelled):
        codec.encode(as_volume(np.load(path, mmap_mode="r")), codec.EncodeSettings(block=4),
                     cancel=cancel)  # fmt: skip


@pytest.mark.parametrize("transform", ["dct", "dht"])
def test_the_file_and_the_decoded_volume_do_not_depend_on_the_thread_count(
    monkeypatch, transform
):
    # Small slabs and batches, so that 3 threads each get several pieces of a 29x21x35 volume
    # (whose edge subcubes are cropped: the scatter path of blocks.assemble).
    monkeypatch.setattr(blocks, "BATCH_VOXELS", 4 * 4**3)
    rng = np.random.default_rng(7)
    z, y, x = np.mgrid[0:29, 0:21, 0:35].astype(np.float32)
    arr = np.sin(z / 5) * np.cos(x / 7) + 0.3 * np.sin(y / 3) + 0.05 * rng.random(z.shape)
    vol = as_volume(arr.astype(np.float32))
    s = codec.EncodeSettings(block=4, psnr=38.0, transform=transform)
    files = [codec.encode(vol, s, threads=t) for t in (1, 3)]
    files[1].stats["encode_seconds"] = files[0].stats["encode_seconds"]  # the one clock
    assert cvrfile.to_bytes(files[0]) == cvrfile.to_bytes(files[1])  # integer codes
    one, three = (codec.decode(files[0], threads=t) for t in (1, 3))
    np.testing.assert_allclose(one, three, rtol=0, atol=1e-6)
    assert codec.psnr(arr, one) >= 38.0
