"""CVR inside Blender against Cycles on the same volume (runs sample_scenes/measure_blender.py).

    python -m benchmarks.bench_blender [--quick] [--out results/blender]

Two Blender sessions (the ``bpy`` module of this environment, the extension built from this
checkout): an orthographic camera with Cycles at 1, 4 and 16 samples per pixel, and a pinhole
camera with Cycles at 1 (the first sample count is rendered twice: the first render, which
syncs the scene and loads the grid, and a re-render).  Each writes
``measurements_<camera>.json`` into ``--out``; ``report.md`` there tabulates both (CVR's
layer render, CVR's own ray casting, Cycles; PSNR against the ray-cast image).
``--quick``: 320x180, one Cycles sample, into ``results/tmp/blender-quick``.  See the
script's docstring for the scene and the matching emission + absorption material.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "sample_scenes" / "measure_blender.py"
CAMERAS = {"ortho": ["--samples", "1", "4", "16"], "persp": ["--samples", "1"]}


def _row(cam: str, d: dict) -> str:
    four = d.get("cvr_fourier", {})
    cyc = {c["samples"]: c for c in d.get("cycles", [])}
    cells = [
        "orthographic" if cam == "ortho" else "pinhole",
        f"{d['resolution'][0]}x{d['resolution'][1]}",
        f"{d['import_encode_s']:.2f} s ({d['ratio']:.1f}:1, {d['psnr_db']:.1f} dB)",
        f"{four['seconds']:.2f} s, {four['psnr_db']:.1f} dB" if four else "-",
        f"{d['cvr_raycast']['seconds']:.2f} s" if "cvr_raycast" in d else "-",
    ]
    for s in (1, 4, 16):
        c = cyc.get(s)
        again = f" (re-render {c['rerender_s']:.2f} s)" if c and "rerender_s" in c else ""
        cells.append(f"{c['seconds']:.2f} s{again}, {c['psnr_db']:.1f} dB" if c else "")
    return "| " + " | ".join(cells) + " |"


def report(out: Path) -> str:
    """Markdown table of the saved measurements in ``out``."""
    lines = [
        "# CVR inside Blender against Cycles (generated)",
        "",
        "Command: `python -m benchmarks.bench_blender` (one Blender session per camera; "
        "`bpy.ops.cvr.render` wall time, one run each; PSNR against CVR's ray casting of the "
        "decoded volume at full size). The analysis is in `README.md` beside this file.",
        "",
        "| camera | image | import + encode | CVR Fourier (default) | CVR ray casting "
        "| Cycles 1 sample | 4 samples | 16 samples |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for cam in CAMERAS:
        f = out / f"measurements_{cam}.json"
        if f.is_file():
            lines.append(_row(cam, json.loads(f.read_text())))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="320x180, one sample (smoke run)")
    ap.add_argument("--out", default=str(ROOT / "results" / "blender"))
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out if not a.quick else ROOT / "results" / "tmp" / "blender-quick")
    out.mkdir(parents=True, exist_ok=True)
    status = 0
    for cam, extra in [] if a.report_only else CAMERAS.items():
        if a.quick:
            extra = ["--samples", "1", "--resolution", "320", "180", "--no-full-size"]
        with tempfile.TemporaryDirectory(prefix=f"cvr-blender-{cam}-") as tmp:
            cmd = [sys.executable, str(SCRIPT), "--out", tmp, "--camera", cam, *extra]
            t = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT)
            print(f"[blender] {cam}: exit {proc.returncode} in {time.perf_counter() - t:.0f} s")
            src = Path(tmp) / "measurements.json"
            if proc.returncode != 0 or not src.is_file():
                status = 1
                continue
            shutil.copyfile(src, out / f"measurements_{cam}.json")
    text = report(out)
    (out / "report.md").write_text(text)
    print(text)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
