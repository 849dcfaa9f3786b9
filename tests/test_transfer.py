"""Tests of core.render.transfer: closed-form opacities, tables, table files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.errors import CvrFormatError, CvrInputError, CvrSettingsError
from core.render.transfer import TransferFunction, load_table

D = np.linspace(-0.25, 1.25, 61, dtype=np.float32)  # includes values outside [0, 1]
DC = np.clip(D.astype(np.float64), 0, 1)


def test_closed_forms():
    np.testing.assert_array_equal(TransferFunction("xray", 3.0).opacity(D), 0)
    np.testing.assert_allclose(
        TransferFunction("exponential", 2.5).opacity(D), 1 - np.exp(-2.5 * DC), rtol=1e-6
    )
    np.testing.assert_allclose(
        TransferFunction("linear", 1.7).opacity(D), np.minimum(1, 1.7 * DC), rtol=1e-6
    )
    for kind in ("xray", "exponential", "linear"):
        tf = TransferFunction(kind, 2.0)
        c = tf.color(D)
        assert c.shape == D.shape + (3,) and c.dtype == np.float32
        np.testing.assert_array_equal(c, np.repeat(DC[:, None], 3, axis=1).astype(np.float32))
        assert tf.color_compact(D).shape == D.shape + (1,)


def test_dtypes_and_shapes():
    tf = TransferFunction("exponential")
    x = np.zeros((2, 3, 4), np.float64)
    assert tf.opacity(x).dtype == np.float32 and tf.opacity(x).shape == (2, 3, 4)
    assert tf.segment_opacity(x, 2.0).dtype == np.float32
    assert tf.color(0.5).shape == (3,)


@pytest.mark.parametrize("kind", ["exponential", "linear", "table"])
def test_segment_opacity_is_power_of_transmittance(kind):
    tf = _table_tf(1.3) if kind == "table" else TransferFunction(kind, 1.3)
    o = tf.opacity(D).astype(np.float64)
    for n in (0.0, 0.5, 1.0, 3.0, 17.25):
        want = 1 - (1 - o) ** n
        np.testing.assert_allclose(tf.segment_opacity(D, n), want, atol=2e-6)
    assert np.all(tf.segment_opacity(D, 0.0) == 0)


def test_edge_cases_no_nan():
    huge = 1e30
    for kind in ("exponential", "linear"):
        for k in (0.0, 1.0, huge):
            tf = TransferFunction(kind, k)
            for n in (0.0, 1e-30, 1.0, 1e6):
                o = tf.segment_opacity(D, n)
                assert np.isfinite(o).all() and o.min() >= 0 and o.max() <= 1
            lt = tf.log_transmittance(D)
            assert not np.isnan(lt).any() and lt.max() <= 0
    tf = TransferFunction("linear", huge)
    assert tf.segment_opacity(np.float32(0.5), 1.0) == 1
    assert tf.segment_opacity(np.float32(0.0), 1.0) == 0
    assert TransferFunction("exponential", 0.0).segment_opacity(D, 5.0).max() == 0


def _table_tf(k=1.0):
    x = np.linspace(0, 1, 5)
    op = np.array([0.0, 0.1, 0.5, 1.0, 0.2])
    col = np.stack([x, 1 - x, np.full(5, 0.25)], axis=1)
    return TransferFunction("table", k, opacity_table=op, color_table=col)


def test_table_interpolation_against_np_interp():
    tf = _table_tf()
    x = np.linspace(0, 1, 5)
    op = [0.0, 0.1, 0.5, 1.0, 0.2]
    np.testing.assert_allclose(tf.opacity(D), np.interp(DC, x, op), atol=1e-6)
    c = tf.color(D)
    np.testing.assert_allclose(c[:, 0], DC, atol=1e-6)
    np.testing.assert_allclose(c[:, 1], 1 - DC, atol=1e-6)
    np.testing.assert_allclose(c[:, 2], 0.25, atol=1e-7)
    assert not tf.is_grey and "table" in tf.describe()


def test_table_k_scales_absorption():
    a = _table_tf(1.0).opacity(D).astype(np.float64)
    for k in (0.0, 0.5, 2.0, 7.0):
        got = _table_tf(k).opacity(D)
        np.testing.assert_allclose(got, 1 - (1 - a) ** k, atol=2e-6)
        assert np.isfinite(got).all()
    assert _table_tf(0.0).opacity(D).max() == 0


def test_grey_table():
    tf = TransferFunction("table", opacity_table=[0.0, 1.0])
    assert tf.is_grey
    np.testing.assert_allclose(tf.color(D)[:, 1], DC, atol=1e-7)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kind": "gaussian"},
        {"kind": "linear", "k": -1},
        {"kind": "linear", "k": np.inf},
        {"kind": "linear", "k": np.nan},
        {"kind": "linear", "k": 1e40},
        {"kind": "linear", "k": "x"},
        {"kind": "linear", "opacity_table": [0, 1]},
        {"kind": "table"},
        {"kind": "table", "opacity_table": [0.5]},
        {"kind": "table", "opacity_table": [0, 1.5]},
        {"kind": "table", "opacity_table": [0, np.nan]},
        {"kind": "table", "opacity_table": [[0, 1]]},
        {"kind": "table", "opacity_table": [0, 1], "color_table": [[0, 0, 0]] * 3},
        {"kind": "table", "opacity_table": [0, 1], "color_table": [[0, 0]] * 2},
        {"kind": "table", "opacity_table": [0, 1], "color_table": [[0, 0, -1]] * 2},
    ],
)
def test_validation(kwargs):
    with pytest.raises(CvrSettingsError):
        TransferFunction(**kwargs)


ROWS = [[0.0, 0.0, 0.0, 0.0, 0.0], [0.5, 1.0, 0.5, 0.0, 0.25], [1.0, 1.0, 1.0, 1.0, 1.0]]


def test_load_csv_uniform_rows_used_as_is(tmp_path):
    p = tmp_path / "tf.csv"
    p.write_text("# comment\nd,r,g,b,a\n" + "\n".join(",".join(map(str, r)) for r in ROWS))
    tf = load_table(p, k=2.0)
    assert tf.kind == "table" and tf.k == 2.0
    np.testing.assert_array_equal(tf.opacity_table, [0, 0.25, 1])
    np.testing.assert_array_equal(tf.color_table, np.array(ROWS)[:, 1:4].astype(np.float32))


def test_load_csv_reordered_header_and_no_header(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("A,B,G,R,D\n" + "\n".join(",".join(map(str, r[::-1])) for r in ROWS) + "\n\n")
    q = tmp_path / "b.csv"
    q.write_text("\n".join(",".join(map(str, r)) for r in ROWS))
    for path in (p, q):
        np.testing.assert_array_equal(load_table(path).opacity_table, [0, 0.25, 1])


def test_load_nonuniform_resamples(tmp_path):
    rows = [[0.0, 0, 0, 0, 0.0], [0.2, 1, 1, 1, 1.0], [1.0, 0, 0, 0, 0.0]]
    p = tmp_path / "t.json"
    p.write_text(json.dumps(rows))
    tf = load_table(p)
    assert tf.opacity_table.shape == (1024,)
    d = np.linspace(0, 1, 33)
    want = np.interp(d, [0, 0.2, 1], [0, 1, 0])
    np.testing.assert_allclose(tf.opacity(d), want, atol=2e-3)


def test_load_json_variants(tmp_path):
    cols = {"D": [0, 0.5, 1], "R": [0, 1, 1], "G": [0, 0.5, 1], "B": [0, 0, 1], "A": [0, 0.25, 1]}
    recs = [dict(zip("DRGBA", r, strict=True)) for r in ROWS]
    for i, obj in enumerate([cols, recs, ROWS]):
        p = tmp_path / f"t{i}.json"
        p.write_text(json.dumps(obj))
        np.testing.assert_array_equal(load_table(p).opacity_table, [0, 0.25, 1])


@pytest.mark.parametrize(
    "name, text, exc",
    [
        ("t.csv", "", CvrFormatError),
        ("t.csv", "x,y,z\n1,2,3", CvrFormatError),
        ("t.csv", "D,R,G,B,A\n0,0,0,0,abc\n1,1,1,1,1", CvrFormatError),
        ("t.csv", "D,R,G,B,A\n0,0,0,0,0", CvrSettingsError),
        ("t.csv", "D,R,G,B,A\n0,0,0,0,0\n0,1,1,1,1", CvrSettingsError),
        ("t.csv", "D,R,G,B,A\n0.5,0,0,0,0\n0.2,1,1,1,1", CvrSettingsError),
        ("t.csv", "D,R,G,B,A\n0,0,0,0,0\n1.5,1,1,1,1", CvrSettingsError),
        ("t.csv", "D,R,G,B,A\n0,0,0,0,0\n1,1,2,1,1", CvrSettingsError),
        ("t.csv", "D,R,G,B,A\n0,0,0,0,0\n1,1,1,1,nan", CvrSettingsError),
        ("t.json", "{not json", CvrFormatError),
        ("t.json", '{"D": [0, 1]}', CvrFormatError),
        ("t.json", "[[0, 1, 2]]", CvrFormatError),
        ("t.json", '"hello"', CvrFormatError),
        ("t.json", '[{"D": 0}]', CvrFormatError),
        ("t.txt", "", CvrInputError),
    ],
)
def test_load_errors(tmp_path, name, text, exc):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(exc):
        load_table(p)


def test_load_missing_file(tmp_path):
    with pytest.raises(CvrInputError, match="not found"):
        load_table(tmp_path / "nope.csv")


def test_error_message_names_row(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("D,R,G,B,A\n0,0,0,0,0\n0.5,0,0,0,0\n0.5,1,1,1,1\n1,1,1,1,1")
    with pytest.raises(CvrSettingsError, match="row 3"):
        load_table(p)
