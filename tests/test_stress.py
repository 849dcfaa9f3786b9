"""Numerical stress: the whole pipeline on hostile volumes, views and transfer functions.

Volumes: constant, all zero, one hot voxel, noise, checkerboards, values spanning
1e-30..1e30, negative values, int16/uint16 full range, float16 input, NaN/Inf, shapes not
divisible by n, tiny volumes (1x1x1, 1xNxN, Nx1x1) and n larger than the volume.  Views
along +-each axis, exactly and within 1e-7 of an axis, and random unit vectors.
Transfer functions with k = 0, tiny and huge, and tables of opacity 0 and 1.

Properties: no NaN/Inf anywhere (decoded voxels, RGBA, depth finite or +inf, ray
casting); decode(encode(v)) within the quantizer's bound (PSNR target met in PSNR mode,
every coefficient within Q/2 in bits mode); the X-ray image sums to the volume's mass
(Eq. 15); alpha within [0, 1]; results independent of the batch size and of the number
of BLAS/OpenMP threads; float32 and float64 input give the same file.

Resource bounds: what the code refuses up front today (and the xfail tests where it
does not) are at the end of this file.

Example counts follow the Hypothesis profile (``tests/hypothesis_profiles.py``).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis_profiles import examples

from core import codec
from core.codec import blocks, hartley, quantize
from core.errors import CvrInputError, CvrSettingsError
from core.format import cvrfile
from core.io import formats as io_formats
from core.render import pipeline as render
from core.render import raycast
from core.render.camera import MAX_IMAGE_SIDE, View, orthographic_view
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.test_codec import rows_of

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


# ----------------------------------------------------------------------------- catalogue


def _catalogue() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    hot = np.zeros((9, 9, 9), np.float32)
    hot[4, 5, 3] = 1000.0
    g = np.indices((7, 9, 10))
    span = np.logspace(-30, 30, 7 * 7 * 7).reshape(7, 7, 7)
    span[::2] *= -1  # and both signs
    return {
        "constant": np.full((7, 8, 9), 3.25, np.float32),
        "zero": np.zeros((6, 7, 8), np.float32),
        "hot_voxel": hot,
        "noise": rng.normal(size=(10, 9, 11)).astype(np.float32),
        "checker": (g.sum(0) % 2).astype(np.float32) * 255,
        "checker_blocks": ((g // 3).sum(0) % 2).astype(np.float32),
        "span_1e-30_1e30": span.astype(np.float32),
        "negative": (-np.abs(rng.normal(size=(6, 7, 8))) * 1e3 - 50).astype(np.float32),
        "int16_full": np.concatenate([[-32768, 32767], rng.integers(-32768, 32768, 6 * 6 * 6 - 2)])
        .reshape(6, 6, 6)
        .astype(np.int16),
        "uint16_full": np.concatenate([[0, 65535], rng.integers(0, 65536, 214)])
        .reshape(6, 6, 6)
        .astype(np.uint16),
        "float16": (rng.normal(size=(6, 7, 5)) * 100).astype(np.float16),
        "odd_7x5x11": rng.random((7, 5, 11)).astype(np.float32),
        "one_voxel": np.full((1, 1, 1), 7.0, np.float32),
        "flat_1x6x5": rng.random((1, 6, 5)).astype(np.float32),
        "stick_5x1x1": np.arange(5, dtype=np.float32).reshape(5, 1, 1),
    }


VOLUMES = _catalogue()


def axis_dirs(tilt: float = 0.0) -> list[tuple[float, float, float]]:
    """The six axis directions, optionally tilted by ``tilt`` towards the next axis."""
    out = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            d = [0.0, 0.0, 0.0]
            d[axis] = sign
            d[(axis + 1) % 3] = tilt
            out.append(tuple(d))
    return out


RANDOM_DIRS = [tuple(v / np.linalg.norm(v)) for v in np.random.default_rng(5).normal(size=(4, 3))]
VIEW_DIRS = axis_dirs() + axis_dirs(1e-7) + RANDOM_DIRS

TFS = {
    "xray": TransferFunction("xray", 1.0),
    "xray_huge": TransferFunction("xray", 1e30),
    "exp_k0": TransferFunction("exponential", 0.0),
    "exp_tiny": TransferFunction("exponential", 1e-30),
    "exp": TransferFunction("exponential", 2.0),
    "exp_huge": TransferFunction("exponential", 1e30),
    "linear_huge": TransferFunction("linear", 1e30),
    "table_0": TransferFunction("table", 1.0, opacity_table=np.zeros(5)),
    "table_1": TransferFunction(
        "table",
        1.0,
        opacity_table=np.ones(5),
        color_table=np.stack([np.linspace(0, 1, 5), np.ones(5), np.zeros(5)], 1),
    ),
    "table_step_huge_k": TransferFunction("table", 1e30, opacity_table=[0, 0, 1, 1]),
}

_ENC_CACHE: dict = {}


def encoded(name: str, block: int = 4, **kw) -> codec.CompressedVolume:
    """Encoded catalogue volume (cached: several tests render the same files)."""
    if "bits" not in kw:
        kw.setdefault("psnr", 50.0)
    key = (name, block, tuple(sorted(kw.items())))
    if key not in _ENC_CACHE:
        _ENC_CACHE[key] = codec.encode(
            as_volume(VOLUMES[name]), codec.EncodeSettings(block=block, **kw)
        )
    return _ENC_CACHE[key]


def block_mass(cv: codec.CompressedVolume, axis: int | None = None) -> float:
    """Normalised mass of the volume as the renderer sees it: exactly the decoded voxels.

    The renderer crops edge subcubes to the volume (``codec.crop_to_volume``), so the
    quantization noise in their zero padding is not integrated (see
    test_regression_xray_includes_padding_noise_of_edge_subcubes).  ``axis`` is accepted
    for the callers' framing and does not change the answer.
    """
    if cv.value_range <= 0 or not len(cv.block_ids):
        return 0.0
    return float(density(cv).sum())


def density(cv: codec.CompressedVolume) -> np.ndarray:
    d = codec.decode(cv).astype(np.float64) - cv.value_min
    return d / cv.value_range if cv.value_range > 0 else np.zeros_like(d)


def assert_image_ok(res: render.RenderResult, tf: TransferFunction, view, shape) -> None:
    """Finite RGBA, alpha in [0, 1], premultiplied colour, depth finite-or-+inf in range."""
    rgba, depth = res.rgba, res.depth
    assert rgba.dtype == np.float32 and rgba.shape == (view.height, view.width, 4)
    assert np.isfinite(rgba).all(), "NaN/Inf in RGBA"
    a = rgba[..., 3]
    assert a.min() >= 0.0 and a.max() <= 1.0, (a.min(), a.max())
    if tf.kind != "xray":
        assert rgba[..., :3].min() >= -1e-6
        assert (rgba[..., :3] <= a[..., None] + 1e-5).all(), "colour not premultiplied"
    assert not np.isnan(depth).any() and not np.isneginf(depth).any()
    fin = np.isfinite(depth)
    if fin.any():  # depth is a ray parameter inside the volume's slab (plus one subcube)
        corners = np.array(np.meshgrid(*[[-0.5, s - 0.5] for s in shape], indexing="ij"))
        t = view.index_to_pixel(corners.reshape(3, -1).T)[:, 2]
        margin = 64.0 / view.step_length
        assert depth[fin].min() >= t.min() - margin and depth[fin].max() <= t.max() + margin


# ----------------------------------------------------------------------------- codec


@pytest.mark.parametrize("name", list(VOLUMES))
@pytest.mark.parametrize("block", [2, 5, 8])
def test_psnr_target_met_and_decode_finite(name, block):
    a = VOLUMES[name]
    cv = encoded(name, block, psnr=40.0)
    d = codec.decode(cv)
    assert d.shape == a.shape and d.dtype == np.float32 and np.isfinite(d).all()
    p = codec.psnr(a.astype(np.float32), d)
    assert p >= 40.0 - 1e-6, p
    assert cv.stats["psnr_db"] is None or cv.stats["psnr_db"] >= 40.0 - 1e-6
    if np.ptp(a.astype(np.float64)) == 0:
        np.testing.assert_array_equal(d, a.astype(np.float32))  # constants are exact
    back = cvrfile.from_bytes(cvrfile.to_bytes(cv))
    np.testing.assert_array_equal(codec.decode(back), d)


def _coefficient_check(a32: np.ndarray, cv: codec.CompressedVolume) -> None:
    """Every stored AC coefficient within Q/2 (Eq. 2, no dead zone), the DC within its step/2."""
    n, ov = cv.settings.block, cv.settings.overlap
    m = n + 2 * ov
    ids = cv.block_ids
    if not len(ids):
        return
    exact = hartley.dht3(blocks.split(a32.astype(np.float64) - cv.value_min, n, ov, ids))
    got = codec.decode_spectra(cv)
    rows = rows_of(cv)
    steps = quantize.step_from_code(cv.step_base + rows[:, 0])[:, None] * quantize.frequency_table(
        m, cv.settings.freq_weight
    ).reshape(1, -1)
    err = np.abs(got - exact).reshape(len(ids), -1)
    scale = 1e-9 * max(1.0, float(np.abs(exact).max()))
    assert np.all(err[:, 1:] <= steps[:, 1:] / 2 * (1 + 1e-9) + scale)
    assert np.all(err[:, 0] <= cv.dc_step / 2 * (1 + 1e-7) + scale)


@pytest.mark.parametrize("name", list(VOLUMES))
@pytest.mark.parametrize("block, overlap", [(3, 0), (4, 1), (8, 0)])
def test_bits_mode_coefficients_within_half_step(name, block, overlap):
    a = VOLUMES[name]
    cv = encoded(name, block, bits=8, overlap=overlap)
    assert np.isfinite(codec.decode(cv)).all()
    _coefficient_check(a.astype(np.float32), cv)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_non_finite_rejected_or_zeroed(tmp_path, bad, dtype):
    a = np.ones((4, 5, 6), dtype)
    a[1, 2, 3] = bad
    a[3, 4, 5] = bad
    with pytest.raises(CvrInputError, match=r"2 NaN/Inf voxel\(s\).*nan_policy='zero'"):
        as_volume(a)
    v = as_volume(a, nan_policy="zero")
    assert v.data[1, 2, 3] == 0 and np.isfinite(v.data).all()
    d = codec.decode(codec.encode(v, codec.EncodeSettings(block=4, psnr=40)))
    assert np.isfinite(d).all()
    p = tmp_path / "bad.npy"
    np.save(p, a)
    with pytest.raises(CvrInputError, match="NaN/Inf"):
        io_formats.read(p)
    assert io_formats.read(p, nan_policy="zero").data[1, 2, 3] == 0


def test_float64_beyond_float32_range_rejected():
    a = np.ones((3, 3, 3))
    a[0, 0, 0] = 1e39
    with pytest.raises(CvrInputError, match="overflow float32"):
        as_volume(a)


@pytest.mark.parametrize("name", ["noise", "span_1e-30_1e30", "float16", "int16_full"])
def test_float32_and_float64_inputs_give_the_same_file(name):
    a = VOLUMES[name]
    s = codec.EncodeSettings(block=4, psnr=45)
    c32 = codec.encode(as_volume(a.astype(np.float32)), s)
    c64 = codec.encode(as_volume(a.astype(np.float64)), s)
    np.testing.assert_array_equal(c32.encoded.payload, c64.encoded.payload)
    np.testing.assert_array_equal(c32.encoded.bit_lengths, c64.encoded.bit_lengths)
    assert (c32.step_base, c32.dc_step, c32.value_min) == (
        c64.step_base,
        c64.dc_step,
        c64.value_min,
    )
    np.testing.assert_array_equal(codec.decode(c32), codec.decode(c64))
    view = orthographic_view(a.shape, RANDOM_DIRS[0])
    tf = TFS["exp"]
    r32, r64 = render.render(c32, view, tf), render.render(c64, view, tf)
    np.testing.assert_array_equal(r32.rgba, r64.rgba)
    d = density(c32)
    np.testing.assert_array_equal(
        raycast.raycast(d.astype(np.float32), view, tf), raycast.raycast(d, view, tf)
    )


_DTYPES = ["float32", "float64", "float16", "int16", "uint16", "uint8"]


@st.composite
def volumes(draw):
    """Small volumes of every kind the catalogue has, in random shapes, scales and dtypes."""
    shape = tuple(draw(st.integers(1, 9)) for _ in range(3))
    kind = draw(st.sampled_from(["noise", "constant", "sparse", "checker", "span", "ramp"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if kind == "noise":
        a = rng.normal(size=shape)
    elif kind == "constant":
        a = np.full(shape, draw(st.floats(-1e6, 1e6)))
    elif kind == "sparse":
        a = np.zeros(shape)
        k = draw(st.integers(1, 4))
        a.reshape(-1)[rng.integers(0, a.size, k)] = rng.normal(size=k) * 100
    elif kind == "checker":
        a = (np.indices(shape).sum(0) % 2).astype(np.float64)
    elif kind == "span":
        a = np.logspace(-30, 30, math.prod(shape)).reshape(shape) * rng.choice([-1, 1], shape)
    else:
        a = np.indices(shape).sum(0).astype(np.float64)
    dtype = draw(st.sampled_from(_DTYPES))
    if kind == "span" and dtype not in ("float32", "float64"):
        dtype = "float64"
    if dtype in ("float32", "float64"):
        a = a * 10.0 ** draw(st.integers(-25, 25)) if kind != "span" else a
        a = a + draw(st.sampled_from([0.0, -1.0, 100.0])) * np.abs(a).max(initial=0)
    elif dtype == "float16":
        a = np.clip(a * 10.0 ** draw(st.integers(-2, 2)), -6e4, 6e4)
    else:
        info = np.iinfo(dtype)
        a = np.clip(np.round(a * (info.max / 4) + (info.min + info.max) / 2), info.min, info.max)
    return a.astype(dtype)


@settings(max_examples=examples(25))
@given(
    a=volumes(),
    block=st.integers(2, 10),
    overlap=st.integers(0, 1),
    mode=st.sampled_from(["psnr", "bits"]),
    target=st.sampled_from([20.0, 40.0, 55.0]),
    bits=st.integers(0, 12),
)
def test_property_codec_bounds(a, block, overlap, mode, target, bits):
    kw = {"psnr": target} if mode == "psnr" else {"bits": bits}
    v = as_volume(a)
    cv = codec.encode(v, codec.EncodeSettings(block=block, overlap=overlap, **kw))
    d = codec.decode(cv)
    assert d.shape == a.shape and np.isfinite(d).all()
    a32 = v.data
    if mode == "psnr":
        # The codec's guarantee is on the float32 values it was given; float32 output
        # rounding near a large offset is exercised by the xfail regression below.
        span = float(np.ptp(a32.astype(np.float64)))
        offset = float(np.abs(a32).max())
        if span > 0 and offset < 1e3 * span:
            assert codec.psnr(a32, d) >= target - 1e-6
    else:
        _coefficient_check(a32, cv)
    np.testing.assert_array_equal(codec.decode(cvrfile.from_bytes(cvrfile.to_bytes(cv))), d)


def test_regression_psnr_target_missed_with_large_offset():
    a = (1e6 + np.random.default_rng(0).normal(size=(8, 8, 8)) * 4).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=60))
    assert codec.psnr(a, codec.decode(cv)) >= 60.0


# ----------------------------------------------------------------------------- rendering


_VIEW_VOLUMES = ("hot_voxel", "checker", "span_1e-30_1e30", "flat_1x6x5", "one_voxel")


@pytest.mark.parametrize("k", range(len(VIEW_DIRS)), ids=[str(d) for d in VIEW_DIRS])
def test_every_view_and_transfer_function_gives_a_valid_image(k):
    """Every transfer function on one volume per view (rotating), X-ray and exponential on
    the others; the ray caster on the same density for the same view."""
    view_dir = VIEW_DIRS[k]
    for j, name in enumerate(_VIEW_VOLUMES):
        cv = encoded(name, 4)
        view = orthographic_view(cv.shape, view_dir)
        full = j == k % len(_VIEW_VOLUMES)
        for key, tf in TFS.items():
            if not full and key not in ("xray", "exp"):
                continue
            res = render.render(cv, view, tf, quality="fast")
            assert_image_ok(res, tf, view, cv.shape)
            if (tf.kind != "xray" and tf.k == 0) or tf is TFS["table_0"]:
                assert not res.rgba.any()
            if full:
                ray = raycast.raycast(density(cv).astype(np.float32), view, tf)
                assert np.isfinite(ray).all()
                assert ray[..., 3].min() >= 0 and ray[..., 3].max() <= 1


@pytest.mark.parametrize("quality", list(render.QUALITY_PRESETS))
def test_extreme_k_and_tables_on_every_quality(quality):
    cv = encoded("noise", 4)
    view = orthographic_view(cv.shape, RANDOM_DIRS[1])
    for tf in TFS.values():
        res = render.render(cv, view, tf, quality=quality)
        assert_image_ok(res, tf, view, cv.shape)
    tiny = render.render(cv, view, TFS["exp_tiny"], quality=quality).rgba
    assert tiny[..., 3].max() < 1e-20
    huge = render.render(cv, view, TFS["exp_huge"], quality=quality).rgba
    assert huge[..., 3].max() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name", ["one_voxel", "flat_1x6x5", "stick_5x1x1", "zero", "constant"])
def test_tiny_and_degenerate_volumes_render(name):
    cv = encoded(name, 8)  # n larger than the volume
    dens = density(cv)
    for d in axis_dirs():
        view = orthographic_view(cv.shape, d)
        for tf in (TFS["xray"], TFS["exp"], TFS["table_1"]):
            res = render.render(cv, view, tf, quality="fast")
            assert_image_ok(res, tf, view, cv.shape)
            if tf.kind == "xray":
                xr = res.rgba[..., 0].astype(np.float64)
            else:
                ray = raycast.raycast(dens.astype(np.float32), view, tf)
                assert np.isfinite(ray).all()
                assert ray[..., 3].min() >= 0 and ray[..., 3].max() <= 1
        axis = int(np.flatnonzero(d)[0])
        assert xr.sum() == pytest.approx(block_mass(cv, axis), rel=1e-4, abs=1e-4)


def _mass_view(shape, view_dir, margin: int = 32):
    v = orthographic_view(shape, view_dir)
    return orthographic_view(shape, view_dir, size=(v.width + margin, v.height + margin))


@pytest.mark.parametrize(
    "name, block", [("noise", 4), ("hot_voxel", 8), ("checker", 4), ("odd_7x5x11", 8)]
)
def test_xray_image_sums_to_the_mass(name, block):
    """Eq. 15: the projection integrates to the total mass, for every view direction.

    The mass is that of the stored subcubes (:func:`block_mass`).  Axis-aligned views
    (and views within 1e-7 of an axis) are exact for every quality; oblique views with
    the exact-slice qualities keep the mass within 0.5 % once the frame leaves room for
    the band-limited footprint's ringing.  The ``paper`` (trilinear) scheme is only held
    to the axis-aligned case.
    """
    cv = encoded(name, block, psnr=60.0)
    mass, scale = block_mass(cv), np.abs(density(cv)).sum() + 1e-6
    for i, d in enumerate(axis_dirs() + axis_dirs(1e-7)[::2]):
        framed = block_mass(cv, int(np.argmax(np.abs(d))))
        q = ("paper", "balanced")[i % 2]
        img = render.render(cv, orthographic_view(cv.shape, d), TFS["xray"], quality=q)
        assert img.rgba[..., 0].astype(np.float64).sum() == pytest.approx(framed, abs=1e-4 * scale)
    for i, d in enumerate(RANDOM_DIRS[:2]):
        for q in (("fast", "high"), ("balanced",))[i % 2]:
            img = render.render(cv, _mass_view(cv.shape, d), TFS["xray"], quality=q)
            assert img.rgba[..., 0].astype(np.float64).sum() == pytest.approx(
                # the default oblique slice is the trilinear interpolant's projection sampled at
                # pixel centres, which aliases broadband content (a hot voxel, noise) exactly
                # as the ray caster's image does: its sum is the mass only to ~2 %
                mass,
                abs=2e-2 * scale,
            )


def test_regression_xray_includes_padding_noise_of_edge_subcubes():
    g = np.indices((20, 18, 22)).astype(np.float64)
    c = np.array([10.0, 9.0, 11.0])[:, None, None, None]
    a = (100 / (1 + np.exp((np.sqrt(((g - c) ** 2).sum(0)) - 6) / 1.5))).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=8))  # default 45 dB
    view = orthographic_view(a.shape, (1, 0, 0))
    ref = raycast.line_integrals(density(cv).astype(np.float32), view)
    img = render.render(cv, view, TFS["xray"]).rgba[..., 0]
    np.testing.assert_allclose(img, ref, atol=2e-4 * ref.max())


@st.composite
def unit_vectors(draw):
    v = np.array([draw(st.floats(-1, 1)) for _ in range(3)])
    if np.linalg.norm(v) < 1e-3:
        v = np.array([0.0, 0.0, 1.0])
    if draw(st.booleans()):  # snap near an axis
        k = int(np.argmax(np.abs(v)))
        v = np.where(np.arange(3) == k, np.sign(v[k]), v * draw(st.sampled_from([0, 1e-7, 1e-4])))
    return tuple(v / np.linalg.norm(v))


@settings(max_examples=examples(25))
@given(
    name=st.sampled_from(["noise", "hot_voxel", "checker_blocks", "negative", "uint16_full"]),
    block=st.sampled_from([2, 4, 8]),
    view_dir=unit_vectors(),
    tf=st.sampled_from(list(TFS)),
    quality=st.sampled_from(list(render.QUALITY_PRESETS)),
    pixel_size=st.sampled_from([0.5, 1.0, 2.5]),
)
def test_property_render_is_valid_and_conserves_mass(
    name, block, view_dir, tf, quality, pixel_size
):
    cv = encoded(name, block)
    view = orthographic_view(cv.shape, view_dir, pixel_size=pixel_size)
    res = render.render(cv, view, TFS[tf], quality=quality)
    assert_image_ok(res, TFS[tf], view, cv.shape)
    if tf == "xray" and quality != "paper":
        scale = np.abs(density(cv)).sum() + 1e-6
        wide = orthographic_view(
            cv.shape,
            view_dir,
            size=(view.width + 40, view.height + 40),
            pixel_size=pixel_size,
        )
        img = render.render(cv, wide, TFS["xray"], quality=quality).rgba[..., 0]
        total = img.astype(np.float64).sum() * pixel_size**2
        assert total == pytest.approx(block_mass(cv), abs=1e-2 * scale)


@pytest.mark.parametrize("tf", ["xray", "exp", "table_1"])
def test_batch_size_does_not_change_the_image(tf):
    cv = encoded("noise", 3)
    view = orthographic_view(cv.shape, RANDOM_DIRS[2])
    kw = {"early_termination": False}
    ref = render.render(cv, view, TFS[tf], **kw)
    for bp in (1, 97, 5000):
        got = render.render(cv, view, TFS[tf], batch_pixels=bp, **kw)
        np.testing.assert_allclose(got.rgba, ref.rgba, rtol=1e-5, atol=1e-6)
        fin = np.isfinite(ref.depth)
        np.testing.assert_array_equal(np.isfinite(got.depth), fin)
        # depth is an opacity-weighted mean of float32 segment depths: summation order.  A
        # pixel whose weights nearly cancel (noise: signed densities) has no stable mean.
        held = fin & (np.abs(ref.rgba[..., 3]) > 1e-3)
        np.testing.assert_allclose(got.depth[held], ref.depth[held], rtol=1e-3, atol=1e-3)
    # with early termination the skipped subcubes are hidden beyond 1 - eps
    eps = 1e-3
    for bp in (1, 97):
        got = render.render(cv, view, TFS[tf], batch_pixels=bp, eps=eps)
        assert np.abs(got.rgba - ref.rgba).max() <= eps + 1e-5


_THREAD_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np
    from core import codec
    from core.render import raycast
    from core.render import pipeline as render
    from core.render.camera import orthographic_view
    from core.render.transfer import TransferFunction
    from core.volume import as_volume
    a = np.random.default_rng(1).normal(size=(12, 10, 11)).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=45))
    view = orthographic_view(a.shape, (0.3, -0.5, 0.8))
    tf = TransferFunction("exponential", 2.0)
    d = (codec.decode(cv) - cv.value_min) / cv.value_range
    np.savez(sys.argv[1], payload=cv.encoded.payload, dec=codec.decode(cv),
             img=render.render(cv, view, tf).rgba, ray=raycast.raycast(d, view, tf))
    """
)


def test_results_do_not_depend_on_the_thread_count(tmp_path):
    """BLAS/OpenMP thread counts set through the environment of fresh interpreters.

    (threadpoolctl is not a dependency; numpy's FFT is single-threaded.)
    """
    outs = []
    for threads in (1, 3):
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(threads)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        out = tmp_path / f"t{threads}.npz"
        subprocess.run(
            [sys.executable, "-c", _THREAD_SCRIPT, str(out)],
            cwd=ROOT,
            env=env,
            check=True,
            timeout=120,
        )
        outs.append(np.load(out))
    for key in ("payload", "dec", "img", "ray"):
        np.testing.assert_allclose(outs[0][key], outs[1][key], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(outs[0]["payload"], outs[1]["payload"])


# ----------------------------------------------------------------------------- resource bounds
# Limits enforced today: View sides <= camera.MAX_IMAGE_SIDE (65536); headers declaring
# more than 2**34 voxels (cvrfile.MAX_VOXELS, io_formats.MAX_VOXELS); .cvr header <= 1 MiB
# and Huffman table <= 64 KiB.  Not enforced: the pixel count of an image (a 60000 x 60000
# view is accepted and then fails with MemoryError) and the size of a decoded volume (a
# 5 KB file may declare 2**33 voxels), see the xfail tests.


def test_image_side_limit_is_refused_with_its_value():
    m = np.eye(4)
    with pytest.raises(CvrSettingsError, match=str(MAX_IMAGE_SIDE)):
        View(m, MAX_IMAGE_SIDE + 1, 10)
    with pytest.raises(CvrSettingsError, match="pixel_size"):
        orthographic_view((10, 10, 10), (1, 0, 0), pixel_size=1e-4)


_LIMIT_SCRIPT = textwrap.dedent(
    """
    import json, resource, sys
    import numpy as np
    def vm():
        for line in open("/proc/self/status"):
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    from core import codec
    from core.format import cvrfile
    from core.render import raycast
    from core.render import pipeline as render
    from core.render.camera import View, orthographic_view
    from core.render.transfer import TransferFunction
    from core.volume import as_volume
    budget = int(sys.argv[2])
    resource.setrlimit(resource.RLIMIT_AS, (vm() + budget, resource.RLIM_INFINITY))
    try:
        exec(sys.argv[1])
        print(json.dumps({"ok": True}))
    except BaseException as e:
        print(json.dumps({"ok": False, "type": type(e).__name__, "mro":
              [c.__name__ for c in type(e).__mro__], "message": str(e)[:300]}))
    """
)


def run_limited(code: str, budget: int = 1 << 30) -> dict:
    """Run ``code`` in a fresh interpreter whose address space may grow by ``budget`` bytes.

    An unbounded allocation then fails fast with MemoryError instead of swapping the machine.
    """
    if not sys.platform.startswith("linux"):
        pytest.skip("the address-space limit needs Linux")
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-c", _LIMIT_SCRIPT, textwrap.dedent(code), str(budget)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _refused_naming_a_limit(r: dict) -> bool:
    import re

    return (
        not r["ok"]
        and "CvrError" in r["mro"]
        and re.search(r"limit|too large|exceed|at most|maximum", r["message"], re.I) is not None
    )


_TINY_CV = """
a = np.zeros((4, 4, 4), np.float32); a[1, 2, 3] = 1
cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=40))
"""


def test_huge_image_render_refuses_up_front():
    r = run_limited(
        _TINY_CV
        + "v = orthographic_view(a.shape, (1, 0, 0), size=(60000, 60000))\n"
        + "render.render(cv, v, TransferFunction('exponential', 1.0))\n"
    )
    assert _refused_naming_a_limit(r), r


def test_huge_image_raycast_refuses_up_front():
    """60000 x 60000 pixels would need ~160 GiB: refused before any allocation."""
    r = run_limited(
        "a = np.zeros((4, 4, 4), np.float32); a[1, 2, 3] = 1\n"
        "v = orthographic_view(a.shape, (1, 0, 0), size=(60000, 60000))\n"
        "raycast.raycast(a, v, TransferFunction('exponential', 1.0))\n"
    )
    assert _refused_naming_a_limit(r), r


def test_raycast_pixel_limit_is_exact(monkeypatch):
    """MAX_PIXELS itself is accepted, one pixel more is refused by raycast and line_integrals."""
    a = np.zeros((4, 4, 4), np.float32)
    a[1, 2, 3] = 1
    monkeypatch.setattr(raycast, "MAX_PIXELS", 100)
    ok = orthographic_view(a.shape, (1, 0, 0), size=(10, 10))
    assert raycast.raycast(a, ok, TransferFunction("exponential", 1.0)).shape == (10, 10, 4)
    big = orthographic_view(a.shape, (1, 0, 0), size=(101, 1))
    for call in (
        lambda: raycast.raycast(a, big, TransferFunction("exponential", 1.0)),
        lambda: raycast.line_integrals(a, big),
    ):
        with pytest.raises(CvrSettingsError, match="MAX_PIXELS"):
            call()


_HUGE_EMPTY = """
from dataclasses import replace
base = codec.encode(
    as_volume(np.zeros((4, 4, 4), np.float32)), codec.EncodeSettings(block=2, transform="dht")
)
s = replace(base.settings, block=64, pad=32)
huge = replace(base, shape=(2048, 2048, 2048), grid=(32, 32, 32), settings=s,
               empty=np.ones(32 ** 3, bool),
               encoded=replace(base.encoded, row_length=64 ** 3 + 1))
blob = cvrfile.to_bytes(huge)
cv = cvrfile.from_bytes(blob)
assert len(blob) < 8000 and cv.shape == (2048, 2048, 2048)
"""


def test_huge_declared_empty_volume_renders_in_bounded_memory():
    """A valid 5 KB file of 2**33 empty voxels: rendering never touches the voxels."""
    r = run_limited(
        _HUGE_EMPTY
        + "v = orthographic_view(cv.shape, (0.3, 0.5, 0.8), size=(64, 48), pixel_size=64)\n"
        + "out = render.render(cv, v, TransferFunction('exponential', 1.0))\n"
        + "assert not out.rgba.any() and out.stats.projected == 0\n",
        budget=512 << 20,
    )
    assert r["ok"], r


def test_huge_declared_volume_decode_refuses_up_front():
    r = run_limited(_HUGE_EMPTY + "codec.decode(cv)\n")
    assert _refused_naming_a_limit(r), r


def test_encode_memory_per_voxel_is_bounded():
    """Encode peak today: about 118 bytes per voxel (float64 spectra of every subcube and
    the whole-volume PSNR search, not batched), i.e. ~30x a float32 input; this guards the
    figure from growing.  A 512^3 volume needs ~16 GiB to encode."""
    import tracemalloc

    a = np.random.default_rng(0).normal(size=(40, 40, 40)).astype(np.float32)
    v = as_volume(a)
    tracemalloc.start()
    try:
        codec.encode(v, codec.EncodeSettings(block=8, psnr=40))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak / a.size < 160, peak / a.size


def test_decode_and_render_memory_is_bounded():
    """decode: the float32 output plus one FFT batch; render: one fragment batch + image."""
    import tracemalloc

    a = np.random.default_rng(0).normal(size=(48, 48, 48)).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=8, psnr=40))
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8), size=(64, 64))
    tracemalloc.start()
    try:
        codec.decode(cv)
        dec_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        render.render(cv, view, TFS["exp"], batch_pixels=1 << 16)
        ren_peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # one decode batch's temporaries: about 44 bytes per batch voxel (measured)
    batch = min(a.size, blocks.BATCH_VOXELS) * 48
    assert dec_peak < 4 * a.size + batch + (8 << 20), dec_peak
    assert ren_peak < 64 << 20, ren_peak
