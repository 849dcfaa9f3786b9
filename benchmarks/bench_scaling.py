"""Scaling of render time and peak memory: CVR against ray casting.

    python -m benchmarks.bench_scaling [--quick] [--part volume|image|empty|large|all]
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
  encoded and rendered under a memory limit that decode + ray casting cannot run in.

Each part writes ``<part>.json``; ``report.md`` holds every part measured so far.
"""

from __future__ import annotations

import argparse
import json
import time
import tracemalloc
from pathlib import Path

import numpy as np

from core import codec, cvrfile, raycast, render
from core.camera import orthographic_view
from core.transfer import TransferFunction
from core.volume import as_volume

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("volume", "image", "empty", "large")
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
    mse = float(
        np.mean(((res.rgba[..., 0] - ref[..., 0]) * 255 / max(ref[..., 0].max(), 1e-9)) ** 2)
    )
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
        "projected": int(res.stats.get("projected", 0)),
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
}


def main(argv: list[str] | None = None) -> int:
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
        if part == "volume":
            rows, key = part_volume([32, 48] if a.quick else a.sides, reps)
        elif part == "image":
            rows, key = part_image(32 if a.quick else 256, [64, 128] if a.quick else
                                   [128, 256, 512, 1024, 2048], reps)  # fmt: skip
        else:
            rows, key = part_empty(32 if a.quick else 256, [0.0, 0.5] if a.quick else
                                   [0.0, 0.25, 0.5, 0.75, 0.875], reps)  # fmt: skip
        data = {"rows": rows, "key": key, "exponents": _fit(rows, key), "reps": reps,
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
        lines += _table(part, data)
    (out / "report.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
