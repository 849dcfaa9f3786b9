"""Reading a .cvr by range: the payload mapped from the file (cvrfile.read(map_payload=True))
and only the bytes of the decoded streams gathered (core.codec.spectra.stream_bytes)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import codec
from core.codec import spectra
from core.errors import CvrFormatError
from core.format import cvrfile
from core.render import RenderOptions, TransferFunction, orthographic_view, render
from core.render.pipeline import render_part
from core.volume import as_volume


@given(st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 200)), min_size=0, max_size=40))
@settings(max_examples=200, deadline=None)
def test_stream_bytes_is_the_union_of_the_streams_byte_ranges(streams):
    offs = np.array([o for o, _ in streams], np.uint64)
    lens = np.array([n for _, n in streams], np.uint64)
    index, at = spectra.stream_bytes(offs, lens)
    want = sorted({b for o, n in streams for b in range(o // 8, max(o // 8 + 1, -(-(o + n) // 8)))})
    assert index.tolist() == want
    payload = np.arange(2300, dtype=np.int64) % 251
    gathered = payload[index]
    for (o, n), a in zip(streams, at.tolist(), strict=True):
        # the stream's first and last byte sit where its new offset says
        assert gathered[a // 8] == payload[o // 8] and a % 8 == o % 8
        last = (o + n - 1) // 8 if n else o // 8
        assert gathered[(a + n - 1) // 8 if n else a // 8] == payload[last]


@pytest.fixture(scope="module", params=["dct", "dht"])
def cvr_path(request, tmp_path_factory):
    g = np.indices((40, 36, 32)).astype(np.float32)
    vol = 40 * np.exp(-((g - 18) ** 2).sum(0) / 90) + np.sin(g[2] / 3) * 4 + 5
    cv = codec.encode(as_volume(vol), codec.EncodeSettings(block=4, transform=request.param))
    path = tmp_path_factory.mktemp("mapped") / f"{request.param}.cvr"
    cvrfile.write(path, cv)
    return path


def test_a_mapped_file_decodes_and_renders_as_the_read_one(cvr_path):
    full, mapped = cvrfile.read(cvr_path), cvrfile.read(cvr_path, map_payload=True)
    assert isinstance(mapped.encoded.payload, np.memmap)
    np.testing.assert_array_equal(codec.decode(mapped), codec.decode(full))
    view = orthographic_view(full.shape, (0.3, 0.5, 0.81), size=(48, 48))
    tf = TransferFunction("exponential", 2.0)
    a = render(full, view, tf, threads=1).rgba
    b = render(mapped, view, tf, threads=1).rgba
    np.testing.assert_array_equal(a, b)


def test_a_part_of_a_render_reads_part_of_the_streams(cvr_path, monkeypatch):
    gathered = []
    real = spectra.stream_bytes

    def counted(offsets, lengths):
        index, at = real(offsets, lengths)
        gathered.append(index)
        return index, at

    monkeypatch.setattr(spectra, "stream_bytes", counted)
    cv = cvrfile.read(cvr_path, map_payload=True)
    view = orthographic_view(cv.shape, (0.95, 0.2, 0.2), size=(48, 48))
    opts = RenderOptions(early_termination=False, threads=1)
    tf = TransferFunction("exponential", 1.0)
    per_part = []
    for k in range(3):
        gathered.clear()
        render_part(cv, view, tf, opts, (k, 3))
        per_part.append(len(np.unique(np.concatenate(gathered))) if gathered else 0)
    total = cv.encoded.payload.size
    assert max(per_part) < 0.6 * total  # each part reads its share, not the file
    assert sum(per_part) >= 0.9 * total  # and together they read (nearly) all of it


def test_a_damaged_stream_in_a_mapped_file_is_named(cvr_path, tmp_path):
    raw = bytearray(cvr_path.read_bytes())
    cv = cvrfile.read(cvr_path)
    pay_at = len(raw) - 4 - (cv.stats["payload_bytes"])
    for i in range(pay_at, pay_at + cv.encoded.payload.size // 2):
        raw[i] ^= 0xA5
    bad = tmp_path / "bad.cvr"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CvrFormatError):
        cvrfile.read(bad)  # the payload checksum
    mapped = cvrfile.read(bad, map_payload=True)  # not read: no checksum
    with pytest.raises(CvrFormatError, match="row"):
        codec.decode(mapped)
