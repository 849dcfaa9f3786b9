"""Scaling of render time and peak memory: CVR against ray casting.

    python -m benchmarks.bench_scaling [--quick] [--part volume|image|empty|large|dask|all]
        [--sides 64 128 ...] [--out results/scaling]

Synthetic CT-like phantoms (a smooth head-sized blob with a hard-edged shell and empty space
around it), one oblique view (exponential opacity), rendered three ways in the same run: CVR
straight from the compressed data, the ground-truth ray caster on the raw volume, and
decode-then-ray-cast (what a user of any other codec does).  Medians of several runs after
a warm-up, peak traced memory (``tracemalloc``) of each, the raw volume size beside it, the
MSE against the ray caster, and the fitted exponent of time against the swept quantity.
Parts:

* ``volume``: phantom side 64 .. 512 at a 512x512 image (pixel = max(1 voxel, side * 1.8 /
  512));
* ``image``: a 256^3 phantom at 128^2 .. 2048^2, the image always holding the volume (so the
  pixel shrinks as the image grows);
* ``empty``: a 256^3 phantom with a growing fraction of its subcubes made empty (whole
  subcube slabs along axis 0 set to zero), 512x512;
* ``large``: one 1024^3 run that does not fit the old way (:mod:`benchmarks.bench_large`):
  encoded and rendered under a memory limit that decode + ray casting cannot run in;
* ``zoom``: zoomed-out views (1 to 9 voxels per pixel) of the 256^3 phantom and of MNI T1
  (when the shared data is there), exponential and X-ray, every quality preset and two
  alternatives (a base plane at the pixel for opacity; the stored subcubes, no coarse
  levels, for X-ray), against a 4x4-supersampled ray casting (the antialiased image) and
  the plain one.

* ``dask``: encode and render on 2 local Dask workers against one single-threaded process
  (:mod:`benchmarks.bench_dask`, its own ``dask.md``; not part of ``all``).

Each part writes ``<part>.json``; ``report.md`` holds every part measured so far.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import tracemalloc
from functools import partial
from pathlib import Path

import numpy as np

from benchmarks.common import load_shared
from core import codec
from core.format import cvrfile
from core.render import pipeline as render
from core.render import raycast
from core.render.camera import orthographic_view
from core.render.transfer import TransferFunction
from core.volume import as_volume

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("volume", "image", "empty", "large", "zoom")
N = 8


def phantom(side: int, out: np.ndarray | None = None, rows: int = 32) -> np.ndarray:
    """A CT-like test volume: soft blob, hard-edged shell, empty corners (uint8 range).

    Computed ``rows`` planes of axis 0 at a time into ``out`` (default: a new array), so a
    memory-mapped ``out`` larger than memory can be filled.
    """
    if out is None:
        out = np.empty((side, side, side), dtype=np.uint8)
    g1 = (np.arange(side, dtype=np.float32) / side - np.float32(0.5))[None, :, None]
    g2 = (np.arange(side, dtype=np.float32) / side - np.float32(0.5))[None, None, :]
    for z in range(0, side, rows):
        g0 = np.arange(z, min(z + rows, side), dtype=np.float32) / side - np.float32(0.5)
        g0 = g0[:, None, None]
        r = np.sqrt(g0**2 + g1**2 + g2**2)
        vol = 120 * np.exp(-((r / 0.25) ** 2)) + 200 * ((r > 0.3) & (r < 0.34))
        vol += 40 * np.sin(g0 * 40) * np.exp(-((r / 0.2) ** 2))
        out[z : z + rows] = np.clip(vol, 0, 255).astype(np.uint8)
    return out


def _measure(fn, reps: int):
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    tracemalloc.start()
    try:
        fn()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return float(np.median(times)), peak, out


def _mse(img: np.ndarray, ref: np.ndarray) -> float:
    """MSE of the first channel, both scaled to 0..255 by the reference's maximum."""
    return float(np.mean(((img[..., 0] - ref[..., 0]) * 255 / max(ref[..., 0].max(), 1e-9)) ** 2))


def _three_ways(arr: np.ndarray, cv, view, reps: int) -> dict:
    """CVR, ray cast (raw) and decode + ray cast on one view: times, peaks, MSE."""
    tf = TransferFunction("exponential", 1.0)
    dens = (arr.astype(np.float32) - cv.value_min) / max(cv.value_range, 1e-30)
    t_cvr, m_cvr, res = _measure(lambda: render.render(cv, view, tf), reps)
    t_rc, m_rc, ref = _measure(lambda: raycast.raycast(dens, view, tf), reps)

    def decode_then_raycast():
        d = (codec.decode(cv) - np.float32(cv.value_min)) / np.float32(max(cv.value_range, 1e-30))
        return raycast.raycast(d, view, tf)

    t_dr, m_dr, _ = _measure(decode_then_raycast, reps)
    mse = _mse(res.rgba, ref)
    return {
        "voxels": int(arr.size),
        "raw_MB": arr.nbytes / 1e6,
        "cvr_MB": len(cvrfile.to_bytes(cv)) / 1e6,
        "image": [view.width, view.height],
        "pixel_size": float(np.linalg.norm(view.pixel_to_index[:3, 0])),
        "t_cvr": t_cvr,
        "t_raycast": t_rc,
        "t_decode_raycast": t_dr,
        "peak_cvr_MB": m_cvr / 1e6,
        "peak_raycast_MB": m_rc / 1e6,
        "peak_decode_raycast_MB": m_dr / 1e6,
        "mse": mse,
        "empty_fraction": float(cv.empty.mean()),
        "projected": int(res.stats.projected),
    }


def _encode(arr):
    return codec.encode(as_volume(arr), codec.EncodeSettings(block=N))


VIEW_DIR = (0.3, 0.5, 0.8)
IMAGE = 512


def cube_view(side: int):
    """The volume and empty-space parts' view of a side^3 phantom: 512x512, the pixel
    max(1 voxel, side * 1.8 / 512)."""
    return orthographic_view(
        (side,) * 3, VIEW_DIR, size=(IMAGE, IMAGE), pixel_size=max(1.0, side * 1.8 / IMAGE)
    )


def part_volume(sides, reps):
    rows = []
    for side in sides:
        arr = phantom(side)
        rows.append({"side": side} | _three_ways(arr, _encode(arr), cube_view(side), reps))
        print(json.dumps(rows[-1]), flush=True)
    return rows, "voxels"


def part_image(side, sizes, reps):
    arr = phantom(side)
    cv = _encode(arr)
    rows = []
    for s in sizes:
        view = orthographic_view(arr.shape, (0.3, 0.5, 0.8), size=(s, s), pixel_size=side * 1.8 / s)
        rows.append({"side": side, "size": s, "pixels": s * s} | _three_ways(arr, cv, view, reps))
        print(json.dumps(rows[-1]), flush=True)
    return rows, "pixels"


def part_empty(side, fractions, reps):
    base = phantom(side)
    slabs = side // N
    rows = []
    for f in fractions:
        arr = base.copy()
        k = int(round(f * slabs))
        arr[: k * N] = 0  # whole subcube slabs along axis 0: those subcubes are empty
        row = {"side": side, "zeroed_fraction": k / slabs} | _three_ways(
            arr, _encode(arr), cube_view(side), reps
        )
        row["nonempty_fraction"] = 1.0 - row["empty_fraction"]
        rows.append(row)
        print(json.dumps(rows[-1]), flush=True)
    return rows, "nonempty_fraction"


ZOOM_PIXELS = (1.0, 2.0, 4.5, 9.0)
ZOOM_VIEW = (0.3, 0.5, 0.81)


def _preset(quality: str, max_spacing: float, lod_ratio: float) -> render.QualityPreset:
    """``quality``'s preset with another base-plane cap (voxels) and coarse-level ratio."""
    return dataclasses.replace(
        render.QUALITY_PRESETS[quality], max_spacing=max_spacing, lod_ratio=lod_ratio
    )


def part_zoom(quick: bool, reps: int):
    """Zoomed-out views: time and MSE against supersampled and plain ray casting."""
    vols = [("phantom", phantom(48 if quick else 256).astype(np.float32))]
    mni = None if quick else load_shared("mni152_t1")
    if mni is not None:
        vols.append(("MNI T1", np.asarray(mni, np.float32)))
    else:
        print("zoom: MNI T1 not found (set CVR_SHARED_DATA); phantom only", flush=True)
    ss = 2 if quick else 4
    rows = []
    for name, arr in vols:
        cv = _encode(arr)
        dens = (arr - np.float32(cv.value_min)) / np.float32(max(cv.value_range, 1e-30))
        diag = float(np.linalg.norm(arr.shape))
        for kind in ("exponential", "xray"):
            tf = TransferFunction(kind, 1.0)
            for ps in ZOOM_PIXELS[:2] if quick else ZOOM_PIXELS:
                size = int(np.ceil(diag / ps))
                view = orthographic_view(arr.shape, ZOOM_VIEW, size=(size, size), pixel_size=ps)
                ref = raycast.supersampled(dens, view, tf, ss)
                t_rc, _, point = _measure(partial(raycast.raycast, dens, view, tf), reps)
                base = {"volume": name, "shape": list(arr.shape), "tf": kind, "pixel": ps,
                        "size": size, "t_raycast": t_rc}  # fmt: skip
                rows.append(base | {"method": "ray cast", "t": t_rc, "mse_ss": _mse(point, ref),
                                    "mse_rc": 0.0})  # fmt: skip
                if kind == "xray":
                    methods = [("balanced", "balanced", None), ("balanced, stored subcubes",
                               "balanced", (np.inf, 0.0))]  # fmt: skip
                else:
                    methods = [(q, q, None) for q in ("fast", "balanced", "high")]
                    methods.append(("balanced, plane at the pixel", "balanced", (np.inf, 0.0)))
                for label, q, alt in methods:
                    preset = _preset(q, *alt) if alt else q
                    t, _, res = _measure(partial(render.render, cv, view, tf, quality=preset), reps)
                    rows.append(base | {
                        "method": label, "t": t, "mse_ss": _mse(res.rgba, ref),
                        "mse_rc": _mse(res.rgba, point), "level": res.stats.level or 1,
                        "spacing": res.stats.spacing,
                    })  # fmt: skip
                    print(json.dumps(rows[-1]), flush=True)
    return rows, "pixel"


def _zoom_table(data: dict) -> list[str]:
    L = [
        "| volume | TF | voxels / pixel | image | method | level | base spacing | time s "
        "| vs ray cast | MSE vs 4x4 supersampled ray cast | MSE vs ray cast |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        sp = r.get("spacing")
        L.append(
            f"| {r['volume']} | {r['tf']} | {r['pixel']:g} | {r['size']}^2 | {r['method']} | "
            f"{r.get('level', '')} | {'' if sp is None else f'{sp:.2f}'} | {r['t']:.3f} | "
            f"{r['t_raycast'] / r['t']:.2f}x | {r['mse_ss']:.2f} | {r['mse_rc']:.2f} |"
        )
    return L + [""]


def _fit(rows, key):
    ok = [r for r in rows if r[key] > 0]
    if len(ok) < 2:
        return {}
    x = np.log([r[key] for r in ok])
    return {
        k: float(np.polyfit(x, np.log([r[k] for r in ok]), 1)[0])
        for k in ("t_cvr", "t_raycast", "t_decode_raycast")
    }


def _table(part: str, data: dict) -> list[str]:
    rows, key, fit = data["rows"], data["key"], data["exponents"]
    first = {"volume": "side", "image": "image", "empty": "empty subcubes"}[part]
    L = [
        f"| {first} | raw MB | .cvr MB | CVR s | ray cast s | decode + ray cast s "
        "| CVR vs ray cast | CVR vs decode+rc | peak CVR MB | peak ray cast MB "
        "| peak decode+rc MB | MSE vs ray cast |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lead = {
            "volume": f"{r.get('side')}^3",
            "image": f"{r.get('size')}^2 (pixel {r['pixel_size']:.2f})",
            "empty": f"{100 * r['empty_fraction']:.0f} %",
        }[part]
        L.append(
            f"| {lead} | {r['raw_MB']:.1f} | {r['cvr_MB']:.2f} | {r['t_cvr']:.2f} | "
            f"{r['t_raycast']:.2f} | {r['t_decode_raycast']:.2f} | "
            f"{r['t_raycast'] / r['t_cvr']:.2f}x | {r['t_decode_raycast'] / r['t_cvr']:.2f}x | "
            f"{r['peak_cvr_MB']:.0f} | {r['peak_raycast_MB']:.0f} | "
            f"{r['peak_decode_raycast_MB']:.0f} | {r['mse']:.1f} |"
        )
    if fit:
        L += [
            "",
            f"Fitted exponent of time against {key.replace('_', ' ')}: "
            + ", ".join(f"{k} {e:.2f}" for k, e in fit.items()),
        ]
    return L + [""]


HEAD = {
    "volume": "Render time and peak memory against volume size (512x512 image, pixel = max(1 "
    "voxel, side * 1.8 / 512))",
    "image": "Against image size (the image holds the volume; pixel = side * 1.8 / size voxels)",
    "empty": "Against the fraction of empty subcubes (whole subcube slabs zeroed along axis 0; "
    "512x512)",
    "large": "One run that does not fit the old way (`python -m benchmarks.bench_large`)",
    "zoom": "Zoomed-out views: accuracy against an antialiased reference (view (0.3, 0.5, "
    "0.81), the image holds the volume; `level`: coarse super-blocks of core.render.lod; the "
    "reference is the ray caster at 4x4 samples per pixel, averaged)",
}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if "dask" in args and args[args.index("dask") - 1 : args.index("dask")] == ["--part"]:
        from benchmarks import bench_dask

        i = args.index("dask")
        return bench_dask.main(args[: i - 1] + args[i + 1 :])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, one run each")
    ap.add_argument("--part", choices=(*PARTS, "all"), default="all")
    ap.add_argument("--out", default=str(ROOT / "results" / "scaling"))
    ap.add_argument(
        "--sides",
        type=int,
        nargs="+",
        default=[64, 128, 192, 256, 384, 512],
        help="phantom sides of the volume part",
    )
    ap.add_argument(
        "--report-only", action="store_true", help="rebuild report.md from the saved JSON"
    )
    a = ap.parse_args(argv)
    reps = 1 if a.quick else 3
    out = Path(a.out if not a.quick else ROOT / "results" / "tmp" / "scaling-quick")
    out.mkdir(parents=True, exist_ok=True)
    parts = () if a.report_only else PARTS if a.part == "all" else (a.part,)
    for part in parts:
        if part == "large":
            from benchmarks import bench_large

            bench_large.main(["--out", str(out)] + (["--quick"] if a.quick else []))
            continue
        if part == "zoom":
            rows, key = part_zoom(a.quick, reps)
        elif part == "volume":
            rows, key = part_volume([32, 48] if a.quick else a.sides, reps)
        elif part == "image":
            rows, key = part_image(32 if a.quick else 256, [64, 128] if a.quick else
                                   [128, 256, 512, 1024, 2048], reps)  # fmt: skip
        else:
            rows, key = part_empty(32 if a.quick else 256, [0.0, 0.5] if a.quick else
                                   [0.0, 0.25, 0.5, 0.75, 0.875], reps)  # fmt: skip
        fit = {} if part == "zoom" else _fit(rows, key)
        data = {"rows": rows, "key": key, "exponents": fit, "reps": reps,
                "date": time.strftime("%Y-%m-%d %H:%M")}  # fmt: skip
        (out / f"{part}.json").write_text(json.dumps(data, indent=1))
    lines = [
        "# Scaling: render time and peak memory",
        "",
        "Command: `PYTHONPATH=. .venv/bin/python -m benchmarks.bench_scaling "
        f"[--part P]{' --quick' if a.quick else ''}`. One oblique view (0.3, 0.5, 0.8), "
        f"exponential k = 1, n = {N} at the default 45 dB, quality `balanced`; medians of the "
        "runs after a warm-up (count per part below); peak memory from tracemalloc (NumPy "
        "allocations). MSE (0..255 by the reference maximum) against the ray caster on the "
        "raw volume.",
        "",
    ]
    for part in PARTS:
        f = out / f"{part}.json"
        if not f.is_file():
            continue
        data = json.loads(f.read_text())
        if part == "large":
            from benchmarks import bench_large

            lines += [f"## {HEAD[part]}", ""] + bench_large.table(data)
            continue
        lines += [f"## {HEAD[part]}", "", f"Run {data.get('date', '?')}, "
                  f"medians of {data.get('reps', '?')}.", ""]  # fmt: skip
        lines += _zoom_table(data) if part == "zoom" else _table(part, data)
    (out / "report.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
