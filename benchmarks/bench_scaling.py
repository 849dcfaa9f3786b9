"""Scaling of render time and peak memory with volume size: CVR against ray casting.

    python -m benchmarks.bench_scaling [--quick] [--sides 64 128 ...] [--out results/scaling]

For synthetic CT-like phantoms (a smooth head-sized blob with a hard-edged shell and empty
space around it) of side 64 .. 512, renders one oblique view (exponential opacity) three ways
in the same run: CVR straight from the compressed data, the ground-truth ray caster on the
raw volume, and decode-then-ray-cast (what a user of any other codec does).  Reports the
median time of several runs after a warm-up, the peak traced memory (``tracemalloc``) of
each, the raw volume size beside it, the MSE against the ray caster, and the fitted exponent
of time against voxel count.
"""

from __future__ import annotations

import argparse
import json
import time
import tracemalloc
from pathlib import Path

import numpy as np

from core import codec, raycast, render
from core.camera import orthographic_view
from core.transfer import TransferFunction
from core.volume import as_volume

ROOT = Path(__file__).resolve().parents[1]


def phantom(side: int) -> np.ndarray:
    """A CT-like test volume: soft blob, hard-edged shell, empty corners (uint8 range)."""
    g = np.indices((side, side, side), dtype=np.float32) / side - 0.5
    r = np.sqrt((g**2).sum(0))
    vol = 120 * np.exp(-((r / 0.25) ** 2)) + 200 * ((r > 0.3) & (r < 0.34))
    vol += 40 * np.sin(g[0] * 40) * np.exp(-((r / 0.2) ** 2))
    return np.clip(vol, 0, 255).astype(np.uint8)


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two small sizes, one run each")
    ap.add_argument("--out", default=str(ROOT / "results" / "scaling"))
    ap.add_argument(
        "--sides", type=int, nargs="+", default=[64, 128, 192, 256, 384, 512], help="phantom sides"
    )
    a = ap.parse_args(argv)
    sides = [32, 48] if a.quick else a.sides
    reps = 1 if a.quick else 3
    out = Path(a.out if not a.quick else ROOT / "results" / "tmp" / "scaling-quick")
    out.mkdir(parents=True, exist_ok=True)
    tf = TransferFunction("exponential", 1.0)
    rows = []
    for side in sides:
        arr = phantom(side)
        cv = codec.encode(as_volume(arr), codec.EncodeSettings(block=8))
        dens = (arr.astype(np.float32) - cv.value_min) / cv.value_range
        view = orthographic_view(
            arr.shape, (0.3, 0.5, 0.8), size=(512, 512), pixel_size=max(1.0, side * 1.8 / 512)
        )
        t_cvr, m_cvr, res = _measure(lambda: render.render(cv, view, tf), reps)  # noqa: B023
        t_rc, m_rc, ref = _measure(lambda: raycast.raycast(dens, view, tf), reps)  # noqa: B023

        def decode_then_raycast():
            d = (codec.decode(cv) - np.float32(cv.value_min)) / np.float32(cv.value_range)  # noqa: B023
            return raycast.raycast(d, view, tf)  # noqa: B023

        t_dr, m_dr, _ = _measure(decode_then_raycast, reps)
        mse = float(
            np.mean(((res.rgba[..., 0] - ref[..., 0]) * 255 / max(ref[..., 0].max(), 1e-9)) ** 2)
        )
        rows.append(
            {
                "side": side,
                "voxels": side**3,
                "raw_MB": arr.nbytes / 1e6,
                "cvr_MB": len(__import__("core.cvrfile", fromlist=["x"]).to_bytes(cv)) / 1e6,
                "t_cvr": t_cvr,
                "t_raycast": t_rc,
                "t_decode_raycast": t_dr,
                "peak_cvr_MB": m_cvr / 1e6,
                "peak_raycast_MB": m_rc / 1e6,
                "peak_decode_raycast_MB": m_dr / 1e6,
                "mse": mse,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    v = np.log([r["voxels"] for r in rows])
    fit = {
        k: float(np.polyfit(v, np.log([r[k] for r in rows]), 1)[0]) if len(rows) > 1 else None
        for k in ("t_cvr", "t_raycast", "t_decode_raycast")
    }
    (out / "scaling.json").write_text(json.dumps({"rows": rows, "exponents": fit}, indent=1))
    lines = [
        "# Scaling: render time and peak memory against volume size",
        "",
        f"Command: `python -m benchmarks.bench_scaling{' --quick' if a.quick else ''}`; "
        f"phantom sides {sides}, 512x512 oblique view (0.3, 0.5, 0.8), pixel = max(1 voxel, "
        "side * 1.8 / 512), exponential k = 1, "
        f"n = 8 at the default 45 dB; medians of {reps} run(s) after a warm-up; peak memory "
        "from tracemalloc (NumPy allocations).",
        "",
        "| side | raw MB | .cvr MB | CVR s | ray cast s | decode + ray cast s "
        "| CVR speed-up over decode+rc | peak CVR MB | peak ray cast MB | peak decode+rc MB "
        "| MSE vs ray cast |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['side']} | {r['raw_MB']:.1f} | {r['cvr_MB']:.2f} | {r['t_cvr']:.2f} | "
            f"{r['t_raycast']:.2f} | {r['t_decode_raycast']:.2f} | "
            f"{r['t_decode_raycast'] / r['t_cvr']:.2f}x | {r['peak_cvr_MB']:.0f} | "
            f"{r['peak_raycast_MB']:.0f} | {r['peak_decode_raycast_MB']:.0f} | {r['mse']:.1f} |"
        )
    lines += [
        "",
        "Fitted exponent of time against voxel count: "
        + ", ".join(f"{k} {e:.2f}" for k, e in fit.items() if e is not None),
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
