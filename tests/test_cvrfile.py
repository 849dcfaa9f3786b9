"""The .cvr container: round trips, golden fixtures, random access, hostile files, atomic writes."""

import binascii
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from core import codec
from core.errors import CvrFormatError, CvrInputError
from core.format import cvrfile
from core.volume import as_volume

FIX = Path(__file__).parent / "fixtures"
# One folder per format version (v1, v2, ...): every version's files keep decoding.
GOLDEN = sorted(f"{p.parent.name}/{p.stem}" for p in FIX.glob("v[0-9]*/*.cvr"))


def sample(shape=(10, 12, 9), seed=0):
    rng = np.random.default_rng(seed)
    g = np.indices(shape).astype(np.float32)
    return (np.sin(g[0] / 3) * np.cos(g[1] / 4) * 50 + g[2] + rng.normal(size=shape)).astype(
        np.float32
    )


@pytest.fixture(scope="module")
def blob():
    cv = codec.encode(
        as_volume(sample(), spacing=(1.5, 3.2, 3.2), origin=(1, 2, 3)),
        codec.EncodeSettings(block=4, psnr=45),
    )
    return cv, cvrfile.to_bytes(cv)


def test_round_trip_bytes_and_file(tmp_path, blob):
    cv, b = blob
    back = cvrfile.from_bytes(b)
    np.testing.assert_array_equal(codec.decode(back), codec.decode(cv))
    assert back.spacing == (1.5, 3.2, 3.2) and back.origin == (1.0, 2.0, 3.0)
    assert back.settings == cv.settings and back.shape == cv.shape
    p = tmp_path / "v.cvr"
    assert cvrfile.write(p, cv) == len(b) == p.stat().st_size
    assert p.read_bytes() == b
    h = cvrfile.read_header(p)
    assert h["shape"] == [10, 12, 9] and h["settings"]["block"] == 4 and h["file_bytes"] == len(b)


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_fixtures_decode_unchanged(name):
    """Frozen files of every format version: decoding reproduces the committed arrays."""
    cv = cvrfile.read(FIX / f"{name}.cvr")
    want = np.load(FIX / f"{name}.decoded.npy")
    got = codec.decode(cv)
    assert got.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * max(1.0, float(np.abs(want).max())))
    assert cv.spacing == (1.0, 0.5, 2.0)


def test_golden_set_is_present():
    assert len(GOLDEN) >= 3
    assert (FIX / f"v{cvrfile.VERSION[0]}").is_dir()  # the current version has its fixtures


def test_one_subcube_read_on_its_own(tmp_path, blob):
    cv, b = blob
    p = tmp_path / "v.cvr"
    p.write_bytes(b)
    allspec = codec.decode_spectra(cv)
    for k in (0, 3, len(cv.block_ids) - 1):
        bid = int(cv.block_ids[k])
        got = cvrfile.read_subcube_spectrum(p, bid)  # one subcube through the same matrices
        np.testing.assert_allclose(got, allspec[k], rtol=0, atol=1e-12 * np.abs(allspec).max())
    if cv.empty.any():
        e = int(np.flatnonzero(cv.empty)[0])
        assert not cvrfile.read_subcube_spectrum(p, e).any()
    with pytest.raises(CvrInputError):
        cvrfile.read_subcube_spectrum(p, 10**6)


def _resign(buf: bytearray) -> bytearray:
    """Recompute every CRC so that only the semantic damage remains."""
    pre = cvrfile._PRE.size
    buf[pre : pre + 4] = struct.pack("<I", binascii.crc32(bytes(buf[:pre])))
    _, _, _, H, T, I, P = cvrfile._PRE.unpack(bytes(buf[:pre]))
    pos = cvrfile.PREAMBLE
    for n in (H, T, I, P):
        buf[pos + n : pos + n + 4] = struct.pack("<I", binascii.crc32(bytes(buf[pos : pos + n])))
        pos += n + 4
    return buf


def _with_header(b: bytes, change) -> bytes:
    pre = cvrfile._PRE.size
    magic, ma, mi, H, T, I, P = cvrfile._PRE.unpack(b[:pre])
    h = json.loads(b[cvrfile.PREAMBLE : cvrfile.PREAMBLE + H])
    change(h)
    hb = json.dumps(h).encode()
    rest = b[cvrfile.PREAMBLE + H + 4 :]
    new = bytearray(
        cvrfile._PRE.pack(magic, ma, mi, len(hb), T, I, P) + b"\0" * 4 + hb + b"\0" * 4 + rest
    )
    return bytes(_resign(new))


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda b: b"NOTACVR!" + b[8:], "wrong magic"),
        (lambda b: b[:8] + struct.pack("<H", 9) + b[10:], "version 9"),
        (lambda b: b[:-1], "truncated|checksum"),
        (lambda b: b[: len(b) // 2], "truncated"),
        (lambda b: b + b"\0", "truncated or corrupt"),
        (lambda b: b[:12] + b"\xff\xff\xff\x7f" + b[16:], "checksum|exceeds"),
        (lambda b: b[:5], "not a .cvr"),
        (lambda b: b"", "not a .cvr"),
    ],
)
def test_damaged_files_rejected(blob, damage, message):
    _, b = blob
    with pytest.raises(CvrFormatError, match=message):
        cvrfile.from_bytes(damage(b))


def test_every_flipped_byte_is_caught(blob):
    """A flipped byte anywhere is rejected by a CRC or a consistency check, never another error."""
    _, b = blob
    rng = np.random.default_rng(0)
    for pos in rng.choice(len(b), size=200, replace=False):
        bad = bytearray(b)
        bad[pos] ^= 0x5A
        with pytest.raises(CvrFormatError):
            cvrfile.from_bytes(bytes(bad))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda h: h.update(shape=[10**6, 10**6, 10**6]), "exceeds the limit"),
        (lambda h: h.update(shape=[10, -1, 9]), "invalid shape"),
        (lambda h: h.update(grid=[9, 9, 9]), "does not match"),
        (lambda h: h.update(row_length=10**9), "row length"),
        (lambda h: h["settings"].update(block=1000), "malformed"),
        (lambda h: h["settings"].update(color="red"), "unknown settings"),
        (lambda h: h.update(value_min=5e300, value_max=1.0), "value range"),
        (lambda h: h.pop("dc_step"), "malformed"),
    ],
)
def test_hostile_headers_rejected_before_allocation(blob, change, message):
    _, b = blob
    with pytest.raises(CvrFormatError, match=message):
        cvrfile.from_bytes(_with_header(b, change))


def test_header_not_json(blob):
    _, b = blob
    bad = bytearray(b)
    bad[cvrfile.PREAMBLE] = ord("{") ^ 0xFF
    with pytest.raises(CvrFormatError, match="JSON|checksum"):
        cvrfile.from_bytes(bytes(_resign(bad)))


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CvrInputError, match="file not found"):
        cvrfile.read(tmp_path / "nope.cvr")
    with pytest.raises(CvrInputError):
        cvrfile.read(tmp_path)


def test_failed_write_keeps_existing_file(tmp_path, blob, monkeypatch):
    cv, b = blob
    p = tmp_path / "keep.cvr"
    p.write_bytes(b"precious")

    def boom(_cv):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(cvrfile, "to_bytes", boom)
    with pytest.raises(RuntimeError):
        cvrfile.write(p, cv)
    assert p.read_bytes() == b"precious"
    assert [q.name for q in tmp_path.iterdir()] == ["keep.cvr"]


def test_cli_encode_info_decode(tmp_path, capsys):
    from core.cli.commands import main

    a = sample((9, 9, 9)).astype(np.float32)
    src = tmp_path / "a.npy"
    np.save(src, a)
    out = tmp_path / "a.cvr"
    assert main(["encode", str(src), "-o", str(out), "--block", "4", "--psnr", "40"]) == 0
    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    assert info["shape"] == [9, 9, 9] and info["psnr_db"] >= 40
    assert main(["info", str(out)]) == 0
    dec = tmp_path / "d.npy"
    assert main(["decode", str(out), "-o", str(dec)]) == 0
    assert np.load(dec).shape == (9, 9, 9)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["encode", "missing.npy", "-o", "x.cvr"], "file not found"),
        (["decode", "missing.cvr", "-o", "x.npy"], "file not found"),
        (["encode", "a.npy", "-o", "x.cvr", "--bits", "3", "--psnr", "40"], "not allowed"),
        (["encode", "a.npy", "-o", "x.cvr", "--block", "99"], "subcube size"),
        (["info", "bad.cvr"], "wrong magic|not a .cvr"),
        (["encode", "a.xyz", "-o", "x.cvr"], "xyz|extension|format"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, monkeypatch, capsys, argv, message):
    from core.cli.commands import main

    monkeypatch.chdir(tmp_path)
    np.save("a.npy", sample((5, 5, 5)))
    Path("bad.cvr").write_bytes(b"garbage!" * 10)
    Path("a.xyz").write_bytes(b"123")
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("cvr: error:")
    import re

    assert re.search(message, err), err


def test_cli_render_fourier_raycast_and_supersampled(tmp_path, capsys):
    """``python -m core render``: both methods write a self-describing EXR (and a PNG
    preview); ``--supersample`` gives the raycast method's antialiased ground truth."""
    from core.cli.commands import main
    from core.image import exr

    g = np.mgrid[0:24, 0:20, 0:28].astype(np.float32)
    a = 200 * np.exp(-(((g[0] - 12) / 5) ** 2 + ((g[1] - 10) / 4) ** 2 + ((g[2] - 14) / 6) ** 2))
    src, cvr = tmp_path / "a.npy", tmp_path / "a.cvr"
    np.save(src, a)
    assert main(["encode", str(src), "-o", str(cvr), "--block", "8"]) == 0
    common = ["--view-dir", "0.3,0.5,0.8", "--pixel-size", "3", "--size", "14,12"]
    img = {}
    for name, extra in (
        ("fourier", []),
        ("raycast", ["--method", "raycast"]),
        ("super", ["--method", "raycast", "--supersample", "3"]),
    ):
        out = tmp_path / f"{name}.exr"
        argv = ["render", str(cvr), "-o", str(out), *common, *extra]
        assert main([*argv, "--preview", str(tmp_path / f"{name}.png")]) == 0
        channels, attrs = exr.read_exr(out)
        assert attrs["cvr.method"] == ("fourier" if name == "fourier" else "raycast")
        assert attrs["cvr.supersample"] == (3 if name == "super" else 1)
        assert attrs["cvr.render_seconds"] > 0 and (tmp_path / f"{name}.png").stat().st_size > 0
        img[name] = channels["A"]
        assert img[name].shape == (12, 14)
    assert not np.array_equal(img["super"], img["raycast"])  # more rays per pixel
    assert np.abs(img["super"] - img["raycast"]).max() < 0.2  # of the same smooth blob
    capsys.readouterr()
    assert main(["render", str(cvr), "-o", str(tmp_path / "x.exr"), "--supersample", "2"]) != 0
    assert "--method raycast only" in capsys.readouterr().err


def test_cli_size_alone_frames_the_whole_volume(tmp_path):
    """``render --size W,H`` without ``--pixel-size`` fits the volume to the image; with
    neither, one voxel per pixel; with both, exactly what was asked."""
    from core.cli.commands import main
    from core.image import exr
    from core.render.camera import fit_pixel_size

    g = np.mgrid[0:16, 0:12, 0:20].astype(np.float32)
    a = np.where(((g - g.mean(axis=(1, 2, 3))[:, None, None, None]) ** 2).sum(0) < 30, 200, 0)
    src, cvr = tmp_path / "a.npy", tmp_path / "a.cvr"
    np.save(src, a.astype(np.float32))
    assert main(["encode", str(src), "-o", str(cvr), "--block", "4"]) == 0
    cases = {
        "fit": (["--size", "200,100"], fit_pixel_size(a.shape, (0.3, 0.5, 0.8), (200, 100))),
        "voxel": ([], 1.0),
        "both": (["--size", "200,100", "--pixel-size", "0.5"], 0.5),
    }
    for name, (extra, ps) in cases.items():
        out = tmp_path / f"{name}.exr"
        assert main(["render", str(cvr), "-o", str(out), "--view-dir", "0.3,0.5,0.8", *extra]) == 0
        _, attrs = exr.read_exr(out)
        m = np.asarray(attrs["cvr.pixel_to_index"], dtype=np.float64).reshape(4, 4)
        assert np.linalg.norm(m[:3, 0]) == pytest.approx(ps, rel=1e-9), name
    assert cases["fit"][1] > 0.1  # the 16x12x20 volume is fitted, not shown at 1 voxel/pixel


def _runs(cv, cuts):
    """The rows of ``cv`` packed again in runs ``[cuts[i], cuts[i + 1])`` with its table."""
    from core.codec.entropy import decode_rows, encode_rows

    enc = cv.encoded
    rows = decode_rows(enc.payload, enc.bit_offsets, enc.table, enc.row_length)
    return [encode_rows(rows[a:b], enc.table) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


@pytest.mark.parametrize("transform", ["dct", "dht"])
def test_write_parts_is_write_for_any_cut_of_the_rows(tmp_path, transform):
    """Runs packed apart, joined at bit boundaries as they are written, give write()'s file."""
    cv = codec.encode(as_volume(sample((20, 18, 17), seed=3)), codec.EncodeSettings(
        block=4, psnr=38, transform=transform))  # fmt: skip
    n = cv.encoded.n_rows
    assert n > 10 and cv.encoded.bit_lengths[0] % 8  # the joins fall inside bytes
    want = cvrfile.to_bytes(cv)
    for cuts in ([0, n], [0, 1, n], [0, 3, 3, 7, n - 1, n], list(range(n + 1))):
        out = tmp_path / f"parts{len(cuts)}.cvr"
        size = cvrfile.write_parts(out, cv, iter(_runs(cv, cuts)))
        assert out.read_bytes() == want and size == len(want)
    assert cvrfile.read(out).encoded.n_rows == n


def test_write_parts_refuses_rows_that_are_not_the_index_and_keeps_the_old_file(tmp_path):
    cv = codec.encode(as_volume(sample((16, 16, 16), seed=5)), codec.EncodeSettings(block=4))
    n = cv.encoded.n_rows
    out = tmp_path / "kept.cvr"
    out.write_bytes(b"an older file")
    runs = _runs(cv, [0, 2, n])
    with pytest.raises(CvrInputError, match="are not the index's rows"):
        cvrfile.write_parts(out, cv, [runs[1], runs[0]])
    with pytest.raises(CvrInputError, match=f"end at row 2 of {n}"):
        cvrfile.write_parts(out, cv, runs[:1])
    assert out.read_bytes() == b"an older file"
    assert [p.name for p in tmp_path.iterdir()] == ["kept.cvr"]  # no temporary left
