"""Hostile .cvr headers, table files and edge values through the real CLI.

Each hostile .cvr is a valid file whose header is rewritten and signed again (correct
preamble and header CRCs), the realistic attack: only the checks on the header's content
stand between it and the decoder.  The CLI runs in a child process bounded in memory
and time (``bounded_run``) and must answer bad input with one ``cvr: error:`` line.
"""

from __future__ import annotations

import json
import os
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from bounded_run import assert_one_line_error, run_cli

import core.render.raycast as rc
from core import codec
from core.cli.commands import main
from core.errors import CvrError, CvrFormatError, CvrInputError
from core.format import cvrfile
from core.render.camera import orthographic_view
from core.render.composite import finish_rgba
from core.render.transfer import TransferFunction, load_table
from core.volume import as_volume

F32_MAX = float(np.finfo(np.float32).max)


# ----------------------------------------------------------------------------- helpers


def _sections(blob: bytes) -> tuple[int, int, int, int]:
    return struct.unpack("<IIQQ", blob[12:36])


def _header_text(blob: bytes) -> bytes:
    H = _sections(blob)[0]
    return blob[cvrfile.PREAMBLE : cvrfile.PREAMBLE + H]


def _signed(blob: bytes, header: bytes) -> bytes:
    """``blob`` with its header replaced by ``header``, preamble and header CRCs recomputed."""
    H, T, I, P = _sections(blob)
    rest = blob[cvrfile.PREAMBLE + H + 4 :]  # table, index, payload, each with its CRC
    pre = cvrfile._PRE.pack(cvrfile.MAGIC, *cvrfile.VERSION, len(header), T, I, P)
    return (
        pre
        + struct.pack("<I", cvrfile._crc(pre))
        + header
        + struct.pack("<I", cvrfile._crc(header))
        + rest
    )


def _forged(blob: bytes, change) -> bytes:
    h = json.loads(_header_text(blob))
    change(h)
    return _signed(blob, json.dumps(h, separators=(",", ":")).encode())


def _set(path: str, value):
    """A change setting ``h[a][b]...`` (path ``"a.b"``) to ``value``."""

    def change(h):
        *outer, last = path.split(".")
        for key in outer:
            h = h[key]
        h[last] = value

    return change


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A small valid .cvr made by the CLI (16^3 float32 noise)."""
    d = tmp_path_factory.mktemp("good")
    np.save(d / "good.npy", np.random.default_rng(0).random((16, 16, 16), dtype=np.float32))
    res = run_cli(["encode", "good.npy", "-o", "good.cvr"], cwd=d)
    assert res.returncode == 0, res.stderr
    return d / "good.cvr"


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> bytes:
    """The bytes of a very small valid .cvr (four 4^3 subcubes), for flipping every byte."""
    v = np.random.default_rng(1).random((6, 5, 4), dtype=np.float32)
    return cvrfile.to_bytes(codec.encode(as_volume(v), codec.EncodeSettings(block=4)))


def _all_commands_refuse(path: Path, cwd: Path, *fragments: str) -> None:
    for args in (
        ["info", path.name],
        ["decode", path.name, "-o", "out.npy"],
        ["render", path.name, "-o", "out.exr"],
    ):
        assert_one_line_error(run_cli(args, cwd=cwd), *fragments)


# ----------------------------------------------------------------------------- headers


def test_deeply_nested_header_is_one_line_error(good, tmp_path):
    header = b'{"shape":' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    p = tmp_path / "deep.cvr"
    p.write_bytes(_signed(good.read_bytes(), header))
    _all_commands_refuse(p, tmp_path, "nested deeper")


def test_5000_digit_integer_in_header_is_one_line_error(good, tmp_path):
    text = _header_text(good.read_bytes()).replace(b'"n_stored":8', b'"n_stored":' + b"9" * 5000)
    assert b"9" * 5000 in text
    p = tmp_path / "digits.cvr"
    p.write_bytes(_signed(good.read_bytes(), text))
    _all_commands_refuse(p, tmp_path, "5000 digits")


@pytest.mark.parametrize(
    "key, value",
    [("psnr_db", "high"), ("max_abs_error", [1]), ("raw_bytes", 1.5), ("rmse", True)],
)
def test_non_numeric_stats_refused(good, tmp_path, key, value):
    p = tmp_path / "stats.cvr"
    p.write_bytes(_forged(good.read_bytes(), _set(f"stats.{key}", value)))
    assert_one_line_error(run_cli(["info", p.name], cwd=tmp_path), "stats", key)
    assert_one_line_error(run_cli(["info", p.name, "--json"], cwd=tmp_path), "stats", key)


def test_fractional_shape_refused(good, tmp_path):
    p = tmp_path / "frac.cvr"
    p.write_bytes(_forged(good.read_bytes(), _set("shape", [16.5, 16, 16])))
    _all_commands_refuse(p, tmp_path, "invalid shape")
    with pytest.raises(CvrFormatError, match="invalid shape"):  # 16.0 is not an integer either
        cvrfile.from_bytes(_forged(good.read_bytes(), _set("shape", [16.0, 16, 16])))


@pytest.mark.parametrize(
    "literal, fragment", [(b"NaN", "NaN"), (b"-Infinity", "Infinity"), (b"1e400", "origin")]
)
def test_nan_origin_refused(good, tmp_path, literal, fragment):
    text = _header_text(good.read_bytes()).replace(
        b'"origin":[0.0,', b'"origin":[' + literal + b","
    )
    assert literal in text
    p = tmp_path / "nan.cvr"
    p.write_bytes(_signed(good.read_bytes(), text))
    _all_commands_refuse(p, tmp_path, fragment)


@pytest.mark.parametrize(
    "path, value, fragment",
    [
        ("origin", [0, 0], "origin"),
        ("spacing", [1, 0, 1], "spacing"),
        ("spacing", [1, -2, 1], "spacing"),
        ("spacing", ["1", 1, 1], "spacing"),
        ("grid", [2.0, 2, 2], "grid"),
        ("row_length", 513.0, "row_length"),
        ("n_stored", True, "n_stored"),
        ("step_base", "0", "step_base"),
        ("dc_step", None, "dc_step"),
        ("value_min", "0", "value_min"),
        ("source_dtype", "object", "source_dtype"),
        ("source_dtype", "(1000000000,)f8", "source_dtype"),
        ("transform", "fft", "transform"),
        ("settings.overlap", True, "overlap"),
        ("settings.deadzone", "0.1", "deadzone"),
        ("settings.block", 8.0, "block"),
        ("source", 5, "source"),
        ("tool", ["cvr"], "tool"),
    ],
)
def test_every_header_field_is_type_and_range_checked(good, path, value, fragment):
    with pytest.raises(CvrFormatError, match=fragment):
        cvrfile.from_bytes(_forged(good.read_bytes(), _set(path, value)))


def test_missing_field_is_named(good):
    with pytest.raises(CvrFormatError, match="'origin' is missing"):
        cvrfile.from_bytes(_forged(good.read_bytes(), lambda h: h.pop("origin")))


def test_forged_stored_count_caught_by_info(good, tmp_path):
    """Signed header, index of another length: info checks the index against the header."""
    p = tmp_path / "count.cvr"
    p.write_bytes(_forged(good.read_bytes(), _set("n_stored", 7)))
    assert_one_line_error(run_cli(["info", p.name], cwd=tmp_path), "index")


# ----------------------------------------------------------------------------- info checksums


def test_info_on_good_file_reports_verified_checksums(good):
    res = run_cli(["info", good.name], cwd=good.parent)
    assert res.returncode == 0, res.stderr
    assert "checksums: all 5 verified" in res.stdout
    res = run_cli(["info", good.name, "--json"], cwd=good.parent)
    assert res.returncode == 0, res.stderr
    checks = json.loads(res.stdout)["checks"]
    assert checks["checksums_verified"] == 5
    assert checks["sections"] == ["preamble", "header", "Huffman table", "index", "payload"]


def test_info_catches_every_single_byte_flip(small, tmp_path, capsys):
    p = tmp_path / "flip.cvr"
    missed = []
    for pos in range(len(small)):
        bad = bytearray(small)
        bad[pos] ^= 0xFF
        p.write_bytes(bad)
        code = main(["info", str(p)])
        err = capsys.readouterr().err.splitlines()
        if code != 2 or len(err) != 1 or not err[0].startswith("cvr: error: "):
            missed.append(pos)
    assert not missed, f"{len(missed)} of {len(small)} flips not reported: {missed[:10]}"


def test_info_flip_in_each_section_through_the_cli(small, tmp_path):
    H, T, I, P = _sections(small)
    starts = [0, 40, 40 + H + 4, 40 + H + T + 8, 40 + H + T + I + 12, len(small) - 1]
    for k, pos in enumerate(starts):
        bad = bytearray(small)
        bad[pos] ^= 0x01
        (tmp_path / f"f{k}.cvr").write_bytes(bad)
        assert_one_line_error(run_cli(["info", f"f{k}.cvr"], cwd=tmp_path))


def test_verify_streams_the_payload_in_chunks(small, tmp_path, monkeypatch):
    monkeypatch.setattr(cvrfile, "CRC_CHUNK", 7)
    p = tmp_path / "s.cvr"
    p.write_bytes(small)
    assert cvrfile.verify(p) == cvrfile.SECTIONS
    bad = bytearray(small)
    bad[-10] ^= 0x10  # in the payload
    p.write_bytes(bad)
    with pytest.raises(CvrFormatError, match="payload checksum"):
        cvrfile.verify(p)


# ----------------------------------------------------------------------------- table files


def test_table_json_deep_and_huge_int(good, tmp_path):
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (tmp_path / "big.json").write_text("[[0,0,0,0," + "9" * 5000 + "],[1,1,1,1,1]]")
    (tmp_path / "good.cvr").write_bytes(good.read_bytes())
    for name, frag in (("deep.json", "nested deeper"), ("big.json", "5000 digits")):
        res = run_cli(
            ["render", "good.cvr", "-o", "o.exr", "--tf", "table", "--table", name], cwd=tmp_path
        )
        assert_one_line_error(res, frag)


def test_table_fifo_does_not_hang(good, tmp_path):
    os.mkfifo(tmp_path / "t.json")
    (tmp_path / "good.cvr").write_bytes(good.read_bytes())
    res = run_cli(
        ["render", "good.cvr", "-o", "o.exr", "--tf", "table", "--table", "t.json"],
        cwd=tmp_path,
        timeout=30,
    )
    assert_one_line_error(res, "FIFO")
    with pytest.raises(CvrInputError, match="FIFO"):
        load_table(tmp_path / "t.json")


def test_table_dev_zero_refused(good, tmp_path):
    os.symlink("/dev/zero", tmp_path / "z.json")
    (tmp_path / "good.cvr").write_bytes(good.read_bytes())
    res = run_cli(
        ["render", "good.cvr", "-o", "o.exr", "--tf", "table", "--table", "z.json"], cwd=tmp_path
    )
    assert_one_line_error(res, "device")


def test_table_too_large_refused(tmp_path):
    p = tmp_path / "huge.csv"
    with open(p, "wb") as fh:
        fh.truncate(5 << 20)
    with pytest.raises(CvrInputError, match="bytes"):
        load_table(p)


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize(
    "settings",
    [
        codec.EncodeSettings(),
        codec.EncodeSettings(psnr=20),
        codec.EncodeSettings(psnr=90),
        codec.EncodeSettings(bits=0),
        codec.EncodeSettings(bits=10),
        codec.EncodeSettings(block=4, overlap=1, bits=6),
    ],
    ids=["psnr45", "psnr20", "psnr90", "bits0", "bits10", "overlap"],
)
def test_float32_extremes_round_trip(settings):
    rng = np.random.default_rng(3)
    v = ((rng.random((12, 11, 10)) * 2 - 1) * F32_MAX).astype(np.float32)
    v[0, 0, 0], v[-1, -1, -1] = F32_MAX, -F32_MAX
    cv = cvrfile.from_bytes(cvrfile.to_bytes(codec.encode(as_volume(v), settings)))
    with np.errstate(all="raise"):  # no float32 overflow on the way
        out = codec.decode(cv)
    assert np.isfinite(out).all()
    err = out.astype(np.float64) - v
    mse = float(np.mean(err**2))
    psnr = 10 * np.log10((2 * F32_MAX) ** 2 / mse)
    if settings.psnr is not None or settings.bits is None:
        assert psnr >= cv.settings.resolved().psnr  # the target is the promise
    # the figures stored for the file are the ones measured on the decoded volume
    assert abs(psnr - cv.stats["psnr_db"]) < 1e-6
    assert np.isclose(np.abs(err).max(), cv.stats["max_abs_error"], rtol=1e-9)


def test_float32_extremes_through_the_cli(tmp_path):
    v = np.where(np.random.default_rng(0).random((16, 16, 16)) < 0.5, F32_MAX, -F32_MAX)
    np.save(tmp_path / "x.npy", v.astype(np.float32))
    res = run_cli(["encode", "x.npy", "-o", "x.cvr"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "Warning" not in res.stderr
    res = run_cli(["info", "x.cvr"], cwd=tmp_path)
    assert res.returncode == 0 and "3.40282e+38" in res.stdout, res.stderr
    assert run_cli(["decode", "x.cvr", "-o", "y.npy"], cwd=tmp_path).returncode == 0
    out = np.load(tmp_path / "y.npy").astype(np.float64)
    psnr = 10 * np.log10((2 * F32_MAX) ** 2 / np.mean((out - v) ** 2))
    assert np.isfinite(out).all() and psnr >= 45.0
    for method in ("fourier", "raycast"):  # densities normalised without overflow
        res = run_cli(["render", "x.cvr", "-o", f"{method}.exr", "--method", method], cwd=tmp_path)
        assert res.returncode == 0, res.stderr


def test_huge_view_dir_is_normalised(good, tmp_path):
    a = orthographic_view((16, 16, 16), (1e308, 1e308, 1e308))
    b = orthographic_view((16, 16, 16), (1.0, 1.0, 1.0))
    np.testing.assert_allclose(a.pixel_to_index, b.pixel_to_index, rtol=0, atol=1e-12)
    assert (a.width, a.height) == (b.width, b.height)
    tiny = orthographic_view((16, 16, 16), (1e-320, 0.0, 0.0))
    np.testing.assert_array_equal(tiny.view_dir, [1.0, 0.0, 0.0])
    res = run_cli(
        ["render", good.name, "-o", str(tmp_path / "o.exr"), "--view-dir", "1e308,1e308,1e308"],
        cwd=good.parent,
    )
    assert res.returncode == 0, res.stderr
    res = run_cli(
        ["render", good.name, "-o", str(tmp_path / "o.exr"), "--view-dir", "0,0,0"],
        cwd=good.parent,
    )
    assert_one_line_error(res, "non-zero")


# ----------------------------------------------------------------------------- paths


def test_folder_given_as_cvr(tmp_path):
    (tmp_path / "dir.cvr").mkdir()
    for args in (["info", "dir.cvr"], ["decode", "dir.cvr", "-o", "o.npy"]):
        line = assert_one_line_error(run_cli(args, cwd=tmp_path), "is a folder")
        assert "not found" not in line


def test_newline_in_file_name(good, tmp_path):
    name = "a\nb.cvr"
    assert_one_line_error(run_cli(["info", "missing\n.cvr"], cwd=tmp_path), "not found")
    (tmp_path / name).write_bytes(good.read_bytes()[:100])  # truncated
    for args in (["info", name], ["decode", name, "-o", "o.npy"]):
        assert_one_line_error(run_cli(args, cwd=tmp_path))
    (tmp_path / name).write_bytes(good.read_bytes())
    res = run_cli(["info", name], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[0] == "a\\nb.cvr"
    (tmp_path / "t\n.json").write_text("[[0,0,0,0,0]]")
    with pytest.raises(CvrError) as e:  # a table of one row, named on one line
        load_table(tmp_path / "t\n.json")
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------- ray caster


def _unchunked(d, view, tf):
    """The ray caster's result from whole-image accumulators, finished by finish_rgba."""
    if tf.kind == "xray":
        x = rc.line_integrals(d, view)
        return finish_rgba(tf, (np.float32(tf.k) * x)[..., None], np.zeros_like(x))
    rgb, a, _ = rc.march(d, view, tf)
    return finish_rgba(tf, rgb, a)


@pytest.mark.parametrize("kind", ["xray", "exponential", "table"])
def test_ray_caster_in_place_finish_matches_accumulators(kind, monkeypatch):
    d = np.random.default_rng(2).random((12, 14, 10), dtype=np.float32)
    view = orthographic_view(d.shape, (0.3, 0.5, 0.8), pixel_size=0.3)
    tf = (
        TransferFunction("table", 1.3, opacity_table=[0, 0.4, 0.9], color_table=np.eye(3))
        if kind == "table"
        else TransferFunction(kind, 0.8)
    )
    want = _unchunked(d, view, tf)
    np.testing.assert_array_equal(rc.raycast(d, view, tf), want)
    monkeypatch.setattr(rc, "CHUNK_RAYS", 97)  # many chunks, finished chunk by chunk
    np.testing.assert_allclose(rc.raycast(d, view, tf), want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("kind", ["xray", "exponential"])
def test_ray_caster_memory_stays_within_the_stated_budget(kind):
    """Peak memory is the RGBA result, the padded volume and at most SCRATCH_BYTES."""
    d = np.random.default_rng(0).random((16, 16, 16), dtype=np.float32)
    view = orthographic_view(d.shape, (0.3, 0.5, 0.8), size=(2048, 2048), pixel_size=0.01)
    tf = TransferFunction(kind, 1.0)
    tracemalloc.start()
    try:
        img = rc.raycast(d, view, tf, step=2.0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert img.nbytes == rc.BYTES_PER_PIXEL * view.width * view.height
    padded = 8 * (d.shape[0] + 2) * (d.shape[1] + 2) * (d.shape[2] + 1)
    assert peak - img.nbytes <= rc.SCRATCH_BYTES + padded, (peak - img.nbytes) / 2**20


def test_brackets_inside_strings_do_not_count_as_nesting():
    """The depth bound counts only structure: brackets in strings (escaped quotes too) don't."""
    from core.files.guards import JSON_MAX_DEPTH, loads_json

    deep_text = "[" * 100 + "{" * 100
    text = '{"a": "' + deep_text + '", "b\\\\": "\\"[[["}'
    assert loads_json(text)["a"] == deep_text
    ok = "[" * JSON_MAX_DEPTH + "]" * JSON_MAX_DEPTH
    assert loads_json(ok) is not None
    with pytest.raises(CvrFormatError, match="nested deeper"):
        loads_json('["\\"", ' + "[" * JSON_MAX_DEPTH + "]" * JSON_MAX_DEPTH + "]")
