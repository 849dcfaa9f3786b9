"""Encode and render on a real Dask cluster (core.distributed): a scheduler and two
single-threaded worker processes on 127.0.0.1, started once for the module.

The distributed ``.cvr`` must be byte for byte the one-process file: every section (table,
index, payload) is compared as bytes, and the header as JSON with the ``encode_seconds``
stat (the run's own wall time) left out.  Renders must equal the one-process render with
``early_termination=False`` within 1e-5.  A worker that dies mid-encode is retried once
(the scheduler's ``allowed-failures`` is 1 here); one that dies every time makes the
encode fail with one error line and leaves no file.
"""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest
from bounded_run import assert_one_line_error, run_cli
from phantoms import blob_phantom

distributed = pytest.importorskip(
    "distributed", reason="dask.distributed is not installed (pip install dask[distributed])"
)
dask = pytest.importorskip("dask", reason="dask is not installed (pip install dask[distributed])")

import core.io  # noqa: E402
from core import codec  # noqa: E402
from core.codec import encoder  # noqa: E402
from core.distributed import encode, encode_file, render  # noqa: E402
from core.distributed.source import NpySource  # noqa: E402
from core.errors import CvrError, CvrInputError, CvrSettingsError  # noqa: E402
from core.format import cvrfile  # noqa: E402
from core.render import RenderOptions, TransferFunction, orthographic_view  # noqa: E402
from core.render import render as render_one  # noqa: E402
from core.render.perspective import framing_camera, look_at  # noqa: E402
from core.volume import as_volume  # noqa: E402

SHAPE = (44, 40, 36)
SLAB_VOXELS = 1 << 14  # a few voxel rows a slab: about a dozen slab tasks per pass
DEFAULT_SLAB_VOXELS = encoder.SLAB_VOXELS  # what a command (another process) uses


@pytest.fixture(scope="module")
def client():
    from core.distributed.cluster import worker_environ

    with dask.config.set({"distributed.scheduler.allowed-failures": 1}), worker_environ():
        cluster = distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None,
        )  # fmt: skip
        with cluster, distributed.Client(cluster) as c:
            yield c


@pytest.fixture(autouse=True)
def small_slabs(monkeypatch):
    monkeypatch.setattr(encoder, "SLAB_VOXELS", SLAB_VOXELS)


@pytest.fixture(scope="module")
def volume_file(tmp_path_factory):
    """A uint8 phantom as .npy (its value range starts above 0: the offset matters)."""
    a = np.clip(blob_phantom(SHAPE) * 2.4 + 7, 0, 255).astype(np.uint8)
    path = tmp_path_factory.mktemp("vol") / "blobs.npy"
    np.save(path, a)
    return path


def _sections(raw: bytes) -> tuple[dict, bytes]:
    """The header (without ``encode_seconds``) and every byte after it, of a .cvr file."""
    h_len = struct.unpack_from("<I", raw, 12)[0]
    header = json.loads(raw[40 : 40 + h_len])
    assert isinstance(header["stats"].pop("encode_seconds"), float)
    return header, raw[40 + h_len + 4 :]


def _assert_same_file(a: bytes, b: bytes) -> None:
    ha, rest_a = _sections(a)
    hb, rest_b = _sections(b)
    assert ha == hb
    assert rest_a == rest_b  # tables, index and payload, with their checksums


def _one_process(path, settings) -> bytes:
    return cvrfile.to_bytes(codec.encode(core.io.read(path), settings, threads=1))


SETTINGS = {
    "dct-psnr": codec.EncodeSettings(block=4, psnr=40),
    "dht-bits": codec.EncodeSettings(block=4, bits=5, transform="dht"),
    "dht-overlap": codec.EncodeSettings(block=6, psnr=38, transform="dht", overlap=1),
}


@pytest.mark.parametrize("name", SETTINGS)
def test_encode_is_byte_identical(client, volume_file, tmp_path, name):
    out = tmp_path / "d.cvr"
    encode_file(str(volume_file), out, SETTINGS[name], client=client)
    _assert_same_file(out.read_bytes(), _one_process(volume_file, SETTINGS[name]))


def test_sampled_encode_is_byte_identical(client, volume_file, monkeypatch):
    """Above the search budget the step search sees a sample and each slab task transforms
    its own subcubes (no spectra travel with the tasks)."""
    monkeypatch.setattr(encoder, "DCT_SEARCH_COEFFICIENTS", 1 << 12)
    s = codec.EncodeSettings(block=4, psnr=42)
    cv = encode(str(volume_file), s, client=client)
    _assert_same_file(cvrfile.to_bytes(cv), _one_process(volume_file, s))


def test_encode_file_streams_the_payload_slab_by_slab(client, volume_file, tmp_path, monkeypatch):
    """The client's volume has no payload: the file's streams arrive one slab's run at a
    time from the workers holding them."""
    from core.distributed import encoding

    seen = {}
    write_parts = cvrfile.write_parts

    def spy(path, cv, rows):
        seen["client_payload"] = cv.encoded.payload.size
        runs = []

        def each():
            for r in rows:
                runs.append(r.payload.size)
                yield r

        size = write_parts(path, cv, each())
        seen["runs"] = runs
        return size

    monkeypatch.setattr(encoding.cvrfile, "write_parts", spy)
    s = codec.EncodeSettings(block=4, psnr=40)
    out = tmp_path / "streamed.cvr"
    header = encode_file(str(volume_file), out, s, client=client)
    assert header["file_bytes"] == out.stat().st_size and header["shape"] == list(SHAPE)
    assert seen["client_payload"] == 0
    assert len(seen["runs"]) > 4 and max(seen["runs"]) < sum(seen["runs"]) / 2
    _assert_same_file(out.read_bytes(), _one_process(volume_file, s))


def test_switch_to_the_samples_table_is_byte_identical(client, volume_file, monkeypatch):
    """Past ``TOKEN_BYTES`` of held tokens, the held slabs are packed with the sample's table
    where they are held and the later slab tasks pack their own: still the one-process file."""
    monkeypatch.setattr(encoder, "DCT_SEARCH_COEFFICIENTS", 1 << 12)
    s = codec.EncodeSettings(block=4, psnr=42)
    whole = _one_process(volume_file, s)
    monkeypatch.setattr(encoder, "TOKEN_BYTES", 4000)  # a few slabs in
    one = _one_process(volume_file, s)
    assert _sections(one)[1] != _sections(whole)[1]  # the switch happened
    _assert_same_file(cvrfile.to_bytes(encode(str(volume_file), s, client=client)), one)


def test_held_results_stay_on_the_workers(client):
    """``imap_held`` gathers the summaries only; the held parts are used where they are."""
    from core.distributed.cluster import ClusterWorkers

    w = ClusterWorkers(client)
    got = list(w.imap_held(_summary_and_block, range(5)))
    assert [g[0] for g in got] == [0, 1, 2, 3, 4]
    handles = [g[1] for g in got]
    assert all(isinstance(h, distributed.Future) for h in handles)
    assert all(client.who_has(handles).values())  # each one in a worker's memory
    assert list(w.imap_handles(_block_sum, handles)) == [float(i * 250_000) for i in range(5)]


def _summary_and_block(i: int) -> tuple:
    return i, np.full(250_000, float(i))


def _block_sum(block: np.ndarray) -> float:
    return float(block.sum())


def test_zarr_hdf5_and_dask_array_sources(client, volume_file, tmp_path):
    zarr = pytest.importorskip("zarr", reason="zarr is not installed")
    h5py = pytest.importorskip("h5py", reason="h5py is not installed")
    a = np.load(volume_file)
    store = tmp_path / "blobs.zarr"
    zarr.create_array(str(store), shape=a.shape, chunks=(8, 40, 36), dtype=a.dtype)[:] = a
    with h5py.File(tmp_path / "blobs.h5", "w") as f:
        f.create_dataset("vol", data=a, chunks=(8, 20, 36), compression="gzip")
    s = codec.EncodeSettings(block=4, psnr=40)
    for path in (str(store), f"{tmp_path / 'blobs.h5'}:/vol"):
        _assert_same_file(cvrfile.to_bytes(encode(path, s, client=client)), _one_process(path, s))
    import dask.array as da

    arr = da.from_zarr(str(store))
    one = cvrfile.to_bytes(codec.encode(as_volume(a), s, threads=1))
    _assert_same_file(cvrfile.to_bytes(encode(arr, s, client=client)), one)


def test_codec_encode_takes_a_client(client, volume_file, monkeypatch):
    """``core.codec.encode(volume, client=...)`` for a memory-mapped volume; an in-memory
    one is refused (it would travel whole with every task)."""
    import core.volume

    monkeypatch.setattr(core.volume, "MAP_MIN_VOXELS", 1)  # this small file stays mapped
    mapped = as_volume(np.load(volume_file, mmap_mode="r"), source="blobs.npy")
    assert isinstance(mapped.data, np.memmap)
    s = SETTINGS["dct-psnr"]
    one = cvrfile.to_bytes(codec.encode(mapped, s, threads=1))
    _assert_same_file(cvrfile.to_bytes(codec.encode(mapped, s, client=client)), one)
    with pytest.raises(CvrInputError, match="memory map"):
        codec.encode(as_volume(np.load(volume_file)), s, client=client)
    with pytest.raises(CvrInputError, match="shipped whole"):
        encode(np.load(volume_file), s, client=client)


def test_nan_rows_are_refused(client, tmp_path):
    a = blob_phantom(SHAPE)
    a[30, 3, 4] = np.nan
    np.save(tmp_path / "nan.npy", a)
    with pytest.raises(CvrInputError, match=r"rows .* hold 1 NaN/Inf"):
        encode(str(tmp_path / "nan.npy"), client=client)


def _table() -> TransferFunction:
    ramp = np.linspace(0.0, 1.0, 5)
    colour = np.column_stack([ramp, 1.0 - ramp, 0.5 * ramp])
    return TransferFunction("table", 1.0, opacity_table=ramp**2, color_table=colour)


TFS = {
    "xray": lambda: TransferFunction("xray", 0.05),
    "exponential": lambda: TransferFunction("exponential", 1.0),
    "linear": lambda: TransferFunction("linear", 1.0),
    "table": _table,
}
VIEWS = {
    "orthographic": lambda s: orthographic_view(s, (0.3, 0.5, 0.81), size=(72, 64), pixel_size=0.9),
    "pinhole": lambda s: framing_camera(s, (0.4, -0.3, 0.85), 2.0, 64),
}


@pytest.fixture(scope="module")
def cvr_file(tmp_path_factory):
    cv = codec.encode(as_volume(blob_phantom(SHAPE)), codec.EncodeSettings(block=4, psnr=45))
    path = tmp_path_factory.mktemp("cvr") / "blobs.cvr"
    cvrfile.write(path, cv)
    return path, cv


@pytest.mark.parametrize("view_name", VIEWS)
@pytest.mark.parametrize("tf_name", TFS)
def test_render_equals_one_process(client, cvr_file, view_name, tf_name):
    path, cv = cvr_file
    view, tf = VIEWS[view_name](cv.shape), TFS[tf_name]()
    ref = render_one(cv, view, tf, early_termination=False, threads=1)
    out = render(path, view, tf, client=client, parts=3)
    assert out.stats.projected == ref.stats.projected > 0
    np.testing.assert_allclose(out.rgba, ref.rgba, rtol=0, atol=1e-5)
    seen = np.isfinite(ref.depth)
    np.testing.assert_array_equal(np.isfinite(out.depth), seen)
    np.testing.assert_allclose(out.depth[seen], ref.depth[seen], rtol=1e-5)


def test_render_refuses_uncut_paths(client, cvr_file):
    path, cv = cvr_file
    tf = TransferFunction("exponential", 1.0)
    with pytest.raises(CvrSettingsError, match="'subcubes'"):
        render(path, VIEWS["orthographic"](cv.shape), tf, RenderOptions(quality="paper"),
               client=client)  # fmt: skip
    centre = (np.asarray(cv.shape, float) - 1) / 2
    inside = look_at(centre + (2.0, -1.0, -3.0), centre + (0.0, 0.0, 20.0), 48, 40, 30.0)
    with pytest.raises(CvrSettingsError, match="'split'"):
        render(path, inside, tf, client=client)


def test_cli_encode_and_render(client, volume_file, tmp_path, monkeypatch):
    monkeypatch.setattr(encoder, "SLAB_VOXELS", DEFAULT_SLAB_VOXELS)  # the command's slabs
    address = client.scheduler.address
    out = tmp_path / "cli.cvr"
    res = run_cli(["encode", volume_file, "-o", out, "--block", "4", "--psnr", "40",
                   "--dask", address])  # fmt: skip
    assert res.returncode == 0, res.stderr
    _assert_same_file(out.read_bytes(), _one_process(volume_file, SETTINGS["dct-psnr"]))
    exr = tmp_path / "cli.exr"
    res = run_cli(["render", out, "-o", exr, "--tf", "xray", "--k", "0.02", "--dask", address])
    assert res.returncode == 0, res.stderr
    assert exr.stat().st_size > 0
    bad = run_cli(["encode", volume_file, "-o", tmp_path / "x.cvr", "--dask", "tcp:/nowhere"])
    assert_one_line_error(bad, "--dask takes tcp://HOST:PORT")
    assert not (tmp_path / "x.cvr").exists()


class DyingSource(NpySource):
    """Reads like its file, but the worker process reading it exits: on the first read
    only while ``marker`` does not exist (it is then made), or on every read."""

    def __init__(self, base: NpySource, marker: str, always: bool) -> None:
        super().__init__(base.path, base.offset, base.shape, base.dtype, base.name)
        self.marker, self.always = marker, always

    def read(self, handle, a: int, b: int):
        if self.always or not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os._exit(3)
        return super().read(handle, a, b)


def _dying(volume_file, tmp_path, always: bool) -> DyingSource:
    from core.distributed.source import open_source

    base, _ = open_source(str(volume_file))
    return DyingSource(base, str(tmp_path / "died"), always)


def test_worker_killed_mid_encode_is_retried(client, volume_file, tmp_path):
    s = SETTINGS["dct-psnr"]
    out = tmp_path / "retried.cvr"
    encode_file(_dying(volume_file, tmp_path, always=False), out, s, client=client)
    assert (tmp_path / "died").exists()  # a worker did die
    one = codec.encode(core.io.read(volume_file), s, threads=1)
    _assert_same_file(out.read_bytes(), cvrfile.to_bytes(one))
    client.wait_for_workers(2, timeout=60)


def test_worker_dying_every_time_fails_cleanly(client, volume_file, tmp_path):
    out = tmp_path / "never.cvr"
    with pytest.raises(CvrError, match="worker died") as info:
        encode_file(_dying(volume_file, tmp_path, always=True), out, client=client)
    assert "\n" not in str(info.value)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["died"]  # no temporary left
    client.wait_for_workers(2, timeout=60)
