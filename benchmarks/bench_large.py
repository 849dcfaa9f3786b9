"""One run that does not fit the old way: encode and render a volume whose float32 form is
larger than the memory the process may use, where decode-then-ray-cast cannot run at all.

    python -m benchmarks.bench_large [--side 1024] [--cap-mb 2048] [--dir DIR] [--quick]
    (also ``python -m benchmarks.bench_scaling --part large``)

The CT-like phantom of :mod:`benchmarks.bench_scaling` at ``side^3`` uint8 voxels is written
to a ``.npy`` file in slabs.  Every step then runs in its own process, the capped ones under
``RLIMIT_DATA = cap`` (the kernel's limit on a process's private, anonymous memory: NumPy
arrays count, the read-only memory map of the input file does not):

* ``encode`` (capped): ``io_formats.read`` maps the file and ``codec.encode`` reads it one
  slab at a time; the ``.cvr`` is written;
* ``render`` (capped): read the ``.cvr`` and render it (default quality, one oblique view,
  exponential opacity, 512x512), the first render and the median of the next ones timed;
* ``decode_raycast`` and ``raycast`` (capped): the old ways, decode then ray cast, or ray
  cast the raw volume (which needs it as float32 density); each is expected to stop with a
  MemoryError, and the error is recorded;
* ``reference`` and ``decode_raycast_free`` (no cap): the ray-cast image that the MSE is
  measured against, and what decode + ray casting costs when memory is not limited.

Wall times, peak resident memory (``ru_maxrss``: it includes the pages of the mapped input
that were read) and outcomes go to ``<out>/large.json``; ``bench_scaling`` puts them in its
report.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_scaling import IMAGE, VIEW_DIR, cube_view, phantom

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("make", "encode", "render", "decode_raycast", "raycast", "reference",
         "decode_raycast_free")  # fmt: skip
CAPPED = ("encode", "render", "decode_raycast", "raycast")


def _tf():
    from core.render.transfer import TransferFunction

    return TransferFunction("exponential", 1.0)


def _step(name: str, d: Path, side: int, reps: int) -> dict:
    """Run one step in this process; returns what it measured."""
    from core import codec
    from core.format import cvrfile
    from core.io import formats as io_formats
    from core.render import pipeline as render
    from core.render import raycast

    vol_path, cvr_path = d / "volume.npy", d / "volume.cvr"
    if name == "make":
        out = np.lib.format.open_memmap(vol_path, "w+", np.uint8, (side,) * 3)
        phantom(side, out)
        out.flush()
        return {"raw_MB": out.nbytes / 1e6}
    if name == "encode":
        vol = io_formats.read(vol_path)
        cv = codec.encode(vol, codec.EncodeSettings(block=8))
        size = cvrfile.write(cvr_path, cv)
        return {
            "mapped": isinstance(vol.data, np.memmap),
            "cvr_MB": size / 1e6,
            "ratio": vol.nbytes_source / size,
            "psnr_db": cv.stats["psnr_db"],
            "empty_fraction": float(cv.empty.mean()),
        }
    view, tf = cube_view(side), _tf()
    if name == "render":
        t = time.perf_counter()
        res = render.render(cvrfile.read(cvr_path), view, tf)
        first = time.perf_counter() - t
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            res = render.render(cvrfile.read(cvr_path), view, tf)
            times.append(time.perf_counter() - t)
        np.save(d / "cvr.npy", res.rgba)
        return {"first_s": first, "median_s": float(np.median(times)), "reps": reps}
    if name in ("decode_raycast", "decode_raycast_free"):
        cv = cvrfile.read(cvr_path)
        dec = codec.decode(cv)
        dec -= np.float32(cv.value_min)
        dec /= np.float32(max(cv.value_range, 1e-30))
        raycast.raycast(dec, view, tf)
        return {}
    if name in ("raycast", "reference"):
        raw = np.load(vol_path, mmap_mode="r")
        lo, hi = float(raw.min()), float(raw.max())
        dens = raw.astype(np.float32)
        dens -= np.float32(lo)
        dens /= np.float32(max(hi - lo, 1e-30))
        img = raycast.raycast(dens, view, tf)
        if name == "reference":
            np.save(d / "reference.npy", img)
        return {}
    raise SystemExit(f"unknown step {name!r}")


def _child(name: str, d: Path, side: int, reps: int, cap_mb: int) -> None:
    if cap_mb > 0 and name in CAPPED:
        cap = cap_mb * 2**20
        resource.setrlimit(resource.RLIMIT_DATA, (cap, cap))
    t = time.perf_counter()
    try:
        out = {"ok": True} | _step(name, d, side, reps)
    except MemoryError as exc:
        out = {"ok": False, "error": f"MemoryError: {str(exc)[:200]}"}
    out["seconds"] = time.perf_counter() - t
    out["maxrss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["cap_MB"] = cap_mb if name in CAPPED else 0
    (d / f"{name}.json").write_text(json.dumps(out))


def _run_step(name: str, d: Path, side: int, reps: int, cap_mb: int) -> dict:
    """One step in a fresh process (capped if it is one of ``CAPPED`` and ``cap_mb``)."""
    print(f"[large] {side}^3 {name} ...", flush=True)
    cmd = [sys.executable, "-m", "benchmarks.bench_large", "--step", name, "--dir", str(d),
           "--side", str(side), "--reps", str(reps), "--cap-mb", str(cap_mb)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    f = d / f"{name}.json"
    if proc.returncode != 0 or not f.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        r = {"ok": False, "error": f"exit {proc.returncode}: " + " | ".join(tail)}
    else:
        r = json.loads(f.read_text())
        f.unlink()
    print(f"[large] {side}^3 {name}: {json.dumps(r)}", flush=True)
    return r


MEMORY_STEPS = ("make", "encode", "render", "decode_raycast_free")


def memory(sides: list[int], d: Path, reps: int) -> list[dict]:
    """Peak RSS of encode, render from the .cvr and decode + ray cast (no limit) against
    the volume size: one row per side, each step in a fresh process."""
    rows = []
    for side in sides:
        sd = d / f"mem{side}"
        sd.mkdir(parents=True, exist_ok=True)
        r = {name: _run_step(name, sd, side, reps, 0) for name in MEMORY_STEPS}
        rows.append({"side": side, "raw_MB": side**3 / 1e6, "float32_MB": 4 * side**3 / 1e6} | r)
    return rows


def run(side: int, cap_mb: int, d: Path, reps: int, out: Path) -> dict:
    """All steps, each in a fresh process; returns (and writes) ``out/large.json``."""
    d.mkdir(parents=True, exist_ok=True)
    res: dict = {
        "side": side,
        "cap_MB": cap_mb,
        "image": IMAGE,
        "view_dir": VIEW_DIR,
        "float32_MB": 4 * side**3 / 1e6,
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    for name in STEPS:
        res[name] = _run_step(name, d, side, reps, cap_mb)
    if (d / "cvr.npy").is_file() and (d / "reference.npy").is_file():
        a, ref = np.load(d / "cvr.npy"), np.load(d / "reference.npy")
        scale = 255 / max(float(ref[..., 0].max()), 1e-9)
        res["mse"] = float(np.mean(((a[..., 0] - ref[..., 0]) * scale) ** 2))
    out.mkdir(parents=True, exist_ok=True)
    (out / "large.json").write_text(json.dumps(res, indent=1))
    return res


def table(res: dict) -> list[str]:
    """Markdown lines of the large run for the scaling report."""

    def cell(step: str) -> str:
        r = res.get(step, {})
        if not r.get("ok"):
            return f"fails: {r.get('error', 'not run')}"
        return f"{r['seconds']:.1f} s, peak RSS {r['maxrss_MB']:.0f} MB"

    enc, ren = res.get("encode", {}), res.get("render", {})
    L = [
        f"{res['side']}^3 uint8 phantom ({res['side'] ** 3 / 1e6:.0f} MB raw, "
        f"{res['float32_MB']:.0f} MB as float32), {res['image']}x{res['image']} image, view "
        f"{tuple(res['view_dir'])}, exponential k = 1, default quality; capped steps under "
        f"RLIMIT_DATA = {res['cap_MB']} MiB.  Run {res['date']}.",
        "",
        "| step | memory limit | outcome |",
        "|---|---|---|",
    ]
    cap = f"{res['cap_MB']} MiB"
    L.append(f"| encode from the memory-mapped file | {cap} | {cell('encode')}"
             + (f"; {enc['cvr_MB']:.1f} MB .cvr ({enc['ratio']:.0f}:1, {enc['psnr_db']:.1f} dB)"
                if enc.get("ok") else "") + " |")  # fmt: skip
    L.append(f"| CVR render from the .cvr | {cap} | "
             + (f"first {ren['first_s']:.1f} s, then {ren['median_s']:.1f} s (median of "
                f"{ren['reps']}), peak RSS {ren['maxrss_MB']:.0f} MB" if ren.get("ok")
                else cell("render")) + " |")  # fmt: skip
    L.append(f"| decode + ray cast | {cap} | {cell('decode_raycast')} |")
    L.append(f"| ray cast the raw volume | {cap} | {cell('raycast')} |")
    L.append(f"| ray cast the raw volume (reference image) | none | {cell('reference')} |")
    L.append(f"| decode + ray cast | none | {cell('decode_raycast_free')} |")
    if "mse" in res:
        L += ["", f"MSE of the CVR render against the reference ray casting: {res['mse']:.1f} "
              "(0..255 by the reference maximum)."]  # fmt: skip
    return L + [""] + memory_table(res)


def memory_table(res: dict) -> list[str]:
    """Markdown lines: peak RSS against volume size (the memory rows plus the large run)."""
    rows = list(res.get("memory", []))
    if res.get("encode", {}).get("ok"):
        rows.append({"side": res["side"], "raw_MB": res["side"] ** 3 / 1e6,
                     "float32_MB": res["float32_MB"]} | res)  # fmt: skip
    if not rows:
        return []

    def rss(r: dict, step: str) -> str:
        x = r.get(step, {})
        if not x.get("ok"):
            return "fails"
        return f"{x['maxrss_MB']:.0f} MB ({x.get('first_s', x['seconds']):.1f} s)"

    L = [
        "Peak resident memory (`ru_maxrss` of a fresh process per step, the interpreter's "
        "~50-70 MB included) against the volume size, the step's wall time in brackets (the "
        "render: its first run, the .cvr read included); encode reads the memory-mapped uint8 "
        "file, and the pages of it that were read count in its RSS (up to the raw size).",
        "",
        "| volume | raw uint8 MB | float32 MB | .cvr MB | encode | CVR render | "
        "decode + ray cast |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["side"]):
        cvr = r.get("encode", {}).get("cvr_MB")
        L.append(
            f"| {r['side']}^3 | {r['raw_MB']:.0f} | {r['float32_MB']:.0f} | {cvr:.1f} | "
            if cvr is not None
            else f"| {r['side']}^3 | - | - | - | "
        )
        L[-1] += f"{rss(r, 'encode')} | {rss(r, 'render')} | {rss(r, 'decode_raycast_free')} |"
    return L + [""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=1024)
    ap.add_argument("--cap-mb", type=int, default=2048, help="RLIMIT_DATA of capped steps")
    ap.add_argument("--dir", default="/tmp/cvr-large", help="scratch folder (volume, .cvr)")
    ap.add_argument("--reps", type=int, default=2, help="timed renders after the first")
    ap.add_argument("--out", default=str(ROOT / "results" / "scaling"))
    ap.add_argument(
        "--quick",
        action="store_true",
        help="a 96^3 run under a 1 GiB limit (a smoke run: nothing fails)",
    )
    ap.add_argument(
        "--memory-sides",
        type=int,
        nargs="*",
        default=[128, 256, 512],
        help="also measure peak RSS (no limit) at these sides",
    )
    ap.add_argument(
        "--memory-only",
        action="store_true",
        help="only the peak-RSS rows, added to the saved large.json",
    )
    ap.add_argument("--keep", action="store_true", help="keep the scratch folder's files")
    ap.add_argument("--step", choices=STEPS, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.step:
        _child(a.step, Path(a.dir), a.side, a.reps, a.cap_mb)
        return 0
    if a.quick:
        a.side, a.cap_mb, a.reps, a.memory_sides = 96, 1024, 1, [48]
        if a.out == ap.get_default("out"):
            a.out = str(ROOT / "results" / "tmp" / "scaling-quick")
    saved = Path(a.out) / "large.json"
    if a.memory_only and saved.is_file():
        res = json.loads(saved.read_text())
    else:
        res = run(a.side, a.cap_mb, Path(a.dir), a.reps, Path(a.out))
    res["memory"] = memory(a.memory_sides, Path(a.dir), a.reps)
    (Path(a.out) / "large.json").write_text(json.dumps(res, indent=1))
    print("\n".join(table(res)))
    if not a.keep:  # the volumes (1 GiB at 1024^3), the .cvr files and the images
        _clean(Path(a.dir), a.memory_sides)
    return 0


SCRATCH = ("volume.npy", "volume.cvr", "cvr.npy", "reference.npy")


def _clean(d: Path, sides: list[int]) -> None:
    """Remove the files the steps wrote into the scratch folder ``d`` (and nothing else)."""
    for folder in [d] + [d / f"mem{side}" for side in sides]:
        for name in SCRATCH:
            (folder / name).unlink(missing_ok=True)
        if folder != d and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


if __name__ == "__main__":
    raise SystemExit(main())
