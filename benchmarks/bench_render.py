"""Render accuracy and speed: the paper's Tables 3 and 4, run time against error, skips.

Run from the repository root::

    PYTHONPATH=. .venv/bin/python -m benchmarks.bench_render [--quick]
        [--part table3|table4|analysis|speed|skips|layers|fvr|inside|threads|peers|all]
        [--out results/render] [--report-only]

Parts (their tables: ``results/render/report.md``; the design notes they measure:
``docs/rendering.md``):

``table3``
    MSE between the Fourier X-ray projection (``render`` with ``TransferFunction("xray")``)
    and the spatial line integrals (``core.render.raycast.line_integrals``) of the *decoded*
    volume (codec error excluded; also against the original volume), for n = 4..32,
    the paper's view angles and a few oblique directions, quality ``paper``
    (trilinear frequency interpolation) and ``balanced`` (exact slice).  A whole-volume
    slice (one 64^3 subcube) shows the model floor of the band-limited projection.
``table4``
    MSE between voxel ray casting and subcube compositing, exponential and linear
    opacity with k = 1 on normalised density: (a) the spatial macro-voxel reference
    (:mod:`tests.macrovoxel_reference`, the paper's method) and (b) ``render``.
``analysis``
    Where (b) differs from (a): the same compositing fed with per-subcube sums from
    different models (spatial own-voxel attribution; the renderer's Fourier fragments
    with other path-length rules; other window margins), and the pixel-size check.
``speed``
    Render time (median of 3 after a warm-up) and MSE against ray casting for
    n in {4, 8, 16} x quality in {paper, fast, balanced, high}, next to the ray caster's
    time in the same run; a 256x256x128 CT-like volume at 512x512 with the defaults;
    peak memory (tracemalloc) against the raw volume size.
``skips``
    On/off speed-ups of ``skip_empty``, ``skip_offscreen`` and ``early_termination``.
``fvr``
    X-ray time against error: CVR, whole-volume Fourier volume rendering
    (:mod:`tests.fvr`) and the spatial line integrals, in one run.
``threads``
    Wall and CPU seconds of ``render`` at 1 and 2 (and more, where the machine has them)
    worker threads on bonsai at 512^2, interleaved, and the largest image difference.
``peers``
    Against VTK's CPU ray caster (``vtkFixedPointVolumeRayCastMapper``, offscreen) on
    bonsai and mni152_t1 at 0.5/1/2/4 voxels per pixel and 512^2, orthographic and pinhole:
    time, CPU seconds, peak memory and MSE against a supersampled ray cast of the original
    volume, for VTK, CVR fast/balanced/high, decode + ray casting and the ray caster
    alone.  Writes its own ``peers.md``, ``peers.json`` and ``peers.png`` (see
    :func:`peers`).
``layers``
    The measurements behind layer compositing's settings (:mod:`core.render.shear_warp`), on small
    synthetic volumes: layer thickness against per-subcube macro-voxels (dense blobs),
    base spacing against hard edges and against a hot voxel's X-ray sum, and a skewed,
    anisotropic view.
``inside``
    Pinhole eyes inside the volume and next to it (:mod:`core.render.perspective_split`): the
    near box ray cast from the subcubes around the eye, depth zones of layers beyond,
    against one base plane and against decode + ray casting.

``--report-only`` rebuilds the report and plots from the stored JSON of that part.

Views "< a b c >" of the paper are read as rotations by a*pi, b*pi, c*pi about the
x, y and z axes (applied in that order, ``R = Rz Ry Rx``) of the camera that looks
along +z with +y up; x, y, z are the file axes, i.e. index axes 2, 1, 0.  With that
reading the two columns the paper calls orthonormal are axis-aligned views.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import json
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from benchmarks.common import (
    ROOT,
    blob_phantom,
    framing_camera,
    git_state,
    interleaved,
    load_shared,
    look_at,
    machine_info,
    machine_md,
    md_table,
    results_dir,
    skewed_view,
    write_json,
)
from core import codec
from core.codec import blocks
from core.render import fourier_projection, perspective_split, raycast
from core.render import pipeline as render_mod
from core.render.camera import View, orthographic_view
from core.render.layers import LayerSettings
from core.render.perspective import PerspectiveView
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.macrovoxel_reference import composite_segments, macrovoxel_render, segment_table

PRESETS = render_mod.QUALITY_PRESETS  # benchmarks vary them with dataclasses.replace

PSNR = 45.0  # codec target for every encode here (the default)
SMALL_BATCH = 1 << 18  # window pixels per batch for the early-termination comparison

# --------------------------------------------------------------------------- paper figures

PAPER_ANGLES = {
    "<0 0 0>": (0.0, 0.0, 0.0),
    "<0.5 0 1>": (0.5, 0.0, 1.0),
    "<0.25 0.25 0.25>": (0.25, 0.25, 0.25),
    "<0.48 0.1 0.95>": (0.48, 0.1, 0.95),
}
OBLIQUE = {"(1,1,1)": (1.0, 1.0, 1.0), "(0.3,0.5,0.81)": (0.3, 0.5, 0.81)}
PAPER_T3 = {  # Table 3: <0 0 0>, <0.5 0 1>, <0.25 0.25 0.25>, <0.48 0.1 0.95>
    4: (0.0, 0.153, 25.543, 35.980),
    8: (0.529, 1.536, 15.990, 23.536),
    16: (0.433, 1.026, 9.980, 18.336),
    32: (0.301, 1.006, 4.670, 10.312),
    64: (0.149, 0.217, 3.252, 3.513),
}
PAPER_T4 = {  # Table 4: exp <0.5 0 1>, exp <0.48 0.1 0.95>, lin <0.5 0 1>, lin <0.48 0.1 0.95>
    2: (3.115, 5.339, 4.935, 8.377),
    4: (7.0699, 8.001, 9.129, 10.560),
    8: (10.870, 12.698, 12.699, 14.958),
    16: (16.775, 17.314, 18.397, 19.402),
    32: (25.781, 26.089, 27.778, 28.321),
    64: (32.750, 37.336, 34.579, 39.601),
}
T4_GOAL = PAPER_T4[4][0]  # 7.07: the paper's n = 4 exponential figure


def _rot(axis: int, th: float) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i] = m[j, j] = c
    m[i, j], m[j, i] = -s, s
    return m


def paper_direction(a: float, b: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    """View direction and up (index order) of the paper's ``< a b c >`` (multiples of pi)."""
    r = _rot(2, c * np.pi) @ _rot(1, b * np.pi) @ _rot(0, a * np.pi)
    v = r @ np.array([0.0, 0.0, 1.0])
    u = r @ np.array([0.0, 1.0, 0.0])
    v[np.abs(v) < 1e-12] = 0.0
    u[np.abs(u) < 1e-12] = 0.0
    return v[::-1].copy(), u[::-1].copy()


def make_view(shape, name: str, pixel_size: float = 1.0, size=None):
    if name in PAPER_ANGLES:
        v, u = paper_direction(*PAPER_ANGLES[name])
        return orthographic_view(shape, v, up=u, pixel_size=pixel_size, size=size)
    return orthographic_view(shape, OBLIQUE[name], pixel_size=pixel_size, size=size)


# --------------------------------------------------------------------------- helpers


def load(name: str) -> np.ndarray:
    a = load_shared(name)
    if a is None:
        raise SystemExit(f"sample volume {name!r} not found (set CVR_SHARED_DATA)")
    return np.asarray(a, dtype=np.float32)


def encode(arr: np.ndarray, n: int):
    cv = codec.encode(as_volume(arr), codec.EncodeSettings(block=n, psnr=PSNR))
    return cv


def density(cv, arr: np.ndarray | None = None) -> np.ndarray:
    """Normalised density of the decoded volume (or of ``arr`` with the codec's range)."""
    x = codec.decode(cv) if arr is None else arr
    r = cv.value_range if cv.value_range > 0 else 1.0
    return ((x - np.float32(cv.value_min)) / np.float32(r)).astype(np.float32)


def mse_refmax(img: np.ndarray, ref: np.ndarray) -> float:
    """MSE with both images scaled to 0..255 by the reference image's maximum (Table 3)."""
    s = 255.0 / max(float(ref.max()), 1e-30)
    return float(np.mean((s * (img.astype(np.float64) - ref)) ** 2))


def mse255(img: np.ndarray, ref: np.ndarray) -> float:
    """MSE of colours in [0, 1] scaled by 255 (Table 4's primary normalisation)."""
    return float(np.mean((255.0 * (img.astype(np.float64) - ref)) ** 2))


def log(msg: str) -> None:
    print(msg, flush=True)


def ct_like(shape=(128, 256, 256)) -> np.ndarray:
    """headsq_ct resampled (trilinear) to ``shape`` (index order): a CT-like test volume."""
    from scipy import ndimage

    a = load("headsq_ct")
    return ndimage.zoom(a, [s / t for s, t in zip(shape, a.shape, strict=True)], order=1)


def large_ct(quick: bool) -> tuple[tuple[int, int, int], int, np.ndarray, int]:
    """The speed parts' volume and image: headsq_ct resampled to 128x256x256 at 512^2 with 3
    timed runs (quick mode: 32x64x64 at 128^2, one run).  Returns ``(shape, side, array,
    reps)``."""
    shape = (32, 64, 64) if quick else (128, 256, 256)
    return shape, (128 if quick else 512), ct_like(shape), (1 if quick else 3)


def head(quick: bool) -> np.ndarray:
    """headsq_ct, or in quick mode its 32^3 centre crop (a fast smoke test of the code)."""
    a = load("headsq_ct")
    return crop_cube(a, 32) if quick else a


def crop_cube(a: np.ndarray, side: int = 64) -> np.ndarray:
    """Centre crop / zero pad to side^3 (for the whole-volume slice)."""
    out = np.zeros((side,) * 3, np.float32)
    src, dst = [], []
    for s in a.shape:
        if s >= side:
            o = (s - side) // 2
            src.append(slice(o, o + side))
            dst.append(slice(0, side))
        else:
            o = (side - s) // 2
            src.append(slice(0, s))
            dst.append(slice(o, o + s))
    out[tuple(dst)] = a[tuple(src)]
    return out


# --------------------------------------------------------------------------- Table 3


def table3(quick: bool) -> dict:
    vols = ["headsq_ct"] if quick else ["headsq_ct", "neghip"]
    ns = [4] if quick else [4, 8, 16, 32]
    views = ["<0.48 0.1 0.95>"] if quick else list(PAPER_ANGLES) + list(OBLIQUE)
    quals = ["paper", "balanced"]
    xray = TransferFunction("xray")
    rows = []
    for vname in vols:
        arr = load(vname)
        for n in ns:
            cv = encode(arr, n)
            D, D0 = density(cv), density(cv, arr)
            for view_name in views:
                v = make_view(arr.shape, view_name)
                ref, ref0 = raycast.line_integrals(D, v), raycast.line_integrals(D0, v)
                row = {"volume": vname, "n": n, "view": view_name}
                for q in quals:
                    img = render_mod.render(cv, v, xray, quality=q).rgba[..., 0]
                    row[q] = mse_refmax(img, ref)
                    row[q + "_vs_original"] = mse_refmax(img, ref0)
                rows.append(row)
                log(
                    f"table3 {vname} n={n} {view_name}: paper {row['paper']:.3f} "
                    f"balanced {row['balanced']:.3f}"
                )
    return {"rows": rows, "floor": _table3_floor(quick), "padding": _table3_padding(quick)}


def _table3_padding(quick: bool) -> list:
    """The paper (trilinear) scheme with more zero padding Z than the default n/2."""
    arr = head(quick)
    ns = [4] if quick else [4, 8, 16]
    views = ["<0.48 0.1 0.95>"] if quick else ["<0.25 0.25 0.25>", "<0.48 0.1 0.95>"]
    mults = [1] if quick else [1, 2]
    xray = TransferFunction("xray")
    rows = []
    for n in ns:
        cv = encode(arr, n)
        D = density(cv)
        for view_name in views:
            v = make_view(arr.shape, view_name)
            ref = raycast.line_integrals(D, v)
            row = {"n": n, "view": view_name}
            t0 = time.perf_counter()
            r = render_mod.render(cv, v, xray, quality="paper")
            row["Z=n/2 (default)"] = (mse_refmax(r.rgba[..., 0], ref), time.perf_counter() - t0)
            for mult in mults:
                padded = dataclasses.replace(PRESETS["paper"], subcube_margin=int(mult * n))
                t0 = time.perf_counter()
                r = render_mod.render(cv, v, xray, quality=padded)
                row[f"Z={mult}n"] = (mse_refmax(r.rgba[..., 0], ref), time.perf_counter() - t0)
            rows.append(row)
            log(
                f"padding n={n} {view_name}: "
                + ", ".join(f"{k} {x[0]:.2f}" for k, x in row.items() if isinstance(x, tuple))
            )
    return rows


def _table3_floor(quick: bool) -> dict:
    """One subcube = the whole (cropped) volume: the band-limited vs trilinear model floor.

    A 32^3 centre crop (not 64^3: the exact slice of one 64^3 subcube costs minutes, see
    the report) encoded with n = 4..32; n = 32 is a single subcube.
    """
    side = 16 if quick else 32
    arr = crop_cube(load("headsq_ct"), side)
    views = (
        ["(0.3,0.5,0.81)"]
        if quick
        else ["<0.25 0.25 0.25>", "<0.48 0.1 0.95>", "(1,1,1)", "(0.3,0.5,0.81)"]
    )
    ns = [4, 16] if quick else [4, 8, 16, 32]
    xray = TransferFunction("xray")
    rows = []
    for n in ns:
        cv = encode(arr, n)
        D = density(cv)
        for view_name in views:
            v = make_view(arr.shape, view_name)
            ref = raycast.line_integrals(D, v)
            row = {"n": n, "view": view_name}
            for q in ("paper", "balanced", "high"):
                row[q] = mse_refmax(render_mod.render(cv, v, xray, quality=q).rgba[..., 0], ref)
            if n == ns[0]:
                fine = raycast.line_integrals(D, v, step=0.25)
                row["ref_step1_vs_step0.25"] = mse_refmax(ref, fine)
            rows.append(row)
            log(f"floor n={n} {view_name}: balanced {row['balanced']:.3f} paper {row['paper']:.3f}")
    return {"volume": f"headsq_ct centre-cropped to {side}^3", "side": side, "rows": rows}


# --------------------------------------------------------------------------- Table 4


def table4(quick: bool) -> dict:
    arr = head(quick)
    ns = [4] if quick else [2, 4, 8, 16, 32]
    views = ["<0.48 0.1 0.95>"] if quick else ["<0.5 0 1>", "<0.48 0.1 0.95>", "(0.3,0.5,0.81)"]
    rows = []
    for n in ns:
        cv = encode(arr, n)
        D = density(cv)
        for view_name in views:
            v = make_view(arr.shape, view_name)
            for kind in ("exponential",) if quick else ("exponential", "linear"):
                tf = TransferFunction(kind, 1.0)
                truth = raycast.raycast(D, v, tf, early_exit=0.0)[..., 0]
                ref = macrovoxel_render(D, v, tf, n)[..., 0]
                sl = min(PRESETS["balanced"].slabs_for(n), n)
                ref_sl = macrovoxel_render(D, v, tf, n, slabs=sl)[..., 0]
                row = {
                    "n": n,
                    "view": view_name,
                    "tf": kind,
                    "spatial": mse255(ref, truth),
                    "spatial_refmax": mse_refmax(ref, truth),
                    "balanced_slabs": sl,
                    "spatial_slabs": mse255(ref_sl, truth),
                }
                for q in ("paper", "balanced"):
                    img = render_mod.render(cv, v, tf, quality=q).rgba[..., 0]
                    row[q] = mse255(img, truth)
                    row[q + "_refmax"] = mse_refmax(img, truth)
                row["truth_max"] = float(truth.max())
                rows.append(row)
                log(
                    f"table4 n={n} {view_name} {kind}: spatial {row['spatial']:.2f} "
                    f"balanced {row['balanced']:.2f} paper {row['paper']:.2f}"
                )
    return {"rows": rows}


# --------------------------------------------------------------------------- analysis


@contextlib.contextmanager
def capture_projections():
    """Record every ``fourier_projection.project_blocks`` call made by ``render``."""
    rec = []
    orig = fourier_projection.project_blocks

    def wrapped(plan, spectra, local_origins, *args, **kwargs):
        out = orig(plan, spectra, local_origins, *args, **kwargs)
        rec.append((plan, np.array(local_origins), out))
        return out

    fourier_projection.project_blocks = wrapped
    try:
        yield rec
    finally:
        fourier_projection.project_blocks = orig


def _ray_box(view, pix: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Geometric length of each pixel's ray inside boxes lo..hi (index space)."""
    r, c = np.divmod(pix, view.width)
    M = view.pixel_to_index
    o = (c + 0.5)[:, None] * M[:3, 0] + (r + 0.5)[:, None] * M[:3, 1] + M[:3, 3]
    d = M[:3, 2]
    t_in = np.full(len(o), -np.inf)
    t_out = np.full(len(o), np.inf)
    for a in range(3):
        if abs(d[a]) < 1e-12:
            ins = (o[:, a] >= lo[:, a]) & (o[:, a] < hi[:, a])
            t_in = np.where(ins, t_in, np.inf)
            continue
        t1 = (lo[:, a] - o[:, a]) / d[a]
        t2 = (hi[:, a] - o[:, a]) / d[a]
        t_in = np.maximum(t_in, np.minimum(t1, t2))
        t_out = np.minimum(t_out, np.maximum(t1, t2))
    return np.maximum(t_out - t_in, 0.0) * np.linalg.norm(d)


def quality_slabs(q: str) -> int:
    """Depth slabs per subcube of a render quality (per-subcube compositing)."""
    return int(PRESETS[q].subcube_slabs)


def fourier_fragments(cv, view, rec) -> dict:
    """Every (pixel, subcube, depth slab) window sample of the recorded projections.

    ``sum`` (Fourier projection sum), ``cov`` (projected indicator), ``glen`` (geometric
    length of the ray in the slab's box clipped to the volume box), ``depth`` (subcube
    centre along the view, plus a tiny offset per slab keeping the plan's front-to-back
    slab order), ``block``, ``slab`` (index order along the slab axis).
    """
    n, ov = cv.settings.block, cv.settings.overlap
    H, W = view.height, view.width
    out = {k: [] for k in ("pix", "block", "slab", "order", "sum", "cov", "glen")}
    for plan, local, res in rec:
        img, st, cov = res
        if img.ndim == 3:  # one slab, older layout
            img, cov = img[:, None], cov[:, None]
        ranges = plan.slab_ranges() if hasattr(plan, "slab_ranges") else [(0, n)]
        ax = getattr(plan, "slab_axis", 0)
        edges = sorted({a for a, _ in ranges})
        own = local + ov
        ids = np.ravel_multi_index(tuple((own // n).T), cv.grid)
        S_r, S_c = img.shape[2:]
        cols = st[:, 0, None, None] + np.arange(S_c)[None, None, :]
        rows = st[:, 1, None, None] + np.arange(S_r)[None, :, None]
        cols, rows = np.broadcast_arrays(cols, rows)
        inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
        bi = np.broadcast_to(np.arange(len(ids))[:, None, None], inside.shape)[inside]
        pix = rows[inside] * W + cols[inside]
        for j, (a, b) in enumerate(ranges):
            lo = (own - 0.5).astype(np.float64)
            hi = (own + n - 0.5).astype(np.float64)
            lo[:, ax] = own[:, ax] + a - 0.5
            hi[:, ax] = own[:, ax] + b - 0.5
            lo = np.maximum(lo, -0.5)
            hi = np.minimum(hi, np.asarray(cv.shape) - 0.5)
            out["glen"].append(_ray_box(view, pix, lo[bi], hi[bi]))
            out["pix"].append(pix)
            out["block"].append(ids[bi])
            out["slab"].append(np.full(pix.shape, edges.index(a)))
            out["order"].append(np.full(pix.shape, j))
            out["sum"].append(img[:, j][inside].astype(np.float64))
            out["cov"].append(cov[:, j][inside].astype(np.float64))
    fr = {k: np.concatenate(v) for k, v in out.items()}
    centres = blocks.block_origins(cv.grid, n, fr["block"]) + (n - 1) / 2.0
    fr["depth"] = centres @ view.view_dir + 1e-6 * fr["order"]
    return fr


def composite_fragments(tf, fr: dict, lens: np.ndarray, keep: np.ndarray, hw) -> np.ndarray:
    """Composite Fourier fragments with the renderer's own batch compositor (grey channel).

    Uses ``core.render.pipeline._composite_batch`` (so only the path lengths differ from render());
    falls back to the reference compositor if that private function is gone.
    """
    o = np.lexsort((fr["depth"][keep], fr["pix"][keep]))
    pix, sums, ln = fr["pix"][keep][o], fr["sum"][keep][o], lens[keep][o]
    fn = getattr(render_mod, "_composite_batch", None)
    if fn is None:
        return composite_segments(tf, pix, sums, ln, hw)[..., 0]
    rgb, _a, _dn, _dw = fn(
        tf,
        pix,
        sums.astype(np.float32),
        ln.astype(np.float32),
        np.zeros(len(pix), np.float32),
        hw[0] * hw[1],
    )
    return np.asarray(rgb[:, 0], np.float32).reshape(hw)


def extra_quality(name: str, margin: int, like: str = "balanced") -> render_mod.QualityPreset:
    """A render quality of one's own: ``like`` with another per-subcube window margin."""
    return dataclasses.replace(PRESETS[like], name=name, subcube_margin=margin)


@contextlib.contextmanager
def band_limited_slice():
    """Suggested fix, for measurement only: zero the slice outside |k_a| <= 1/2 cycles/voxel.

    Wraps ``fourier_projection._operator_chunk`` (the exact scheme's view operator for a
    range of slice points); yields False (and changes nothing) if it is not there.
    """
    orig = getattr(fourier_projection, "_operator_chunk", None)
    if orig is None:
        yield False
        return

    def wrapped(plan, pts, *args, **kwargs):
        op = orig(plan, pts, *args, **kwargs)
        k = plan.k_points.reshape(-1, 3)[pts]
        ok = np.all(np.abs(k) <= 0.5, axis=1)
        npts = len(k)
        if op.shape[0] == npts:  # (points, m^3) complex
            return op * ok[:, None]
        op = op.copy()  # (m^3, [Re | Im]) real
        op[:, :npts] *= ok
        op[:, npts : 2 * npts] *= ok
        return op

    fourier_projection._operator_chunk = wrapped
    try:
        yield True
    finally:
        fourier_projection._operator_chunk = orig


def analysis(quick: bool) -> dict:
    arr = head(quick)
    ns = [4] if quick else [4, 8, 16]
    views = ["<0.48 0.1 0.95>"] if quick else ["<0.48 0.1 0.95>", "(0.3,0.5,0.81)", "(1,1,1)"]
    quals = ["balanced"] if quick else ["fast", "balanced", "high"]
    rows, sums = [], []
    for n in ns:
        cv = encode(arr, n)
        D = density(cv)
        for view_name in views:
            v = make_view(arr.shape, view_name)
            hw = (v.height, v.width)
            tabs = {}
            for q in quals:
                sl = min(quality_slabs(q), n)
                if sl not in tabs:
                    tabs[sl] = (
                        segment_table(D, v, n, slabs=sl),
                        segment_table(D, v, n, attribution="voxel", slabs=sl),
                    )
            for kind in ("exponential",) if quick else ("exponential", "linear"):
                tf = TransferFunction(kind, 1.0)
                truth = raycast.raycast(D, v, tf, early_exit=0.0)[..., 0]

                def seg(t, tf=tf, hw=hw):
                    return composite_segments(tf, t["pix"], t["sum"], t["length"], hw)[..., 0]

                for q in quals:
                    sl = min(quality_slabs(q), n)
                    tag, own = tabs[sl]
                    row = {
                        "n": n,
                        "view": view_name,
                        "tf": kind,
                        "quality": q,
                        "slabs": sl,
                        "spatial (tag)": mse255(seg(tag), truth),
                        "spatial own-voxel": mse255(seg(own), truth),
                    }
                    with capture_projections() as rec:
                        img = render_mod.render(
                            cv, v, tf, quality=q, early_termination=False, compositing="subcubes"
                        ).rgba[..., 0]
                    row["render"] = mse255(img, truth)
                    fr = fourier_fragments(cv, v, rec)

                    def frag(lens, keep, fr=fr, tf=tf, hw=hw):
                        return composite_fragments(tf, fr, lens, keep, hw)

                    rule = np.where(fr["cov"] > 0.25, fr["cov"], fr["glen"])
                    row["recon_maxdiff"] = float(np.abs(frag(rule, rule > 0) - img).max())
                    row["F: n=cov (cov>0.25)"] = mse255(frag(fr["cov"], fr["cov"] > 0.25), truth)
                    row["F: n=geometric"] = mse255(frag(fr["glen"], fr["glen"] > 0), truth)
                    if q == "balanced":
                        q10 = extra_quality("margin10", 10)
                        row["render margin 10"] = mse255(
                            render_mod.render(cv, v, tf, quality=q10, compositing="subcubes").rgba[
                                ..., 0
                            ],
                            truth,
                        )
                    rows.append(row)
                    log(
                        f"analysis n={n} {view_name} {kind} {q}: "
                        + ", ".join(f"{k} {x:.2f}" for k, x in row.items() if isinstance(x, float))
                    )
            sums.append(
                _sum_stats(cv, v, n, *tabs[min(quality_slabs(quals[0]), n)], view_name, quals[0])
            )
    return {
        "rows": rows,
        "sums": sums,
        "pixel_size": _pixel_size_check(quick),
    }


def _pair(keys_a: np.ndarray, keys_b: np.ndarray):
    """Indices (ia, ib) of equal keys (each key unique within its array)."""
    o = np.argsort(keys_b)
    kb = keys_b[o]
    pos = np.clip(np.searchsorted(kb, keys_a), 0, max(len(kb) - 1, 0))
    hit = kb[pos] == keys_a
    return np.flatnonzero(hit), o[pos[hit]]


def _sum_stats(cv, v, n, tab_tag, tab_own, view_name, quality) -> dict:
    """Per-(pixel, subcube, slab) sums: Fourier vs spatial own-voxel vs spatial tag."""
    with capture_projections() as rec:  # an opaque TF, so that the quality's slabs are used
        render_mod.render(
            cv,
            v,
            TransferFunction("exponential", 1.0),
            quality=quality,
            early_termination=False,
            compositing="subcubes",
        )
    fr = fourier_fragments(cv, v, rec)
    ns = int(fr["slab"].max()) + 1

    def keys(t):
        return (t["pix"] * int(np.prod(cv.grid)) + t["block"]) * ns + t["slab"]

    kf = keys(fr)
    out = {"n": n, "view": view_name, "quality": quality, "slabs": ns}
    for name, tab in (("own", tab_own), ("tag", tab_tag)):
        inb = tab["block"] >= 0
        ks = keys({k: x[inb] for k, x in tab.items()})
        ia, ib = _pair(kf, ks)
        s_f, s_s = fr["sum"][ia], tab["sum"][inb][ib]
        big = s_s > 0.05 * n / ns
        out[f"rms(F-{name})"] = float(np.sqrt(np.mean((s_f - s_s) ** 2)))
        out[f"rms_rel(F-{name})"] = float(np.sqrt(np.mean(((s_f - s_s)[big] / s_s[big]) ** 2)))
    io, it = tab_own["block"] >= 0, tab_tag["block"] >= 0
    ia, ib = _pair(
        keys({k: x[io] for k, x in tab_own.items()}), keys({k: x[it] for k, x in tab_tag.items()})
    )
    s_o, s_t = tab_own["sum"][io][ia], tab_tag["sum"][it][ib]
    out["rms(own-tag)"] = float(np.sqrt(np.mean((s_o - s_t) ** 2)))
    out["mean_sum"] = float(np.mean(s_t))
    out["mass_off_footprint"] = float(
        np.abs(fr["sum"][fr["glen"] == 0]).sum() / np.abs(fr["sum"]).sum()
    )
    return out


def _pixel_size_check(quick: bool) -> list:
    """X-ray MSE for pixels smaller than voxels, as is and with the band-limited slice."""
    arr = head(quick)
    cv = encode(arr, 8)
    D = density(cv)
    xray = TransferFunction("xray")
    rows = []
    for view_name in ["(0.3,0.5,0.81)"] if quick else ["<0 0 0>", "(0.3,0.5,0.81)"]:
        for ps in (1.0, 0.5) if quick else (1.0, 0.5, 0.25):
            v = make_view(arr.shape, view_name, pixel_size=ps)
            ref = raycast.line_integrals(D, v)
            img = render_mod.render(cv, v, xray).rgba[..., 0]
            row = {
                "view": view_name,
                "pixel_size": ps,
                "as_is": mse_refmax(img, ref),
                "max_ratio": float(img.max() / ref.max()),
            }
            with band_limited_slice() as ok:
                if ok:
                    img2 = render_mod.render(cv, v, xray).rgba[..., 0]
                    row["band_limited"] = mse_refmax(img2, ref)
                    row["max_ratio_bl"] = float(img2.max() / ref.max())
            rows.append(row)
            log(
                f"pixel size {ps} {view_name}: as is {row['as_is']:.2f} "
                f"band-limited {row.get('band_limited', float('nan')):.2f}"
            )
    return rows


# --------------------------------------------------------------------------- speed


def _peak_mem(fn) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def speed(quick: bool) -> dict:
    out = {"grid": [], "large": []}
    reps = 1 if quick else 3
    tf = TransferFunction("exponential", 1.0)
    arr = head(quick)
    vname = "<0.48 0.1 0.95>"
    v = make_view(arr.shape, vname)
    ns = [8] if quick else [4, 8, 16]
    quals = ["balanced"] if quick else ["paper", "fast", "balanced", "high"]
    for n in ns:
        cv = encode(arr, n)
        rc = render_mod.render_raycast(cv, v, tf).rgba[..., 0]
        fns = {"raycast": lambda cv=cv: render_mod.render_raycast(cv, v, tf)}
        for q in quals:
            fns[q] = lambda cv=cv, q=q: render_mod.render(cv, v, tf, quality=q)
        tm = interleaved(fns, reps, warmup=0 if quick else 1)
        for q in quals:
            img = render_mod.render(cv, v, tf, quality=q).rgba[..., 0]
            t = tm[q][0]
            row = {
                "volume": "headsq_ct" + (" (32^3 crop)" if quick else ""),
                "shape": list(arr.shape),
                "image": [v.width, v.height],
                "view": vname,
                "n": n,
                "quality": q,
                "t_render": t,
                "t_raycast": tm["raycast"][0],
                "speedup": tm["raycast"][0] / t,
                "mse255": mse255(img, rc),
                "times": tm[q][1],
            }
            out["grid"].append(row)
            log(
                f"speed headsq n={n} {q}: {t * 1e3:.0f} ms "
                f"(ray cast {tm['raycast'][0] * 1e3:.0f} ms) MSE {row['mse255']:.2f}"
            )
    out["large"] = _speed_large(quick, tf)
    out["levers"] = _speed_levers(quick, tf)
    out["perspective"] = _speed_perspective(quick, tf)
    return out


#: Pinhole cameras of the speed part: (direction from the volume's centre to the eye,
#: distance in volume diagonals); the image is 1.1 diagonals wide at the centre.
PERSPECTIVE_CAMERAS = [((-0.3, -0.9, -0.3), 2.1), ((0.5, -0.2, 0.85), 3.0)]


def _speed_perspective(quick: bool, tf: TransferFunction) -> list:
    """Pinhole cameras on the large volume: perspective shear-warp
    (:mod:`core.render.perspective_shear_warp`) and per-subcube compositing against perspective ray
    casting, the runs interleaved; the ray caster both on the decoded data (decode + ray
    cast) and on the raw volume (ray cast only)."""
    shape, side, arr, reps = large_ct(quick)
    cv = encode(arr, 8)
    dens = density(cv)
    cases = {
        "layers fast": {"quality": "fast"},
        "layers balanced (default)": {"quality": "balanced"},
        "layers high": {"quality": "high"},
        "subcubes fast": {"quality": "fast", "compositing": "subcubes"},
    }
    if not quick:
        cases["subcubes balanced"] = {"quality": "balanced", "compositing": "subcubes"}
    else:
        cases = {k: cases[k] for k in ("layers balanced (default)", "subcubes fast")}
    rows = []
    for direction, dist in PERSPECTIVE_CAMERAS[:1] if quick else PERSPECTIVE_CAMERAS:
        pv = framing_camera(shape, direction, dist, side)
        fns = {
            "decode + ray cast": lambda pv=pv: render_mod.render_raycast(cv, pv, tf),
            "ray cast (raw)": lambda pv=pv: raycast.raycast(dens, pv, tf),
        }
        for c, kw in cases.items():
            fns[c] = lambda kw=kw, pv=pv: render_mod.render(cv, pv, tf, **kw)
        tm = interleaved(fns, reps, warmup=0 if quick else 1)
        ref = render_mod.render_raycast(cv, pv, tf).rgba[..., 0]
        for c, kw in cases.items():
            res = render_mod.render(cv, pv, tf, **kw)
            rows.append(
                {
                    "camera": f"{tuple(direction)} at {dist} diagonals",
                    "case": c,
                    "t": tm[c][0],
                    "t_raycast": tm["decode + ray cast"][0],
                    "t_raycast_raw": tm["ray cast (raw)"][0],
                    "mse255": mse255(res.rgba[..., 0], ref),
                    "compositing": res.stats.compositing,
                    "plans": res.stats.plans,
                    "t_decode": res.stats.t_decode,
                    "t_project": res.stats.t_project,
                    "t_composite": res.stats.t_composite,
                    "times": tm[c][1],
                }
            )
            log(
                f"perspective {rows[-1]['camera']} {c}: {tm[c][0]:.2f} s (decode + ray cast "
                f"{tm['decode + ray cast'][0]:.2f} s, raw {tm['ray cast (raw)'][0]:.2f} s) "
                f"MSE {rows[-1]['mse255']:.2f}"
            )
    return rows


def levers_slabs(res: dict) -> int:
    """Depth slabs of the levers' default in a results file (older files: 3)."""
    for r in res.get("speed", {}).get("levers", []):
        if r["case"] == "default" and "slabs" in r:
            return int(r["slabs"])
    return 3


def levers_window(res: dict) -> str:
    """Slice kernel and window margin of the levers' default (older files: tent, 3 px)."""
    for r in res.get("speed", {}).get("levers", []):
        if r["case"] == "default" and "kernel" in r:
            return f"{r['kernel']} kernel, window margin {r['margin']} px"
    return "tent kernel, window margin 3 px"


def _speed_levers(quick: bool, tf: TransferFunction) -> list:
    """Layer compositing settings on the large volume: depth slabs, window margin and base
    spacing around the default (n = 8, ``balanced``), with each stage's time and the X-ray
    error at the default.

    One warm-up, then interleaved runs of each (median), so that the ratios are robust to
    the load of a shared machine.  Calls :func:`core.render.shear_warp.render_layers` directly.
    """
    from core.render import shear_warp

    shape, side, arr, reps = large_ct(quick)
    cv = encode(arr, 8)
    bal = PRESETS["balanced"]
    factor, min_sp = bal.spacing_factor, bal.min_spacing
    slabs = bal.slabs_for(8)  # what render() passes at n = 8
    kernel, margin = bal.ortho_window(False)
    x_kernel, x_margin = bal.ortho_window(True)
    default = LayerSettings(
        margin=margin, slabs=slabs, spacing_factor=factor, min_spacing=min_sp, kernel=kernel,
        oversample=bal.oversample,
    )  # fmt: skip
    cases = {"default": {}, "pixel spacing": {"min_spacing": 0.0}}
    # the tent kernel (the one X-ray and `high` use) with the quality's own margin
    cases["tent kernel"] = {
        "kernel": "tent",
        "margin": bal.layer_margin,
    }
    if bal.oversample > 1:  # the slices at the pixel band instead
        cases["pixel band"] = {"oversample": 1}
    for sl in sorted({1, 3, 4, 8} - {slabs}):
        cases[f"slabs={sl}"] = {"slabs": sl}
    for mg in sorted({3, 6} - {margin}):  # below 2 the reach floor (1 voxel + 1 px) acts
        cases[f"margin={mg}"] = {"margin": mg}
    for f in (0.75, 0.5):
        cases[f"spacing={f}"] = {"spacing_factor": f, "min_spacing": 0.0}
    if quick:
        cases = {k: cases[k] for k in ("default", "slabs=1")}
    xray = TransferFunction("xray")
    rows = []
    for view_name in ["(0.3,0.5,0.81)"] if quick else ["(0.3,0.5,0.81)", "<0.48 0.1 0.95>"]:
        v0 = make_view(shape, view_name)
        ps = max(v0.width, v0.height) * 1.0 / side
        v = make_view(shape, view_name, pixel_size=ps, size=(side, side))
        rc = render_mod.render_raycast(cv, v, tf).rgba[..., 0]

        def call(kw, v=v, t=tf):
            st = collections.defaultdict(float)
            settings = dataclasses.replace(default, **kw)
            rgb, _, _ = shear_warp.render_layers(cv, v, t, settings, stats=st)
            return rgb[..., 0], st

        fns = {"ray cast": lambda v=v: render_mod.render_raycast(cv, v, tf)}
        fns.update({c: (lambda kw=kw: call(kw)) for c, kw in cases.items()})
        tm = interleaved(fns, reps, warmup=0 if quick else 1)
        x_ref = raycast.line_integrals(density(cv), v)
        x_img, _ = call({"kernel": x_kernel, "margin": x_margin}, t=xray)
        for c, kw in cases.items():
            img, st = call(kw)
            rows.append(
                {
                    "view": view_name,
                    "case": c,
                    "slabs": kw.get("slabs", slabs),
                    "t": tm[c][0],
                    "t_raycast": tm["ray cast"][0],
                    "speedup_vs_default": tm["default"][0] / tm[c][0],
                    "speedup_vs_raycast": tm["ray cast"][0] / tm[c][0],
                    "mse255": mse255(img, rc),
                    "xray_mse_refmax": mse_refmax(x_img, x_ref) if c == "default" else None,
                    "t_decode": st["t_decode"],
                    "t_project": st["t_project"],
                    "t_composite": st["t_composite"],
                    "window": st["window"],
                    "base": st["base"],
                    "kernel": st["kernel"],
                    "margin": st["margin"],
                    "terminated": st["terminated"],
                    "times": tm[c][1],
                }
            )
            log(
                f"levers {view_name} {c}: {tm[c][0]:.2f} s (ray cast {tm['ray cast'][0]:.2f} s) "
                f"MSE {rows[-1]['mse255']:.3f}"
            )
    return rows


def _speed_large(quick: bool, tf: TransferFunction) -> list:
    shape, side, arr, reps = large_ct(quick)
    rows = []
    # (quality, batch_pixels or None for the default)
    configs = (
        {8: [("balanced", None)]}
        if quick
        else {
            8: [("balanced", None), ("fast", None), ("high", None)],
            16: [("balanced", None), ("fast", None)],
            4: [("balanced", None)],
        }
    )
    cvs = {}
    for n in configs:
        t0 = time.perf_counter()
        cvs[n] = encode(arr, n)
        log(f"large: encoded n={n} in {time.perf_counter() - t0:.1f} s")
    for view_name in ["(0.3,0.5,0.81)"] if quick else ["(0.3,0.5,0.81)", "<0.48 0.1 0.95>"]:
        v0 = make_view(shape, view_name)
        ps = max(v0.width, v0.height) * 1.0 / side
        v = make_view(shape, view_name, pixel_size=ps, size=(side, side))
        for n, cfg in configs.items():
            cv = cvs[n]
            rc = render_mod.render_raycast(cv, v, tf).rgba[..., 0]
            dens = density(cv)
            fns = {
                "raycast": lambda cv=cv, v=v: render_mod.render_raycast(cv, v, tf),
                "raycast raw": lambda v=v, dens=dens: raycast.raycast(dens, v, tf),
            }
            for q, bp in cfg:
                kw = {"quality": q} if bp is None else {"quality": q, "batch_pixels": bp}
                fns[(q, bp)] = lambda cv=cv, v=v, kw=kw: render_mod.render(cv, v, tf, **kw)
            tm = interleaved(fns, reps, warmup=0 if quick else 1)
            peak_rc = _peak_mem(fns["raycast"])
            t_rc = tm["raycast"][0]
            for q, bp in cfg:
                kw = {"quality": q} if bp is None else {"quality": q, "batch_pixels": bp}
                res = render_mod.render(cv, v, tf, **kw)
                peak = _peak_mem(fns[(q, bp)])
                t = tm[(q, bp)][0]
                row = {
                    "volume": f"headsq_ct resampled to {shape}",
                    "shape": list(shape),
                    "image": [side, side],
                    "pixel_size": ps,
                    "view": view_name,
                    "n": n,
                    "quality": q,
                    "batch_pixels": bp,
                    "default": n == 8 and q == "balanced" and bp is None,
                    "t_render": t,
                    "t_raycast": t_rc,
                    "t_raycast_raw": tm["raycast raw"][0],
                    "speedup": t_rc / t,
                    "speedup_raw": tm["raycast raw"][0] / t,
                    "mse255": mse255(res.rgba[..., 0], rc),
                    "mse_refmax": mse_refmax(res.rgba[..., 0], rc),
                    "peak_render_bytes": peak,
                    "peak_raycast_bytes": peak_rc,
                    "raw_bytes": int(np.prod(shape)) * 4,
                    "compressed_bytes": _cv_bytes(cv),
                    "stats": {
                        k: x for k, x in res.stats.to_dict().items() if not isinstance(x, list)
                    },
                    "times": tm[(q, bp)][1],
                }
                rows.append(row)
                log(
                    f"large {view_name} n={n} {q} batch={bp}: {t:.2f} s vs ray cast {t_rc:.2f} s "
                    f"(x{t_rc / t:.2f}) MSE {row['mse255']:.2f} peak {peak / 2**20:.0f} MiB"
                )
    return rows


def _cv_bytes(cv) -> int | None:
    for key in ("payload_bytes", "compressed_bytes"):
        if key in cv.stats:
            return int(cv.stats[key])
    return None


# --------------------------------------------------------------------------- skips


def layers(quick: bool) -> dict:
    """Layer compositing's choices, measured (MSE x255 by the reference maximum, as the tests)."""
    from core.render import shear_warp

    def enc(a, n):
        return codec.encode(as_volume(a), codec.EncodeSettings(block=n, psnr=80.0))

    def rel(img, ref):
        return mse_refmax(img, ref)

    out = {"thickness": [], "spacing": [], "hot_voxel": [], "skewed": []}
    a = blob_phantom((32, 32, 32))
    cv = enc(a, 8)
    kinds = ("exponential",) if quick else ("exponential", "linear")
    dirs = [(0.3, 0.5, 0.8)] if quick else [(0.3, 0.5, 0.8), (1, 1, 1)]
    for kind in kinds:
        tf = TransferFunction(kind, 1.0)
        for d in dirs:
            v = orthographic_view(a.shape, d)
            ref = raycast.raycast(density(cv), v, tf)[..., 0]
            row = {"tf": kind, "view": str(d)}
            for sl in (2, 4, 8):
                rgb, _, _ = shear_warp.render_layers(cv, v, tf, LayerSettings(margin=3, slabs=sl))
                row[f"layers {sl} slabs"] = rel(rgb[..., 0], ref)
            img = render_mod.render(cv, v, tf, compositing="subcubes").rgba[..., 0]
            row["subcubes (balanced)"] = rel(img, ref)
            row["paper"] = rel(render_mod.render(cv, v, tf, quality="paper").rgba[..., 0], ref)
            out["thickness"].append(row)
            log(f"layers thickness {kind} {d}: " + ", ".join(f"{k} {x:.2f}" for k, x in
                row.items() if isinstance(x, float)))  # fmt: skip
    xray = TransferFunction("xray")
    ball = blob_phantom((16, 16, 16), edge=0)
    cvb = enc(ball, 4)
    v = orthographic_view(ball.shape, (0.36, 0.48, 0.8))
    ref = raycast.line_integrals(density(cvb), v)
    hot = np.zeros((20, 17, 23), np.float32)
    hot[9, 8, 11] = 1000.0
    cvh = codec.encode(as_volume(hot), codec.EncodeSettings(block=8, psnr=60.0))
    mass = float(density(cvh).astype(np.float64).sum())
    for f in (1.0, 0.75, 0.5):
        settings = LayerSettings(margin=3, slabs=1, spacing_factor=f)
        rgb, _, _ = shear_warp.render_layers(cvb, v, xray, settings)
        out["spacing"].append({"spacing": f, "hard ball X-ray": rel(rgb[..., 0], ref)})
        for d in ((-0.51, -0.84, -0.16), (0.35, 0.93, 0.09)):
            vh = orthographic_view(hot.shape, d, pixel_size=1.0, size=(48, 48))
            settings = LayerSettings(margin=4, slabs=1, spacing_factor=f)
            rgb, _, _ = shear_warp.render_layers(cvh, vh, xray, settings)
            got = float(rgb[..., 0].astype(np.float64).sum())
            out["hot_voxel"].append({"spacing": f, "view": str(d), "sum / mass": got / mass})
        log(f"layers spacing {f}: hard ball {out['spacing'][-1]['hard ball X-ray']:.3f}")
    p = blob_phantom((24, 24, 24))
    cvp = enc(p, 4)
    vs = skewed_view(p.shape)
    for tf in (xray, TransferFunction("exponential", 1.0)):
        ref = raycast.raycast(density(cvp), vs, tf)[..., 0]
        row = {"tf": tf.kind, "layers": rel(render_mod.render(cvp, vs, tf).rgba[..., 0], ref)}
        sub = render_mod.render(cvp, vs, tf, compositing="subcubes").rgba[..., 0]
        row["subcubes"] = rel(sub, ref)
        out["skewed"].append(row)
    return out


def skips(quick: bool) -> dict:
    name = "neghip" if quick else "mni152_t1"
    arr = crop_cube(load(name), 32) if quick else load(name)
    n = 8
    cv = encode(arr, n)
    reps = 1 if quick else 3
    rows = []
    settings = [
        ("xray", "X-ray", TransferFunction("xray")),
        ("opaque", "exponential k=50", TransferFunction("exponential", 50.0)),
    ]
    if quick:
        settings = settings[1:]
    for view_kind in ("framed",) if quick else ("framed", "zoom 2x"):
        v0 = make_view(arr.shape, "(0.3,0.5,0.81)")
        if view_kind == "framed":
            v = v0
        else:  # the image shows the middle half: part of the subcubes' windows are off screen
            v = make_view(arr.shape, "(0.3,0.5,0.81)", size=(v0.width // 2, v0.height // 2))
        for key, label, tf in settings:
            switches = ["skip_empty", "skip_offscreen"] + (
                ["early_termination"] if key == "opaque" else []
            )
            if quick:
                switches = switches[:1]
            cases = {"all on": {}}
            cases.update({s: {s: False} for s in switches})
            if key == "opaque":
                cases["small batches, all on"] = {"batch_pixels": SMALL_BATCH}
                cases["small batches, early_termination"] = {
                    "batch_pixels": SMALL_BATCH,
                    "early_termination": False,
                }
            fns = {
                c: (lambda v=v, tf=tf, kw=kw: render_mod.render(cv, v, tf, **kw))
                for c, kw in cases.items()
            }
            tm = interleaved(fns, reps, warmup=0 if quick else 1)
            res = {c: render_mod.render(cv, v, tf, **kw) for c, kw in cases.items()}
            for c in cases:
                if c in ("all on", "small batches, all on"):
                    continue
                base = "small batches, all on" if c.startswith("small") else "all on"
                st = res[base].stats.to_dict()
                rows.append(
                    {
                        "volume": name,
                        "view": view_kind,
                        "tf": label,
                        "switch": c
                        if not c.startswith("small")
                        else f"early_termination (batch_pixels={SMALL_BATCH})",
                        "t_on": tm[base][0],
                        "t_off": tm[c][0],
                        "speedup": tm[c][0] / tm[base][0],
                        "stats_on": {
                            k: st[k] for k in ("empty", "offscreen", "terminated", "projected")
                        },
                        "max_diff": float(np.abs(res[c].rgba - res[base].rgba).max()),
                    }
                )
                log(f"skips {view_kind} {label} {c}: on {tm[base][0]:.2f} s off {tm[c][0]:.2f} s")
            if key == "opaque":
                rows.append(
                    {
                        "volume": name,
                        "view": view_kind,
                        "tf": label,
                        "switch": f"default batches vs batch_pixels={SMALL_BATCH} (all on)",
                        "t_on": tm["small batches, all on"][0],
                        "t_off": tm["all on"][0],
                        "speedup": tm["all on"][0] / tm["small batches, all on"][0],
                        "stats_on": {
                            k: getattr(res["small batches, all on"].stats, k)
                            for k in ("empty", "offscreen", "terminated", "projected")
                        },
                        "max_diff": float(
                            np.abs(res["small batches, all on"].rgba - res["all on"].rgba).max()
                        ),
                    }
                )
    return {
        "volume": name,
        "shape": list(arr.shape),
        "n": n,
        "empty_fraction": float(np.mean(cv.empty)),
        "rows": rows,
    }


# --------------------------------------------------------------------------- report


def _plots(res: dict, out: Path, suffix: str) -> list[str]:
    """Draw the report's plots into ``out``; their file names, or none without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    made = []
    sp = res.get("speed")
    if sp and sp["grid"]:
        made.append(_plot_time_vs_error(plt, sp, out, suffix))
    t4 = res.get("table4")
    if t4 and t4["rows"]:
        made.append(_plot_table4(plt, t4, out, suffix))
    t3 = res.get("table3")
    if t3 and t3["rows"]:
        made.append(_plot_table3(plt, t3, out, suffix))
    return made


def _plot_time_vs_error(plt, sp: dict, out: Path, suffix: str) -> str:
    """Render time against MSE: the head grid, the large CT and the ray caster."""
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    marks = {"paper": "s", "fast": "o", "balanced": "D", "high": "^"}
    for n in sorted({r["n"] for r in sp["grid"]}):
        rs = [r for r in sp["grid"] if r["n"] == n]
        for r in rs:
            ax.loglog(
                r["t_render"],
                max(r["mse255"], 1e-3),
                marks[r["quality"]],
                color=f"C{[4, 8, 16].index(n) if n in (4, 8, 16) else 3}",
                label=f"n={n} {r['quality']}",
            )
        ax.axvline(rs[0]["t_raycast"], color="grey", lw=0.5)
    for r in sp["large"]:
        ax.loglog(
            r["t_render"],
            max(r["mse255"], 1e-3),
            "*",
            ms=12,
            color="k" if r["default"] else "0.6",
        )
        ax.axvline(r["t_raycast"], color="k", lw=0.8, ls="--")
    ax.axhline(T4_GOAL, color="r", lw=0.8, ls=":")
    ax.set_xlabel("render time (s, median)")
    ax.set_ylabel("MSE vs ray casting (x255)")
    ax.set_title("time vs error (exponential k=1); grey/black lines: ray caster")
    h, lab = ax.get_legend_handles_labels()
    uniq = dict(zip(lab, h, strict=True))
    ax.legend(uniq.values(), uniq.keys(), fontsize=6, ncol=2)
    fig.tight_layout()
    p = out / f"time_vs_error{suffix}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p.name


def _plot_table4(plt, t4: dict, out: Path, suffix: str) -> str:
    """Table 4's MSE against n, beside the paper's figures."""
    fig, axs = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, kind in zip(axs, ("exponential", "linear"), strict=True):
        for i, view in enumerate(sorted({r["view"] for r in t4["rows"]})):
            rs = sorted(
                [r for r in t4["rows"] if r["tf"] == kind and r["view"] == view],
                key=lambda r: r["n"],
            )
            ns = [r["n"] for r in rs]
            ax.loglog(
                ns,
                [max(r["spatial"], 0.05) for r in rs],
                "o-",
                color=f"C{i}",
                label=f"{view} (a) spatial",
            )
            ax.loglog(
                ns,
                [max(r["balanced"], 0.05) for r in rs],
                "s--",
                color=f"C{i}",
                label=f"{view} (b) render balanced",
            )
        col = {"exponential": (0, 1), "linear": (2, 3)}[kind]
        pn = sorted(PAPER_T4)
        for j, c in enumerate(col):
            ax.loglog(
                pn,
                [PAPER_T4[k][c] for k in pn],
                "k:" if j == 0 else "k-.",
                label=f"paper {['<0.5 0 1>', '<0.48 0.1 0.95>'][j]}",
            )
        ax.set_xscale("log", base=2)
        ax.set_xticks(pn, [str(k) for k in pn])
        ax.set_ylim(bottom=0.05)
        ax.set_xlabel("subcube size n (values below 0.05 drawn at 0.05)")
        ax.set_title(f"Table 4, {kind} (k=1)")
        ax.legend(fontsize=6)
    axs[0].set_ylabel("MSE (x255)")
    fig.tight_layout()
    p = out / f"table4{suffix}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p.name


def _plot_table3(plt, t3: dict, out: Path, suffix: str) -> str:
    """Table 3 on the CT head against n, beside the paper's figures."""
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    rs = [r for r in t3["rows"] if r["volume"] == "headsq_ct"]
    for i, view in enumerate(dict.fromkeys(r["view"] for r in rs)):
        sel = sorted([r for r in rs if r["view"] == view], key=lambda r: r["n"])
        ns = [r["n"] for r in sel]
        ax.semilogy(ns, [max(r["paper"], 1e-4) for r in sel], "s--", color=f"C{i}")
        ax.semilogy(ns, [max(r["balanced"], 1e-4) for r in sel], "o-", color=f"C{i}", label=view)
    pn = sorted(PAPER_T3)
    ax.semilogy(pn, [PAPER_T3[k][3] for k in pn], "k:", label="paper <0.48 0.1 0.95>")
    ax.semilogy(pn, [PAPER_T3[k][2] for k in pn], "k-.", label="paper <0.25 0.25 0.25>")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("subcube size n")
    ax.set_ylabel("X-ray MSE (0..255 by reference max)")
    ax.set_title("Table 3 on headsq_ct: solid balanced, dashed paper")
    ax.legend(fontsize=6)
    fig.tight_layout()
    p = out / f"table3{suffix}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p.name


def _f(x, d=2):
    return "—" if x is None else (f"{x:.{d}f}" if isinstance(x, float) else str(x))


def report(res: dict, cmd: str, plots: list[str], quick: bool) -> str:
    """The Markdown report of one run's results (``res`` as stored in the JSON)."""
    L = _md_header(res, cmd, quick)
    sp = res.get("speed") or {}
    sections = [
        (res.get("table3"), _md_table3),
        (res.get("table4"), _md_table4),
        (res.get("analysis"), _md_analysis),
        (sp, _md_speed),
        (res.get("inside"), lambda ins: _md_inside(ins, res.get("inside_run"))),
        (res.get("fvr") or _stored_fvr(res), _md_fvr),
        (res.get("peers"), _md_peers_pointer),
        (sp.get("perspective"), _md_perspective),
        (sp.get("levers"), lambda lv: _md_levers(lv, res)),
        (res.get("layers"), _md_layers),
        (res.get("skips"), _md_skips),
        (res.get("threads"), _md_threads),
    ]
    for data, writer in sections:
        if data:
            L += writer(data)
    for p in plots:
        L += [f"![{p}]({p})", ""]
    return "\n".join(L)


def _md_header(res: dict, cmd: str, quick: bool) -> list[str]:
    return [
        f"# Render accuracy and speed{' (quick mode)' if quick else ''}",
        "",
        "Command:",
        "",
        f"    {cmd}",
        "",
        f"Run {res['date']}, {res['seconds']:.0f} s in total (the code's git revision is "
        f"stored in the results JSON, `git`). Codec: `EncodeSettings(block=n, psnr={PSNR})`.",
        "",
        "Machine:",
        "",
        machine_md(res["machine"]),
        "",
    ]


def _md_table3(t3: dict) -> list[str]:
    L = [
        "## Table 3: Fourier X-ray projection vs spatial line integrals",
        "",
        "MSE with both images scaled to 0..255 by the reference image's maximum. "
        "Reference: `line_integrals` (trilinear, step 1) of the *decoded* volume, so "
        "codec error is excluded; `vs orig.` uses the original volume instead. "
        "`paper` = trilinear frequency-domain interpolation, `balanced` = the default "
        "exact slice. Views `< a b c >`: rotations by a, b, c times pi about x, y, z "
        "(module docstring); `(x,y,z)`: extra oblique directions in index order.",
        "",
    ]
    for vol in dict.fromkeys(r["volume"] for r in t3["rows"]):
        L += _md_table3_volume(vol, [r for r in t3["rows"] if r["volume"] == vol])
    L += [
        "Paper (head data set):",
        "",
        md_table(
            ["n"] + list(PAPER_ANGLES),
            [[str(n)] + [f"{x:.3f}" for x in PAPER_T3[n]] for n in sorted(PAPER_T3)],
        ),
        "",
    ]
    L += _md_table3_floor(t3["floor"])
    L += _md_table3_padding(t3.get("padding") or [])
    fine = [r for r in t3["floor"]["rows"] if "ref_step1_vs_step0.25" in r]
    if fine:
        L += [
            "The reference's own discretisation, `line_integrals` step 1 vs step 0.25: "
            + ", ".join(f"{r['view']} {r['ref_step1_vs_step0.25']:.3f}" for r in fine)
            + ".",
            "",
        ]
    return L


def _md_table3_volume(vol: str, rs: list) -> list[str]:
    """One volume's Table 3 (paper and balanced per view), and for the CT head the
    balanced figures against the original volume."""
    views = list(dict.fromkeys(r["view"] for r in rs))
    hdr = ["n"] + [f"{v} {q}" for v in views for q in ("paper", "balanced")]
    rows = []
    for n in sorted({r["n"] for r in rs}):
        cells = [str(n)]
        for v in views:
            r = next(r for r in rs if r["n"] == n and r["view"] == v)
            cells += [_f(r["paper"], 3), _f(r["balanced"], 3)]
        rows.append(cells)
    L = [f"**{vol}**", "", md_table(hdr, rows), ""]
    vo = [r for r in rs if r["view"] in PAPER_ANGLES] if vol == "headsq_ct" else []
    if vo:
        hdr2 = ["n"] + list(dict.fromkeys(r["view"] for r in vo))

        def cell(n, v):
            r = next(r for r in vo if r["n"] == n and r["view"] == v)
            return _f(r["balanced_vs_original"], 3)

        rows2 = [[str(n)] + [cell(n, v) for v in hdr2[1:]] for n in sorted({r["n"] for r in vo})]
        L += ["Against the original (not decoded) volume, balanced:", ""]
        L += [md_table(hdr2, rows2), ""]
    return L


def _md_table3_floor(fl: dict) -> list[str]:
    L = [
        "### Whole-volume slice (model floor)",
        "",
        f"{fl['volume']}; n = {fl['side']} is one subcube holding the whole volume "
        "(no seams, no per-subcube windows), so its MSE is the difference between the "
        "band-limited projection and the trilinear step-1 line integrals alone.",
        "",
    ]
    views = list(dict.fromkeys(r["view"] for r in fl["rows"]))
    rows = []
    for n in sorted({r["n"] for r in fl["rows"]}):
        cells = [str(n)]
        for v in views:
            r = next(r for r in fl["rows"] if r["n"] == n and r["view"] == v)
            cells += [_f(r["paper"], 3), _f(r["balanced"], 3), _f(r["high"], 3)]
        rows.append(cells)
    hdr = ["n"] + [f"{v} {q}" for v in views for q in ("paper", "balanced", "high")]
    return L + [md_table(hdr, rows), ""]


def _md_table3_padding(pad: list) -> list[str]:
    if not pad:
        return []
    keys = [k for k in pad[0] if k not in ("n", "view")]
    return [
        "### Paper scheme with more zero padding",
        "",
        "Quality `paper` (trilinear interpolation in the zero-padded spectrum) with the "
        "zero padding Z (= window margin) raised from the default n/2; headsq_ct, MSE "
        "as above (seconds of one render, single run, in brackets). The error is "
        "mostly aliasing of the trilinear kernel (ghost copies of each subcube inside "
        "the P-periodic window), which finer frequency sampling (larger P) reduces.",
        "",
        md_table(
            ["n", "view"] + keys,
            [
                [str(r["n"]), r["view"]] + [f"{r[k][0]:.3f} ({r[k][1]:.1f} s)" for k in keys]
                for r in pad
            ],
        ),
        "",
    ]


def _md_table4(t4: dict) -> list[str]:
    L = [
        "## Table 4: ray casting vs subcube compositing",
        "",
        "MSE x255: colours (premultiplied, in [0, 1]) times 255, i.e. the 0..255 range "
        "of an 8-bit image; `refmax`: scaled by 255 / max(reference) like Table 3. "
        "Opacity k = 1 on normalised density (linear: O = min(1, D), the paper's "
        "K = 1 / (max - min)); colour C(D) = D. Reference: `raycast` of the decoded "
        "volume (step 1, no early exit). (a) `spatial`: the macro-voxel reference "
        "(spatial segment sums, the paper's method); (b) `render`: end to end from the "
        "compressed data. `paper Table 4` is the paper's figure for the same n and "
        "view (its own head data set and normalisation).",
        "",
    ]
    hdr = [
        "n",
        "view",
        "TF",
        "(a) spatial",
        "(b) render paper",
        "(a') spatial, slabs",
        "(b) render balanced",
        "(a) refmax",
        "(b) balanced refmax",
        "paper Table 4",
    ]
    rows = []
    for r in t4["rows"]:
        pv = None
        if r["n"] in PAPER_T4 and r["view"] in ("<0.5 0 1>", "<0.48 0.1 0.95>"):
            col = (0 if r["tf"] == "exponential" else 2) + (r["view"] != "<0.5 0 1>")
            pv = PAPER_T4[r["n"]][col]
        rows.append(
            [str(r["n"]), r["view"], r["tf"], _f(r["spatial"]), _f(r["paper"]),
             f"{_f(r['spatial_slabs'])} ({r['balanced_slabs']})", _f(r["balanced"]),
             _f(r["spatial_refmax"]), _f(r["balanced_refmax"]), _f(pv, 3)]
        )  # fmt: skip
    return L + [
        md_table(hdr, rows),
        "",
        "`(a') spatial, slabs`: the spatial reference with each subcube cut into the same "
        "number of depth slabs (in brackets) as quality `balanced` uses, i.e. the "
        "like-for-like reference for `(b) render balanced`; `(a)` and `render paper` "
        "use the paper's n^3 macro-voxels.",
        "",
    ]


def _md_analysis(an: dict) -> list[str]:
    L = [
        "## Where render() differs from the spatial reference",
        "",
        "Same truth and MSE (x255) as Table 4. Columns: `spatial (tag)` = (a); "
        "`spatial own-voxel` = the same spatial samples, but each trilinear sample split "
        "over the subcubes of its 8 corner voxels and the length taken as the same split "
        "of the indicator -- what projecting each subcube's *own* voxels means, in the "
        "trilinear model, with no Fourier step at all (both with the quality's depth "
        "slabs); `render` = (b) at that quality (window margin: fast 2, balanced 3, high "
        "6 pixels; `render margin 10` = balanced with a 10-pixel margin); `F: n=...` = the "
        "renderer's own Fourier fragments recomposited with another path length: only "
        "the projected indicator (dropping the geometric-length fallback for "
        "coverage <= 0.25), or only the geometric length.",
        "",
    ]
    keys = [
        "spatial (tag)",
        "spatial own-voxel",
        "render",
        "F: n=cov (cov>0.25)",
        "F: n=geometric",
        "render margin 10",
    ]
    rows = [
        [str(r["n"]), r["view"], r["tf"], r["quality"], str(r["slabs"])]
        + [_f(r.get(k)) for k in keys]
        for r in an["rows"]
    ]
    L += [md_table(["n", "view", "TF", "quality", "slabs"] + keys, rows), ""]
    md = max(r["recon_maxdiff"] for r in an["rows"])
    L += [f"(The recomposited fragments reproduce render() to {md:.1e} with its own rule.)", ""]
    return L + _md_analysis_sums(an["sums"]) + _md_pixel_size(an["pixel_size"])


def _md_analysis_sums(sums: list) -> list[str]:
    hdr = [
        "n",
        "view",
        "quality",
        "rms(F - own)",
        "rms(F - tag)",
        "rms(own - tag)",
        "mean sum",
        "rel. rms F-own",
        "rel. rms F-tag",
        "mass off footprint",
    ]
    rows = [
        [str(s["n"]), s["view"], s["quality"], _f(s["rms(F-own)"], 3), _f(s["rms(F-tag)"], 3),
         _f(s["rms(own-tag)"], 3), _f(s["mean_sum"], 3), _f(s["rms_rel(F-own)"], 3),
         _f(s["rms_rel(F-tag)"], 3), _f(s["mass_off_footprint"], 4)]
        for s in sums
    ]  # fmt: skip
    return [
        "Per (pixel, subcube) projection sums (density x voxels): Fourier (balanced) "
        "against the spatial own-voxel and tag sums; relative figures over segments "
        "with sum > 0.05 n; `mass off footprint` = share of |Fourier mass| in window "
        "pixels whose ray misses the subcube box (ringing/spread).",
        "",
        md_table(hdr, rows),
        "",
    ]


def _md_pixel_size(pix: list) -> list[str]:
    rows = [
        [r["view"], _f(r["pixel_size"]), _f(r["as_is"]), _f(r["max_ratio"], 3),
         _f(r.get("band_limited")), _f(r.get("max_ratio_bl"), 3)]
        for r in pix
    ]  # fmt: skip
    return [
        "Pixels smaller than voxels (X-ray, n = 8, MSE by reference max): as is, and "
        "with the slice zeroed outside |k_a| <= 1/2 cycles/voxel by a measurement-only "
        "patch of the view operator (the same figures as is: the renderer masks the "
        "voxel band itself). What remains when magnified is sinc against trilinear "
        "interpolation of hard edges; `max ratio` = image max / reference max.",
        "",
        md_table(
            ["view", "pixel size", "MSE as is", "max ratio", "MSE band-limited", "max ratio"],
            rows,
        ),
        "",
    ]


def _md_speed(sp: dict) -> list[str]:
    rows = [
        [r["volume"], str(r["n"]), r["quality"], f"{r['image'][0]}x{r['image'][1]}",
         _f(r["t_render"], 3), _f(r["t_raycast"], 3), _f(r["speedup"]), _f(r["mse255"])]
        for r in sp["grid"]
    ]  # fmt: skip
    L = [
        "## Run time against error",
        "",
        "Exponential k = 1. Times: median of 3 interleaved runs after one warm-up, "
        "seconds, in the same "
        "run as the ray caster (`render_raycast`: decode + ray cast, default early "
        "exit). MSE x255 against that ray casting (same decoded data).",
        "",
        md_table(
            ["volume", "n", "quality", "image", "render s", "ray cast s", "speed-up", "MSE"],
            rows,
        ),
        "",
    ]
    if sp["large"]:
        L += _md_speed_large(sp["large"])
    return L


def _md_speed_large(large: list) -> list[str]:
    """The large CT at 512^2: CVR against decode + ray casting and the ray caster alone."""
    rows = [
        [
            r["view"],
            str(r["n"]),
            r["quality"]
            + (f", batch_pixels={r['batch_pixels']}" if r.get("batch_pixels") else "")
            + (" (default)" if r["default"] else ""),
            _f(r["pixel_size"], 3),
            _f(r["t_render"]),
            _f(r["t_raycast"]),
            _f(r["speedup"]),
            _f(r.get("t_raycast_raw")),
            _f(r.get("speedup_raw")),
            _f(r["mse255"]),
            _f(r["mse_refmax"]),
            f"{r['peak_render_bytes'] / 2**20:.0f}",
            f"{r['peak_raycast_bytes'] / 2**20:.0f}",
            f"{r['raw_bytes'] / 2**20:.1f}",
            _f(r["stats"].get("t_decode")),
            _f(r["stats"].get("t_project")),
            _f(r["stats"].get("t_composite")),
        ]
        for r in large
    ]
    hdr = [
        "view", "n", "quality", "pixel", "render s", "decode + ray cast s", "speed-up",
        "ray cast s", "vs ray cast", "MSE", "MSE refmax", "peak MiB", "ray cast peak MiB",
        "raw MiB", "decode s", "project s", "composite s",
    ]  # fmt: skip
    r0 = large[0]
    return [
        f"**{r0['volume']}** (index order), image {r0['image'][0]}x{r0['image'][1]}, "
        f"pixel size chosen so the volume fills the image. Goal: default >= 5x "
        f"faster than ray casting at MSE <= {T4_GOAL} (paper Table 4, n=4 "
        "exponential). `decode + ray cast`: what a user of another codec does; "
        "`ray cast`: the ray caster alone on the already decoded volume. Peak memory: "
        "tracemalloc peak during one call (MiB), next to "
        "the raw float32 volume.",
        "",
        md_table(hdr, rows),
        "",
    ]


def _md_inside(ins: dict, run: dict | None) -> list[str]:
    hdr = [
        "tf", "eye", "quality", "render s", "near s", "zones", "decode+RC s", "RC only s",
        "speed-up", "MSE refmax", "peak MiB",
    ]  # fmt: skip
    rows = [
        [
            r["tf"],
            "(" + ", ".join(f"{x:.0f}" for x in r["eye"]) + ")",
            r["quality"],
            _f(r["t_render"], 3),
            _f(r["t_near"], 3),
            r["zones"],
            _f(r["t_raycast"], 3),
            _f(r["t_raycast_raw"], 3),
            _f(r["speedup"]),
            _f(r["mse_refmax"], 3),
            _f(r["peak_render_bytes"] / 2**20, 0),
        ]
        for r in ins["rows"]
    ]
    merged = (
        f" Run {run['date']} (`--part inside`), merged into this report's results." if run else ""
    )
    L = [
        "## Pinhole eye inside the volume",
        "",
        f"headsq_ct resampled to {tuple(ins['shape'])}; the eye inside, 400 px focal "
        "length at 512^2 (a 65-degree view). `core.render.perspective_split`: the near box "
        "(two subcubes around the eye) decoded and ray cast, the rest in depth zones "
        "of layers. Interleaved runs, median; MSE by the reference maximum against "
        "decode + ray casting. Peak traced memory while rendering." + merged,
        "",
        md_table(hdr, rows),
        "",
        f"Raw float32 volume: {ins['raw_bytes'] / 2**20:.0f} MiB.",
        "",
    ]
    return L + _md_next_to(ins.get("next_to") or [])


def _md_next_to(next_to: list) -> list[str]:
    if not next_to:
        return []
    rows = [
        [f"{r['gap']:.0f}", _f(r["depth_ratio"], 1),
         r["case"] + (" (default)" if r.get("default") else ""),
         _f(r["t_render"], 3), _f(r["t_raycast"], 3), _f(r["mse_refmax"], 3)]
        for r in next_to
    ]  # fmt: skip
    return [
        "Eyes in front of the volume's first face along axis 2 (`gap` voxels), the "
        "same focal length, exponential k = 1: the split (`render_split`; the "
        "default once the far face is more than `perspective_split."
        "SPLIT_DEPTH_RATIO` times as far as the near one) against one base plane "
        "through the whole volume (`render_perspective`), both at the `balanced` "
        "settings; interleaved runs, median.",
        "",
        md_table(["gap", "far / near", "case", "render s", "decode+RC s", "MSE refmax"], rows),
        "",
    ]


def _stored_fvr(res: dict) -> dict | None:
    """The FVR comparison of a results file written when it was the ``peers`` part."""
    old = res.get("peers")
    return old if old and "fvr_bytes" in old else None


def _md_peers_pointer(pe: dict) -> list[str]:
    if "fvr_bytes" in pe:
        return []
    return ["## Against VTK", "", "See [peers.md](peers.md) (`--part peers`).", ""]


def _md_fvr(pe: dict) -> list[str]:
    payload = (
        f" and the {pe['compressed_bytes'] / 2**20:.1f} MiB CVR payload"
        if pe.get("compressed_bytes")
        else ""
    )
    rows = [
        [
            r["view"],
            r["method"],
            _f(r["t"], 3),
            _f(r["t_precompute"]) if r.get("t_precompute") is not None else "",
            _f(r["mse_refmax"], 4),
        ]
        for r in pe["rows"]
    ]
    return [
        "## X-ray against whole-volume Fourier volume rendering",
        "",
        f"headsq_ct resampled to {tuple(pe['shape'])}, image "
        f"{pe['image'][0]}x{pe['image'][1]}; one warm-up, then interleaved runs, median. "
        "MSE by the reference maximum against the line integrals of the decoded volume "
        "(quarter-voxel step). FVR (Malzbender 1993, `tests/fvr.py`): the whole "
        "volume's 3-D FFT (2x zero padding unless noted) computed once -- precompute "
        f"time and its {pe['fvr_bytes'] / 2**20:.0f} MiB complex spectrum (2x) beside the "
        f"{pe['raw_bytes'] / 2**20:.0f} MiB raw volume"
        + payload
        + " -- then one trilinear slice and one inverse 2-D FFT per view.",
        "",
        md_table(["view", "method", "render s", "precompute s", "MSE refmax"], rows),
        "",
    ]


def _md_perspective(pr: list) -> list[str]:
    hdr = [
        "camera", "case", "render s", "decode + ray cast s", "ray cast s",
        "vs decode + ray cast", "vs ray cast", "MSE", "plans", "decode s", "project s",
        "composite s",
    ]  # fmt: skip
    rows = [
        [r["camera"], r["case"], _f(r["t"]), _f(r["t_raycast"]), _f(r["t_raycast_raw"]),
         _f(r["t_raycast"] / r["t"]), _f(r["t_raycast_raw"] / r["t"]), _f(r["mse255"]),
         str(r["plans"]), _f(r["t_decode"]), _f(r["t_project"]), _f(r["t_composite"])]
        for r in pr
    ]  # fmt: skip
    return [
        "**Pinhole cameras** (same large volume, n = 8; image 1.1 volume diagonals wide at "
        "the centre; perspective ray casting on the decoded data, with and without the "
        "decode; one warm-up, then interleaved runs, median; stage times from one more "
        "run). `layers`: perspective shear-warp (`core/perspective_shear_warp.py`); "
        '`subcubes`: per-subcube compositing (`compositing="subcubes"`: one '
        "orthographic projection plan per tile of subcubes, `core/placement.py`).",
        "",
        md_table(hdr, rows),
        "",
    ]


def _md_levers(lv: list, res: dict) -> list[str]:
    hdr = [
        "view", "case", "render s", "ray cast s", "vs default", "vs ray cast", "MSE",
        "decode s", "project s", "composite+warp s", "window", "base", "X-ray MSE",
    ]  # fmt: skip
    rows = [
        [
            r["view"],
            r["case"],
            _f(r["t"]),
            _f(r["t_raycast"]),
            _f(r["speedup_vs_default"]),
            _f(r["speedup_vs_raycast"]),
            _f(r["mse255"], 3),
            _f(r["t_decode"]),
            _f(r["t_project"]),
            _f(r["t_composite"]),
            "x".join(str(x) for x in r["window"]),
            "x".join(str(x) for x in r["base"]),
            _f(r["xray_mse_refmax"], 4) if r.get("xray_mse_refmax") is not None else "",
        ]
        for r in lv
        if "t_decode" in r
    ]
    return [
        "**Layer compositing levers** (same large volume, n = 8, `balanced` = "
        f"{levers_window(res)}, "
        f"{levers_slabs(res)} slabs, base spacing "
        f"{PRESETS['balanced'].spacing_factor} x the pixel and at least "
        f"{PRESETS['balanced'].min_spacing} voxel (`pixel spacing`: no floor), slices at "
        f"{PRESETS['balanced'].oversample} x the pixel band; one warm-up, then "
        "interleaved runs, median; stage times from one more run; X-ray MSE by the "
        "reference maximum at the default).",
        "",
        md_table(hdr, rows),
        "",
    ]


def _md_layers(ly: dict) -> list[str]:
    keys = [k for k in ly["thickness"][0] if k not in ("tf", "view")]
    return [
        "## Layer compositing: the measurements behind its settings",
        "",
        "MSE x255 by the reference maximum (as the tests). Thickness: dense 32^3 blobs, "
        "n = 8, k = 1, voxel ray casting as truth; `subcubes` = per-subcube "
        "macro-voxels at `balanced`, `paper` = the paper's scheme.",
        "",
        md_table(
            ["TF", "view", *keys],
            [[r["tf"], r["view"], *(_f(r[k]) for k in keys)] for r in ly["thickness"]],
        ),
        "",
        "Base spacing (x the output pixel): X-ray of a hard-edged 16^3 ball (n = 4) "
        "against trilinear line integrals, and a hot voxel's X-ray image sum over its "
        "mass (n = 8, two views).",
        "",
        md_table(
            ["spacing", "hard ball X-ray MSE"],
            [[_f(r["spacing"]), _f(r["hard ball X-ray"], 3)] for r in ly["spacing"]],
        ),
        "",
        md_table(
            ["spacing", "view", "sum / mass"],
            [[_f(r["spacing"]), r["view"], _f(r["sum / mass"], 4)] for r in ly["hot_voxel"]],
        ),
        "",
        "Skewed, anisotropic view (24^3 blobs, n = 4):",
        "",
        md_table(
            ["TF", "layers", "subcubes"],
            [[r["tf"], _f(r["layers"], 3), _f(r["subcubes"], 3)] for r in ly["skewed"]],
        ),
        "",
    ]


def _md_skips(sk: dict) -> list[str]:
    hdr = [
        "view", "TF", "variant", "baseline s", "variant s", "speed-up", "empty", "offscreen",
        "terminated", "projected", "max |diff|",
    ]  # fmt: skip
    rows = [
        [r["view"], r["tf"], r["switch"], _f(r["t_on"]), _f(r["t_off"]), _f(r["speedup"]),
         str(r["stats_on"]["empty"]), str(r["stats_on"]["offscreen"]),
         str(r["stats_on"]["terminated"]), str(r["stats_on"]["projected"]),
         _f(r["max_diff"], 4)]
        for r in sk["rows"]
    ]  # fmt: skip
    return [
        "## Skips",
        "",
        f"{sk['volume']} {tuple(sk['shape'])}, n = {sk['n']}, "
        f"{100 * sk['empty_fraction']:.0f}% of subcubes empty; view (0.3,0.5,0.81); "
        "`zoom 2x` shows the middle of the framed image at the same pixel size. "
        "Each row: baseline (all skips on) against the variant (the named switch off); "
        "speed-up = variant time / baseline time; the runs of one setting are interleaved, "
        "median of 3. The last row of each opaque block compares the default batch size "
        "against small batches (both all on).",
        "",
        md_table(hdr, rows),
        "",
    ]


# --------------------------------------------------------------------------- fvr


def fvr(quick: bool) -> dict:
    """X-ray time against error next to the classic frequency-domain peer: CVR (from the
    compressed data), whole-volume Fourier volume rendering (:mod:`tests.fvr`, one
    3-D FFT precomputed, one slice per view) with and without precompensation, and the
    spatial line integrals (decode + integrate, integrate only).  MSE by the reference
    maximum (Table 3's normalisation) against the line integrals of the decoded volume at
    a quarter-voxel step."""
    from tests.fvr import WholeVolumeFVR

    shape, side, arr, reps = large_ct(quick)
    cv = encode(arr, 8)
    dens = density(cv)
    xray = TransferFunction("xray")
    t0 = time.perf_counter()
    fvr = {"FVR trilinear": WholeVolumeFVR(dens, precompensate=False)}
    t_pre = time.perf_counter() - t0
    pre = {"FVR trilinear": t_pre}
    for pad in (2, 3):
        name = f"FVR trilinear, precompensated, pad {pad}"
        t0 = time.perf_counter()
        fvr[name] = WholeVolumeFVR(dens, pad=pad, precompensate=True)
        pre[name] = time.perf_counter() - t0
    rows = []
    for view_name in ["(0.3,0.5,0.81)"] if quick else ["(0.3,0.5,0.81)", "<0.48 0.1 0.95>"]:
        v0 = make_view(shape, view_name)
        ps = max(v0.width, v0.height) * 1.0 / side
        v = make_view(shape, view_name, pixel_size=ps, size=(side, side))
        ref = raycast.line_integrals(dens, v, step=0.25)
        fns = {
            "CVR balanced": lambda v=v: render_mod.render(cv, v, xray, quality="balanced"),
            "CVR fast": lambda v=v: render_mod.render(cv, v, xray, quality="fast"),
            "decode + line integrals": lambda v=v: raycast.line_integrals(codec.decode(cv), v),
            "line integrals": lambda v=v: raycast.line_integrals(dens, v),
        }
        for name, f in fvr.items():
            fns[name] = lambda v=v, f=f: f.render(v)
        tm = interleaved(fns, reps, warmup=0 if quick else 1)
        imgs = {
            "CVR balanced": fns["CVR balanced"]().rgba[..., 0],
            "CVR fast": fns["CVR fast"]().rgba[..., 0],
            "decode + line integrals": None,
            "line integrals": raycast.line_integrals(dens, v),
        }
        imgs["decode + line integrals"] = imgs["line integrals"]
        for name, f in fvr.items():
            imgs[name] = f.render(v)
        for name in fns:
            rows.append(
                {
                    "view": view_name,
                    "method": name,
                    "t": tm[name][0],
                    "t_precompute": pre.get(name),
                    "mse_refmax": mse_refmax(imgs[name], ref),
                    "times": tm[name][1],
                }
            )
            log(f"fvr {view_name} {name}: {tm[name][0]:.3f} s MSE {rows[-1]['mse_refmax']:.4f}")
    return {
        "rows": rows,
        "shape": list(shape),
        "image": [side, side],
        "fvr_bytes": fvr["FVR trilinear"].nbytes,
        "raw_bytes": int(np.prod(shape)) * 4,
        "compressed_bytes": _cv_bytes(cv),
    }


#: Pinhole eyes inside the speed parts' volume (index space): (eye, a point it looks at).
INSIDE_EYES = [
    ((64.0, 128.0, 20.0), (64.0, 128.0, 200.0)),  # near a face, along an axis
    ((70.0, 120.0, 128.0), (30.0, 200.0, 60.0)),  # the middle, oblique
]

#: Eyes in front of the volume's first face (axis 2), looking along +axis 2: voxels
#: between the eye and the face.  Their far face is 2.1-86 times as far as the near one.
NEXT_TO_GAPS = (3.0, 15.0, 60.0, 240.0)


def inside(quick: bool) -> dict:
    """Pinhole eyes inside the volume (core.render.perspective_split: near box ray cast, layers
    beyond), against decode + ray casting and the ray caster on the raw volume, the runs
    interleaved; exponential k = 1 and X-ray (k = 0.02).  Then eyes next to the volume
    (``NEXT_TO_GAPS`` voxels in front of it): the split (the default there) against one
    base plane through the whole volume (``perspective_shear_warp.render_perspective``)."""
    shape, side, arr, reps = large_ct(quick)
    cv = encode(arr, 8)
    dens = density(cv)
    scale = np.asarray(shape, float) / np.asarray((128, 256, 256), float)
    out = {"shape": list(shape), "raw_bytes": int(np.prod(shape)) * 4}
    out["next_to"] = _next_to(cv, shape, side, reps, quick)
    rows = []
    for tfk, k in (("exponential", 1.0), ("xray", 0.02)):
        tf = TransferFunction(tfk, k)
        for eye, target in INSIDE_EYES:
            e, t = np.asarray(eye) * scale, np.asarray(target) * scale
            pv = look_at(e, t, side, side, 400.0 * side / 512)
            fns = {
                "raycast": lambda pv=pv, tf=tf: render_mod.render_raycast(cv, pv, tf),
                "raycast raw": lambda pv=pv, tf=tf: raycast.raycast(dens, pv, tf),
            }
            for q in ("fast", "balanced"):
                fns[q] = lambda pv=pv, tf=tf, q=q: render_mod.render(cv, pv, tf, quality=q)
            tm = interleaved(fns, reps, warmup=0 if quick else 1)
            ref = render_mod.render_raycast(cv, pv, tf).rgba[..., 0]
            for q in ("fast", "balanced"):
                res = render_mod.render(cv, pv, tf, quality=q)
                row = {
                    "tf": tfk,
                    "eye": [float(x) for x in e],
                    "image": [side, side],
                    "quality": q,
                    "t_render": tm[q][0],
                    "t_raycast": tm["raycast"][0],
                    "t_raycast_raw": tm["raycast raw"][0],
                    "speedup": tm["raycast"][0] / tm[q][0],
                    "mse_refmax": mse_refmax(res.rgba[..., 0], ref),
                    "t_near": res.stats.t_near,
                    "zones": res.stats.zones,
                    "peak_render_bytes": _peak_mem(fns[q]),
                }
                rows.append(row)
                log(
                    f"inside {tfk} eye {tuple(round(x) for x in e)} {q}: "
                    f"{row['t_render']:.2f} s (decode + ray cast {row['t_raycast']:.2f} s) "
                    f"MSE {row['mse_refmax']:.3f}"
                )
    out["rows"] = rows
    return out


def _next_to(cv, shape, side: int, reps: int, quick: bool) -> list:
    from core.render import perspective_shear_warp as psw

    tf = TransferFunction("exponential", 1.0)
    m = PRESETS["balanced"]
    # what render() gives each path at n = 8, the one base plane capped at one voxel
    split = m.layer_settings(8, "split", False)
    one_plane = dataclasses.replace(m.layer_settings(8, "pinhole-layers", False), max_spacing=1.0)
    radius = render_mod.near_radius(8)

    def split_render(pv):
        return perspective_split.render_split(cv, pv, tf, split, radius=radius, stats={})

    rows = []
    c = (np.asarray(shape, float) - 1) / 2
    for gap in NEXT_TO_GAPS[:2] if quick else NEXT_TO_GAPS:
        g = max(2.0, gap * shape[2] / 256)  # outside the support [-1, N]
        pv = look_at(np.array([c[0], c[1], -g]), np.array([c[0], c[1], c[2]]), side, side,
                     400.0 * side / 512)  # fmt: skip
        fns = {
            "raycast": lambda pv=pv: render_mod.render_raycast(cv, pv, tf),
            "split": lambda pv=pv: split_render(pv),
            "one base plane": lambda pv=pv: psw.render_perspective(cv, pv, tf, one_plane),
        }
        tm = interleaved(fns, reps, warmup=0 if quick else 1)
        ref = render_mod.render_raycast(cv, pv, tf).rgba[..., 0]
        imgs = {
            "split": split_render(pv)[0][..., 0],
            "one base plane": psw.render_perspective(cv, pv, tf, one_plane)[0][..., 0],
        }
        default = render_mod.render(cv, pv, tf).stats.compositing
        for case, img in imgs.items():
            rows.append(
                {
                    "gap": g,
                    "depth_ratio": psw.depth_ratio(pv, shape),
                    "case": case,
                    "default": (case == "split") == (default == "split"),
                    "t_render": tm[case][0],
                    "t_raycast": tm["raycast"][0],
                    "mse_refmax": mse_refmax(img, ref),
                }
            )
            err = rows[-1]["mse_refmax"]
            log(f"next to, gap {g:.0f}: {case} {tm[case][0]:.2f} s MSE {err:.3f}")
    return rows


# --------------------------------------------------------------------------- threads


def threads_part(quick: bool) -> dict:
    """Wall and CPU seconds of ``render`` at each thread count up to the machine's cores
    (at least 1 and 2), interleaved, on bonsai at 512^2 (quick: a 64^3 crop at 128^2),
    orthographic and pinhole, three qualities; and the largest difference between the
    images of different counts (they should agree within float32 rounding: 0)."""
    arr = crop_cube(load("bonsai"), 64) if quick else load("bonsai")
    side, reps = (128, 1) if quick else (512, 5)
    cv = encode(arr, 8)
    tf = TransferFunction("exponential", 1.0)
    counts = sorted({1, 2, *(c for c in (4, 8) if c <= (os.cpu_count() or 1))})
    rows = []
    for camera, view in _peer_views(cv.shape, side).items():
        for q in ("fast", "balanced") if quick else ("fast", "balanced", "high"):
            fns = {
                t: (lambda t=t, v=view, q=q: render_mod.render(cv, v, tf, quality=q, threads=t))
                for t in counts
            }
            tm = interleaved_cpu(fns, reps, warmup=0 if quick else 1)
            imgs = {t: fns[t]().rgba for t in counts}
            diff = max(float(np.abs(imgs[t] - imgs[1]).max()) for t in counts)
            for t in counts:
                rows.append(
                    {
                        "camera": camera,
                        "quality": q,
                        "threads": t,
                        "wall": tm[t][0],
                        "cpu": tm[t][1],
                        "speedup": tm[1][0] / tm[t][0],
                        "max_diff": diff,
                    }
                )
                log(
                    f"threads {camera} {q} x{t}: wall {tm[t][0]:.3f} s cpu {tm[t][1]:.3f} s "
                    f"(x{tm[1][0] / tm[t][0]:.2f}), image difference {diff:.1e}"
                )
    return {"rows": rows, "image": [side, side], "shape": list(arr.shape), "reps": reps}


def interleaved_cpu(fns: dict, reps: int, warmup: int = 1) -> dict:
    """:func:`interleaved` with processor time: ``{name: (median wall s, median CPU s of
    the whole process, [wall times], [CPU times])}``."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall, cpu = {k: [] for k in fns}, {k: [] for k in fns}
    for _ in range(max(1, reps)):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (float(np.median(wall[k])), float(np.median(cpu[k])), wall[k], cpu[k]) for k in fns}


def _md_threads(th: dict) -> list[str]:
    rows = [
        [
            r["camera"],
            r["quality"],
            str(r["threads"]),
            _f(r["wall"], 3),
            _f(r["cpu"], 3),
            _f(r["speedup"]),
            f"{r['max_diff']:.1e}",
        ]
        for r in th["rows"]
    ]
    return [
        "## Worker threads",
        "",
        f"bonsai {tuple(th['shape'])}, n = 8, exponential k = 1, {th['image'][0]}x"
        f"{th['image'][1]}; interleaved runs, medians of {th['reps']}; CPU: the process's "
        "processor time, all threads. Speed-up: wall time at one thread over this one.",
        "",
        md_table(
            [
                "camera",
                "quality",
                "threads",
                "wall s",
                "CPU s",
                "speed-up",
                "max |image - 1 thread|",
            ],
            rows,
        ),
        "",
    ]


# --------------------------------------------------------------------------- peers (VTK)

#: The peers part: volumes, view direction (index space), voxels per pixel of the framed
#: orthographic views, the side of the 512^2 views and the reference's rays and step.
PEER_VOLUMES = ("bonsai", "mni152_t1")
PEER_DIR = (0.3, 0.5, 0.81)
PEER_FRAMINGS = (0.5, 1.0, 2.0, 4.0)
PEER_SIDE = 512
#: Quick mode: volumes block-averaged to at most this many voxels a side, views this wide.
PEER_QUICK_VOXELS = 48
PEER_QUICK_SIDE = 96
PEER_REPS = 5
PEER_REF_SAMPLES = 4
PEER_REF_STEP = 0.25
PEER_QUALITIES = ("fast", "balanced", "high")
#: Transfer functions: exponential at every framing, linear at the 512^2 views.
PEER_TFS = ("exponential", "linear")


def _peer_views(shape, side: int) -> dict:
    """The two ``side`` x ``side`` views of the peers part: orthographic (the volume fitted,
    ``camera.fit_pixel_size``) and a pinhole camera two diagonals away."""
    from core.render.camera import fit_pixel_size

    ps = fit_pixel_size(shape, PEER_DIR, (side, side))
    return {
        "orthographic": orthographic_view(shape, PEER_DIR, size=(side, side), pixel_size=ps),
        "pinhole": framing_camera(shape, PEER_DIR, 2.0, side),
    }


def _peer_cases(shape, quick: bool) -> list[tuple[str, str, object, tuple[str, ...]]]:
    """``(case, camera, view, transfer functions)`` of one volume."""
    side = PEER_QUICK_SIDE if quick else PEER_SIDE
    cases = [(f"{side}x{side}", cam, v, PEER_TFS) for cam, v in _peer_views(shape, side).items()]
    for ps in (2.0,) if quick else PEER_FRAMINGS:
        v = orthographic_view(shape, PEER_DIR, pixel_size=ps)
        cases.append((f"{ps:g} voxel/px", "orthographic", v, PEER_TFS[:1]))
    return cases


def _peer_quick_volume(arr: np.ndarray, side: int = PEER_QUICK_VOXELS) -> np.ndarray:
    """Quick mode's stand-in for a whole volume: block means of ``f^3`` voxels, ``f`` the
    smallest factor that brings every side to at most ``side`` (a remainder of fewer than
    ``f`` voxels is dropped).  Unlike a centre crop it keeps the volume's own borders (air
    for mni152_t1), so the quick MSEs measure what the full run measures; a crop of the
    head's interior is opaque up to its cut faces, where the supersampled trilinear
    reference and CVR's slab model of a density step part most."""
    a = np.asarray(arr, np.float32)
    f = max(1, -(-max(a.shape) // side))
    n = [s // f for s in a.shape]
    a = a[: n[0] * f, : n[1] * f, : n[2] * f]
    return (
        a.reshape(n[0], f, n[1], f, n[2], f)
        .mean(axis=(1, 3, 5), dtype=np.float64)
        .astype(np.float32)
    )


class _VtkPeer:
    """VTK's ``vtkFixedPointVolumeRayCastMapper`` on one volume, offscreen, with CVR's
    emission-absorption model: scalar opacity per unit distance (1 voxel) ``O(D)`` of the
    transfer function and grey colour ``C(D) = D`` at the original values (``D`` the
    normalised density), sample distance 1 voxel, one ray per pixel, default threads.

    The volume is padded by one voxel of the minimum value on every side, as the ray
    caster's trilinear support reaches past the outer voxels (``[-1, N]``).  Index axes
    ``(i0, i1, i2)`` are VTK's ``(z, y, x)``; views map to VTK cameras by
    :meth:`set_view`."""

    def __init__(self, arr: np.ndarray, vmin: float, vrange: float) -> None:
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        import vtk
        from vtk.util import numpy_support

        self.vtk = vtk
        pad = np.pad(np.asarray(arr, np.float32), 1, constant_values=float(vmin))
        img = vtk.vtkImageData()
        img.SetDimensions(pad.shape[2], pad.shape[1], pad.shape[0])
        img.SetOrigin(-1.0, -1.0, -1.0)
        img.SetSpacing(1.0, 1.0, 1.0)
        img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(pad.ravel(), deep=True))
        self.mapper = vtk.vtkFixedPointVolumeRayCastMapper()
        self.mapper.SetInputData(img)
        self.mapper.SetSampleDistance(1.0)
        self.mapper.SetImageSampleDistance(1.0)
        self.mapper.AutoAdjustSampleDistancesOff()
        self.threads = self.mapper.GetNumberOfThreads()
        self.prop = vtk.vtkVolumeProperty()
        self.prop.SetInterpolationTypeToLinear()
        self.prop.ShadeOff()
        self.prop.SetScalarOpacityUnitDistance(1.0)
        self.volume = vtk.vtkVolume()
        self.volume.SetMapper(self.mapper)
        self.volume.SetProperty(self.prop)
        self.ren = vtk.vtkRenderer()
        self.ren.SetBackground(0.0, 0.0, 0.0)
        self.ren.AddVolume(self.volume)
        self.win = vtk.vtkRenderWindow()
        self.win.SetOffScreenRendering(1)
        self.win.AddRenderer(self.ren)
        self.vmin, self.vrange = float(vmin), float(vrange)
        self.diag = float(np.linalg.norm(arr.shape))
        self.window_class = self.win.GetClassName()

    def set_tf(self, tf: TransferFunction, points: int = 257) -> None:
        """Opacity and colour as piecewise-linear functions of the original value."""
        vtk = self.vtk
        d = np.linspace(0.0, 1.0, points, dtype=np.float32)
        op = tf.opacity(d)
        otf, ctf = vtk.vtkPiecewiseFunction(), vtk.vtkColorTransferFunction()
        for di, oi in zip(d, np.asarray(op, np.float64), strict=True):
            v = self.vmin + float(di) * self.vrange
            otf.AddPoint(v, float(oi))
            ctf.AddRGBPoint(v, float(di), float(di), float(di))
        self.prop.SetScalarOpacity(otf)
        self.prop.SetColor(ctf)

    def set_view(self, view) -> None:
        """A VTK camera that sees what ``view`` sees (orthographic or pinhole), and the
        window at the view's size."""
        cam = self.ren.GetActiveCamera()
        W, H = view.width, view.height
        xyz = lambda p: (float(p[2]), float(p[1]), float(p[0]))  # noqa: E731 - index -> VTK
        if isinstance(view, PerspectiveView):
            K = view.pixel_to_ray
            fwd = K @ np.array([W / 2.0, H / 2.0, 1.0])
            down = K[:, 1] / np.linalg.norm(K[:, 1])
            focal = np.linalg.norm(fwd) / np.linalg.norm(K[:, 1])  # pixels
            cam.ParallelProjectionOff()
            cam.SetPosition(*xyz(view.eye))
            cam.SetFocalPoint(*xyz(view.eye + fwd))
            # look_at's image right is forward x up in the (left-handed) index frame: in
            # VTK's right-handed frame that is a mirror image, which a camera whose up is
            # the image's down (and rows read bottom first) reproduces
            cam.SetViewUp(*xyz(down))
            cam.SetViewAngle(float(np.degrees(2 * np.arctan(H / 2.0 / focal))))
            self.top_first = False
        else:
            M = view.pixel_to_index
            centre = M[:3] @ np.array([W / 2.0, H / 2.0, 0.0, 1.0])
            d = M[:3, 2] / np.linalg.norm(M[:3, 2])
            ps = float(np.linalg.norm(M[:3, 1]))
            far = 4.0 * self.diag
            cam.ParallelProjectionOn()
            cam.SetPosition(*xyz(centre - far * d))
            cam.SetFocalPoint(*xyz(centre))
            cam.SetViewUp(*xyz(-M[:3, 1] / ps))
            cam.SetParallelScale(H * ps / 2.0)
            self.top_first = True
        self.ren.ResetCameraClippingRange()
        self.win.SetSize(W, H)

    def render(self) -> None:
        self.win.Render()

    def image(self) -> np.ndarray:
        """The last render's colour, float (H, W, 3) in [0, 1], rows as the view's."""
        vtk = self.vtk
        from vtk.util import numpy_support

        grab = vtk.vtkWindowToImageFilter()
        grab.SetInput(self.win)
        grab.SetInputBufferTypeToRGB()
        grab.ReadFrontBufferOff()
        grab.Update()
        out = grab.GetOutput()
        w, h, _ = out.GetDimensions()
        rgb = numpy_support.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, 3)
        return (rgb[::-1] if self.top_first else rgb).astype(np.float64) / 255.0


def _peak_rss(fn) -> float:
    """Peak resident memory of the process above its level before ``fn()`` (bytes), read
    from ``/proc/self/statm`` every 2 ms by a sampling thread (VTK's allocations included,
    which ``tracemalloc`` does not see); nan where /proc is not available."""
    import threading

    page = os.sysconf("SC_PAGE_SIZE")

    def rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page

    try:
        base = rss()
    except OSError:
        fn()
        return float("nan")
    peak, stop = [base], threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss())
            stop.wait(0.002)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        fn()
    finally:
        stop.set()
        t.join()
    return float(max(peak[0], rss()) - base)


def _peer_reference(name: str, case: str, tfk: str, dens: np.ndarray, view, tf) -> np.ndarray:
    """The supersampled ray cast of the original volume (``PEER_REF_SAMPLES``^2 rays per
    pixel, step ``PEER_REF_STEP``), cached under results/tmp/ by volume, case, camera,
    transfer function and view matrix (it takes minutes)."""
    tmp = results_dir(ROOT / "results" / "tmp")
    cam = "pinhole" if isinstance(view, PerspectiveView) else "orthographic"
    key = f"{name}_{case}_{cam}_{tfk}_{PEER_REF_SAMPLES}x{PEER_REF_STEP:g}".replace(" ", "_")
    path = tmp / f"peers_ref_{key.replace('/', '_')}.npz"
    M = view.pixel_to_index if isinstance(view, View) else view.pixel_to_ray
    if path.is_file():
        with np.load(path) as z:
            if (
                z["M"].shape == M.shape
                and np.allclose(z["M"], M)
                and z["img"].shape[:2] == (view.height, view.width)
            ):
                return z["img"]
    t0 = time.perf_counter()
    img = raycast.supersampled(dens, view, tf, PEER_REF_SAMPLES, step=PEER_REF_STEP)
    np.savez(path, img=img, M=M)
    log(f"peers reference {name} {case} {tfk}: {time.perf_counter() - t0:.0f} s")
    return img


def _peer_renderers(cv, dens_dec: np.ndarray, vtk_peer: _VtkPeer, view, tf) -> dict:
    """The timed callables of one case, each returning its image (H, W, channel 0)."""
    fns = {"VTK": vtk_peer.render}
    for q in PEER_QUALITIES:
        fns[f"CVR {q}"] = lambda q=q: render_mod.render(cv, view, tf, quality=q)
    fns["decode + ray cast"] = lambda: render_mod.render_raycast(cv, view, tf)
    fns["ray cast"] = lambda: raycast.raycast(dens_dec, view, tf)
    return fns


def _peer_images(fns: dict, vtk_peer: _VtkPeer) -> dict:
    """Grey images (channel 0, premultiplied, [0, 1]) of every renderer of one case."""
    imgs = {}
    for k, fn in fns.items():
        if k == "VTK":
            fn()
            imgs[k] = vtk_peer.image()[..., 0]
        elif k == "decode + ray cast":
            continue
        else:
            out = fn()
            imgs[k] = (out if isinstance(out, np.ndarray) else out.rgba)[..., 0]
    imgs["decode + ray cast"] = imgs["ray cast"]  # the same ray caster on the same decode
    return imgs


def _framing_offset(a: np.ndarray, b: np.ndarray) -> list[float]:
    """Column and row offset (pixels) between the intensity centroids of two images."""
    out = []
    for img in (a, b):
        w = np.asarray(img, np.float64)
        r, c = np.indices(w.shape)
        tot = max(w.sum(), 1e-30)
        out.append(((w * c).sum() / tot, (w * r).sum() / tot))
    return [float(out[0][0] - out[1][0]), float(out[0][1] - out[1][1])]


def _peer_case(name, arr, cv, dens_dec, vtk_peer, case, camera, view, tfk, reps, quick) -> list:
    """Rows of one volume, view and transfer function: every renderer's time, CPU, peak
    memory (512^2 views) and MSE against the reference."""
    tf = TransferFunction(tfk, 1.0)
    dens = (
        (np.asarray(arr, np.float32) - np.float32(cv.value_min)) / np.float32(cv.value_range)
    ).astype(np.float32)
    ref = _peer_reference(name, case, tfk + ("_quick" if quick else ""), dens, view, tf)[..., 0]
    vtk_peer.set_tf(tf)
    vtk_peer.set_view(view)
    fns = _peer_renderers(cv, dens_dec, vtk_peer, view, tf)
    tm = interleaved_cpu(fns, reps, warmup=1)
    imgs = _peer_images(fns, vtk_peer)
    with_mem = "voxel/px" not in case and not quick  # the 512^2 views
    rows = []
    for k in fns:
        row = {
            "volume": name,
            "case": case,
            "camera": camera,
            "tf": tfk,
            "image": [view.width, view.height],
            "renderer": k,
            "t": tm[k][0],
            "cpu": tm[k][1],
            "t_vtk": tm["VTK"][0],
            "ratio_vtk": tm[k][0] / tm["VTK"][0],
            "mse": mse255(imgs[k], ref),
            "times": tm[k][2],
            "peak_bytes": _peak_rss(fns[k]) if with_mem else None,
        }
        if k == "VTK":
            row["mse_vs_cvr"] = mse255(imgs[k], imgs["CVR balanced"])
            row["mse_vs_raycast"] = mse255(imgs[k], imgs["ray cast"])
            row["framing_offset_px"] = _framing_offset(imgs[k], imgs["CVR balanced"])
        rows.append(row)
        log(
            f"peers {name} {case} {camera} {tfk} {k}: {row['t']:.3f} s "
            f"({row['ratio_vtk']:.2f}x VTK) cpu {row['cpu']:.3f} s MSE {row['mse']:.2f}"
        )
    return rows


def peers(quick: bool) -> dict:
    """CVR against VTK's CPU ray caster (module docstring, ``peers``): per volume and case
    (the 512^2 orthographic and pinhole views, and orthographic views framed at
    ``PEER_FRAMINGS`` voxels per pixel along ``PEER_DIR``), every renderer's median wall
    time of ``PEER_REPS`` interleaved runs after one warm-up, its median CPU seconds (the
    process's, all threads), its peak resident memory above the process's level (512^2
    views) and its MSE (0..255) against ``PEER_REF_SAMPLES``^2 rays per pixel at step
    ``PEER_REF_STEP`` through the original volume.  Quick: the volumes block-averaged to at
    most ``PEER_QUICK_VOXELS`` a side (:func:`_peer_quick_volume`), views of
    ``PEER_QUICK_SIDE``^2 and the 2 voxels per pixel framing, one timed run."""
    try:
        import vtk
    except ImportError:
        log("peers: VTK is not installed (pip install vtk): part skipped")
        return {"skipped": "VTK is not installed (pip install vtk)"}
    reps = 1 if quick else PEER_REPS
    rows, volumes = [], {}
    for name in PEER_VOLUMES:
        arr = _peer_quick_volume(load(name)) if quick else load(name)
        cv = encode(arr, 8)
        dens_dec = density(cv)
        vtk_peer = _VtkPeer(arr, cv.value_min, cv.value_range)
        volumes[name] = {
            "shape": list(arr.shape),
            "compressed_bytes": _cv_bytes(cv),
            "vtk_threads": vtk_peer.threads,
            "vtk_window": vtk_peer.window_class,
        }
        for case, camera, view, tfs in _peer_cases(arr.shape, quick):
            for tfk in tfs:
                rows += _peer_case(
                    name, arr, cv, dens_dec, vtk_peer, case, camera, view, tfk, reps, quick
                )
    return {
        "rows": rows,
        "volumes": volumes,
        "reps": reps,
        "vtk": vtk.vtkVersion.GetVTKVersion(),
        "ref": [PEER_REF_SAMPLES, PEER_REF_STEP],
        "threads": render_mod.RenderOptions().resolved().threads,
    }


def peers_report(res: dict, cmd: str, plot: str | None) -> str:
    """``peers.md``: the command, the machine, the goals and one table per volume."""
    pe = res["peers"]
    if "skipped" in pe:
        return f"# CVR against VTK's CPU ray caster\n\nCommand: `{cmd}`\n\n{pe['skipped']}.\n"
    L = [
        f"# CVR against VTK's CPU ray caster{' (quick mode)' if res.get('quick') else ''}",
        "",
        "Command (writes this file, `peers.json` and `peers.png`):",
        "",
        f"    {cmd}",
        "",
        f"Run {res['date']}, {res['seconds']:.0f} s; git revision in `peers.json`. VTK "
        f"{pe['vtk']} `vtkFixedPointVolumeRayCastMapper`, offscreen "
        f"({next(iter(pe['volumes'].values()))['vtk_window']}, Mesa software GL), its "
        f"default {next(iter(pe['volumes'].values()))['vtk_threads']} threads, sample "
        "distance 1 voxel, one ray per pixel, scalar opacity unit distance 1 voxel, "
        "opacity `O(D)` and grey colour `C(D) = D` of CVR's transfer function (k = 1) at "
        "257 points, trilinear interpolation, no shading; its volume is padded by one "
        "voxel of the minimum value (the ray caster's trilinear support). CVR: "
        f"`EncodeSettings(block=8, psnr={PSNR})`, {pe['threads']} worker threads. 'decode + "
        "ray cast': `render_raycast` (decode, then CVR's NumPy ray caster at step 1); 'ray "
        "cast': the ray caster alone on the decoded volume.",
        "",
        f"Times: medians of {pe['reps']} interleaved runs after one warm-up, in one run; "
        "'x VTK' is the ratio of the medians. CPU: the process's processor time (all "
        "threads) per render, median. Peak: resident memory above the process's level "
        "while rendering (sampled every 2 ms; 512x512 views only). MSE: the grey channel "
        "(premultiplied, 0..255 scale) against "
        f"{pe['ref'][0]}x{pe['ref'][0]} rays per pixel at step {pe['ref'][1]} voxel through "
        "the original volume (compression error included); VTK's 8-bit framebuffer adds "
        "about 0.08 of rounding.",
        "",
        "Goals: CVR's default (`balanced`) at most 1.0x VTK's time, `fast` at "
        "most 0.5x, MSE at most 7.07 exponential / 9.13 linear.",
        "",
        "Reading the MSE column: `fast` composites one macro-voxel per layer of 8-voxel "
        "subcubes (`layer_slabs=1`, the paper's n^3 macro-voxel), so its error grows with "
        "the opacity a ray gathers in 8 voxels; `balanced` cuts every layer into slabs of "
        "at most 2 voxels. The framed views at 2 and 4 voxels per pixel alias for the "
        "renderers that cast one ray per pixel (VTK, the ray caster), which the "
        "supersampled reference does not.",
        "",
        *(
            [
                f"Quick mode: the volumes block-averaged to at most {PEER_QUICK_VOXELS} "
                f"voxels a side, {PEER_QUICK_SIDE}x{PEER_QUICK_SIDE} views and the 2 voxels "
                "per pixel framing, one timed run: a smoke test, not the measurement.",
                "",
            ]
            if res.get("quick")
            else []
        ),
        "Machine:",
        "",
        machine_md(res["machine"]),
        "",
    ]
    for name, vol in pe["volumes"].items():
        L += _md_peers_volume(name, vol, [r for r in pe["rows"] if r["volume"] == name])
    L += _md_peers_vtk(pe["rows"])
    if plot:
        L += [f"![{plot}]({plot})", ""]
    return "\n".join(L)


def _md_peers_volume(name: str, vol: dict, rows: list) -> list[str]:
    out = []
    for r in rows:
        peak = r.get("peak_bytes")
        out.append(
            [
                r["case"],
                r["camera"],
                r["tf"],
                f"{r['image'][0]}x{r['image'][1]}",
                r["renderer"],
                _f(r["t"], 3),
                _f(r["ratio_vtk"]),
                _f(r["cpu"], 3),
                "" if peak is None else f"{peak / 2**20:.0f}",
                _f(r["mse"]),
            ]
        )
    head = [
        "case",
        "camera",
        "tf",
        "image",
        "renderer",
        "time s",
        "x VTK",
        "CPU s",
        "peak MiB",
        "MSE",
    ]
    return [f"## {name} {tuple(vol['shape'])}", "", md_table(head, out), ""]


def _md_peers_vtk(rows: list) -> list[str]:
    """How close VTK's image is to CVR's and to the ray caster's, and their framing."""
    out = []
    for r in rows:
        if r["renderer"] != "VTK":
            continue
        dx, dy = r["framing_offset_px"]
        out.append(
            [
                r["volume"],
                r["case"],
                r["camera"],
                r["tf"],
                _f(r["mse_vs_cvr"]),
                _f(r["mse_vs_raycast"]),
                f"{dx:+.2f}, {dy:+.2f}",
            ]
        )
    head = [
        "volume",
        "case",
        "camera",
        "tf",
        "MSE VTK-CVR balanced",
        "MSE VTK-ray cast",
        "centroid offset VTK-CVR (col, row px)",
    ]
    return ["## VTK against CVR", "", md_table(head, out), ""]


def _plot_peers(res: dict, out: Path, suffix: str) -> str | None:
    """``peers.png``: time against MSE of every renderer, one panel per volume."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    pe = res["peers"]
    if "skipped" in pe:
        return None
    names = list(pe["volumes"])
    fig, axes = plt.subplots(1, len(names), figsize=(6.0 * len(names), 4.8), squeeze=False)
    renderers = list(dict.fromkeys(r["renderer"] for r in pe["rows"]))
    marks = dict(zip(renderers, "*osD^vx", strict=False))
    for ax, name in zip(axes[0], names, strict=True):
        for k in renderers:
            rs = [r for r in pe["rows"] if r["volume"] == name and r["renderer"] == k]
            ax.scatter(
                [r["t"] for r in rs],
                [max(r["mse"], 1e-3) for r in rs],
                label=k,
                marker=marks[k],
                alpha=0.8,
            )
        for goal, lab in ((7.07, "7.07"), (9.13, "9.13")):
            ax.axhline(goal, color="grey", lw=0.6, ls=":")
            ax.text(ax.get_xlim()[0], goal, f" MSE {lab}", fontsize=7, va="bottom")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("render time (s, median)")
        ax.set_ylabel("MSE against the supersampled reference (0..255)")
        ax.set_title(f"{name}: every case (framings, 512^2, pinhole, tf)")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(
        f"CVR against VTK {pe['vtk']} fixed-point ray caster; {res['command']}", fontsize=7
    )
    fig.tight_layout()
    name = f"peers{suffix}.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


PARTS = {
    "table3": table3,
    "table4": table4,
    "analysis": analysis,
    "speed": speed,
    "skips": skips,
    "layers": layers,
    "fvr": fvr,
    "inside": inside,
    "threads": threads_part,
    "peers": peers,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny subset (seconds)")
    ap.add_argument("--part", default="all", choices=[*PARTS, "all"])
    ap.add_argument("--out", default=str(ROOT / "results" / "render"))
    ap.add_argument(
        "--report-only", action="store_true", help="rebuild report and plots from the JSON"
    )
    args = ap.parse_args(argv)
    out = results_dir(args.out)
    suffix = "_quick" if args.quick else ""
    tag = "" if args.part == "all" else f"_{args.part}"
    if args.report_only:
        if args.part == "peers":
            res = json.loads((out / f"peers{suffix}.json").read_text())
            _write_peers(res, out, suffix, res.get("command", "?"), write_json_too=False)
            return 0
        res = json.loads((out / f"results{tag}{suffix}.json").read_text())
        plots = _plots(res, out, tag + suffix)
        (out / f"report{tag}{suffix}.md").write_text(
            report(res, res.get("command", "?"), plots, args.quick)
        )
        log(f"rebuilt {out}/report{tag}{suffix}.md")
        return 0
    t0 = time.perf_counter()
    res = {
        "machine": machine_info(),
        "git": git_state(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "quick": args.quick,
    }
    for name, fn in PARTS.items():
        if args.part in (name, "all"):
            res[name] = fn(args.quick)
    res["seconds"] = time.perf_counter() - t0
    cmd = ".venv/bin/python -m benchmarks render" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:])
    )
    res["command"] = cmd
    if "peers" in res:  # its own files: peers.md, peers.json, peers.png
        _write_peers(res, out, suffix, cmd)
        if args.part == "peers":
            return 0
    write_json(out / f"results{tag}{suffix}.json", res)
    plots = _plots(res, out, tag + suffix)
    (out / f"report{tag}{suffix}.md").write_text(report(res, cmd, plots, args.quick))
    log(f"wrote {out}/report{tag}{suffix}.md in {res['seconds']:.1f} s")
    return 0


def _write_peers(res: dict, out: Path, suffix: str, cmd: str, write_json_too: bool = True) -> None:
    """``peers{suffix}.json``, ``.md`` and ``.png`` of a run holding the peers part."""
    keep = {k: res[k] for k in ("machine", "git", "date", "quick", "seconds", "peers")}
    keep["command"] = cmd
    if write_json_too:
        write_json(out / f"peers{suffix}.json", keep)
    plot = _plot_peers(keep, out, suffix)
    (out / f"peers{suffix}.md").write_text(peers_report(keep, cmd, plot))
    log(f"wrote {out}/peers{suffix}.md")


if __name__ == "__main__":
    raise SystemExit(main())
