"""What the subcube codec achieves: Table 2 of the paper, rate-distortion, levers, throughput.

Run from the repository root::

    python -m benchmarks.bench_codec                 # everything -> results/codec/
    python -m benchmarks.bench_codec --part peers    # one part (merged into the existing JSON)
    python -m benchmarks.bench_codec --quick         # tiny smoke run -> results/tmp/codec-quick/

Parts
-----
``table2``
    The paper's Table 2 on neghip (66^3 bytes, the size of its "hipip") and
    headsq_ct: compression ratio (original bytes / ``.cvr`` file bytes) at c = 10
    for n = 2, 4, 8, 16, with the paper's (n+2)^3 overlap and without, the
    reconstruction PSNR beside each, the c needed to reach the paper's ratios, the
    ratio at 40 dB, and a breakdown that explains the difference (nonzero
    coefficients, bits per nonzero, header/table/index bytes, overlap inflation,
    empty subcubes).
``rd``
    Rate-distortion on every shared volume at 40 and 50 dB: CVR at n = 4, 8, 16
    (PSNR mode, other settings default) against zfp (zfpy fixed-accuracy, tolerance
    bisected to land just above the target, and interpolated in log-rate to the exact
    target) and against a trivial codec (one global uniform quantizer, step bisected
    to the target, then zlib -9 of the int16/int32 codes).  Curves 30..60 dB.
``levers``
    One setting changed at a time from the defaults (the DCT, format version 2) at 40 and
    50 dB: overlap 1 (which takes the DHT), dead zone 0/0.1/0.2/0.3 (0.15 is the default),
    frequency-table weight 0.5/1/2, zig-zag ranked (the DCT's default is the paper's
    order), and the paper's DHT (format version 1) in place of the DCT.
``peers``
    CVR v2 (DCT) and v1 (DHT) at n = 8 against zfp, SZ3 (``pysz``, absolute error bound)
    and the trivial codec on every shared volume, bisected and interpolated to exactly
    40 and 50 dB; curves 30..60 dB.
``throughput``
    Encode and decode MB/s (raw source bytes per second) of a 512^3 uint8 CT (bonsai
    resampled) at 40 dB, n = 8: v2 on one thread and on every core, v1 on every core;
    interleaved medians of 3 after one warm-up.

Outputs in ``--out``: ``report.md``, ``codec_results.json`` (all raw numbers) and
PNG plots (when matplotlib is installed).  zfp, SZ3 and the trivial codec are
benchmark-only comparisons; zfpy and pysz are optional (their columns are then empty).
"""

from __future__ import annotations

import argparse
import math
import os
import struct
import sys
import time
import zlib
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: python benchmarks/bench_codec.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "benchmarks"

from benchmarks.common import (  # noqa: E402
    ROOT,
    fmt,
    geomean,
    git_state,
    interleaved,
    load_shared,
    machine_info,
    machine_md,
    md_table,
    package_version,
    read_json,
    results_dir,
    shared_data_root,
    write_json,
)
from core import codec
from core.codec.entropy import decode_rows
from core.format import cvrfile
from core.volume import as_volume

try:  # benchmark-only comparison
    import zfpy
except ImportError:  # pragma: no cover - depends on the environment
    zfpy = None
try:  # benchmark-only comparison: SZ3
    import pysz
except ImportError:  # pragma: no cover - depends on the environment
    pysz = None

VOLUMES = ["neghip", "ironprot", "headsq_ct", "nucleon", "mni152_t1", "bonsai"]
TABLE2_VOLUMES = ["neghip", "headsq_ct"]
PARTS = ["table2", "rd", "levers", "peers", "throughput"]
#: the dead zone PSNR-mode encodes use when none is given (the levers' baseline)
_DEFAULT_DZ = codec.EncodeSettings(psnr=40.0).resolved().deadzone
JSON_NAME = "codec_results.json"

# The paper's Table 2: (original bytes, compressed bytes) per subcube size.
PAPER_HIPIP = {2: (287_496, 44_967), 4: (287_496, 9_255), 8: (287_496, 3_328)}
PAPER_LOBSTER = {4: (3_481_600, 108_045), 8: (3_481_600, 36_047)}
PAPER_C = 10


def _paper_ratio(table: dict, n: int) -> float | None:
    if n not in table:
        return None
    o, c = table[n]
    return o / c


# ============================================================================ helpers


def synthetic_smooth(size: int, seed: int = 0) -> np.ndarray:
    """A smooth uint8 volume (size^3): a few Gaussian blobs on a gentle ramp, 0..255."""
    rng = np.random.default_rng(seed)
    x = (np.arange(size, dtype=np.float32) + 0.5) / size
    f = np.zeros((size, size, size), dtype=np.float32)
    f += 0.15 * (x[:, None, None] + x[None, :, None])
    for _ in range(6):
        c = rng.uniform(0.2, 0.8, 3).astype(np.float32)
        s = np.float32(rng.uniform(0.08, 0.2))
        a = np.float32(rng.uniform(0.4, 1.0))
        gz = np.exp(-((x - c[0]) ** 2) / (2 * s * s))
        gy = np.exp(-((x - c[1]) ** 2) / (2 * s * s))
        gx = np.exp(-((x - c[2]) ** 2) / (2 * s * s))
        f += a * gz[:, None, None] * gy[None, :, None] * gx[None, None, :]
    f -= f.min()
    f *= np.float32(255.0 / f.max())
    return np.round(f).astype(np.uint8)


def load_volumes(names: list[str], quick: bool) -> dict[str, np.ndarray]:
    """Shared volumes by name (missing ones are skipped); a synthetic one when none exist."""
    out = {}
    for name in names:
        a = load_shared(name)
        if a is not None:
            out[name] = a
    if not out:
        out["synthetic24" if quick else "synthetic64"] = synthetic_smooth(24 if quick else 64)
    return out


def psnr(ref: np.ndarray, test: np.ndarray) -> float:
    """PSNR in dB, peak = the reference's value range."""
    return float(codec.psnr(ref, test))


_PRE = struct.Struct("<8sHHIIQQ")


def cvr_sections(blob: bytes) -> dict:
    """Byte counts of the sections of a .cvr file (see core.format.cvrfile)."""
    _, _, _, H, T, I, P = _PRE.unpack(blob[: _PRE.size])
    return {
        "total": len(blob),
        "header": H,
        "table": T,
        "index": I,
        "payload": P,
        "framing": len(blob) - H - T - I - P,
    }


def cvr_point(arr: np.ndarray, settings: codec.EncodeSettings, vol=None, detail=False) -> dict:
    """Encode with CVR and measure: file bytes, ratio, bits/voxel, PSNR, time (+ breakdown)."""
    vol = vol if vol is not None else as_volume(arr)
    cv = codec.encode(vol, settings)
    blob = cvrfile.to_bytes(cv)
    sec = cvr_sections(blob)
    st = cv.stats
    p = st["psnr_db"]
    r = {
        "bytes": sec["total"],
        "ratio": arr.nbytes / sec["total"],
        "bpv": 8.0 * sec["total"] / arr.size,
        "psnr": float("inf") if p is None else float(p),
        "max_abs_error": st["max_abs_error"],
        "encode_s": st["encode_seconds"],
        "sections": sec,
        "overhead_bytes": sec["total"] - sec["payload"],
    }
    if detail:
        rows_b = cv.encoded.n_rows
        m = cv.m
        if rows_b:
            rows = decode_rows(
                cv.encoded.payload,
                cv.encoded.bit_offsets,
                cv.encoded.table,
                cv.encoded.row_length,
                cv.encoded.bit_lengths,
            )
            nnz = int(np.count_nonzero(rows[:, 1:]))
        else:
            nnz = 0
        stored_coefs = rows_b * m**3
        payload_bits = int(np.asarray(cv.encoded.bit_lengths, dtype=np.uint64).sum())
        r.update(
            sections=sec,
            n_subcubes=st["n_subcubes"],
            n_empty=st["n_empty"],
            n_stored=rows_b,
            m=m,
            stored_coefs=stored_coefs,
            coefs_per_voxel=stored_coefs / arr.size,
            nnz=nnz,
            nnz_frac=nnz / max(stored_coefs, 1),
            nnz_per_voxel=nnz / arr.size,
            bits_per_nz=payload_bits / max(nnz, 1),
        )
    return r


# ----------------------------------------------------------------- zfp (benchmark only)


def zfp_point(f32: np.ndarray, ref: np.ndarray, tol: float) -> dict:
    c = zfpy.compress_numpy(f32, tolerance=float(tol))
    d = zfpy.decompress_numpy(c)
    return {
        "tol": float(tol),
        "bytes": len(c),
        "ratio": ref.nbytes / len(c),
        "bpv": 8.0 * len(c) / ref.size,
        "psnr": psnr(ref, d),
    }


def zfp_curve(ref: np.ndarray, exps: range) -> list[dict]:
    """zfp fixed-accuracy at tolerances 2^e (its only distinct operating points)."""
    f32 = ref.astype(np.float32)
    return [zfp_point(f32, ref, 2.0**e) for e in exps]


def _finite(x) -> bool:
    """True for a finite number (JSON stores an infinite PSNR, i.e. lossless, as null)."""
    return x is not None and math.isfinite(float(x))


def interp_rate(target: float, a: dict, b: dict) -> float:
    """Bits/voxel at exactly ``target`` dB, linear in log(rate) between two points."""
    if not (_finite(a["psnr"]) and _finite(b["psnr"])) or a["psnr"] == b["psnr"]:
        return a["bpv"]
    t = (target - a["psnr"]) / (b["psnr"] - a["psnr"])
    return float(math.exp(math.log(a["bpv"]) + t * (math.log(b["bpv"]) - math.log(a["bpv"]))))


def bisect_at(point, lo: float, hi: float, ref: np.ndarray, target: float, iters: int) -> dict:
    """An error-bounded codec landing as close as possible above ``target`` dB, and its
    exact-target interpolation: ``point(x)`` encodes at bound parameter ``x`` (larger x,
    lower PSNR), ``lo`` passes and ``hi`` fails; bisection keeps the last point above
    (``above``) and below (``below``) the target, then :func:`interp_rate` between them."""
    above, below = point(lo), point(hi)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        pt = point(mid)
        if pt["psnr"] >= target:
            lo, above = mid, pt
        else:
            hi, below = mid, pt
    bpv = interp_rate(target, above, below)
    return {
        "above": above,
        "below": below,
        "interp_bpv": bpv,
        "interp_ratio": 8.0 * ref.itemsize / bpv,
        "evaluations": iters + 2,
    }


def zfp_at(ref: np.ndarray, target: float, iters: int = 24) -> dict:
    """zfp bisected over log2(tolerance) in [-12, 24] (:func:`bisect_at`)."""
    f32 = ref.astype(np.float32)
    return bisect_at(lambda e: zfp_point(f32, ref, 2.0**e), -12.0, 24.0, ref, target, iters)


def curve_interp(points: list[dict], target: float) -> float | None:
    """Bits/voxel at ``target`` from a sweep, log-rate interpolation between brackets."""
    pts = sorted((p for p in points if _finite(p["psnr"])), key=lambda p: p["psnr"])
    for a, b in zip(pts, pts[1:], strict=False):
        if a["psnr"] <= target <= b["psnr"]:
            return interp_rate(target, b, a)
    return None


# --------------------------------------------------------------- trivial codec (benchmark only)

TRIVIAL_HEADER = 32  # shape, dtype, offset and step: what a real file would need


def trivial_point(ref: np.ndarray, step: float, compress: bool = True) -> dict:
    """One global uniform quantizer of step ``step``, then zlib -9 of the integer codes."""
    x = ref.astype(np.float64)
    vmin = float(x.min())
    codes = np.round((x - vmin) / step)
    rec = vmin + codes * step
    r = {"step": float(step), "psnr": psnr(ref, rec)}
    if compress:
        cmax = int(codes.max())
        dt = np.int16 if cmax <= np.iinfo(np.int16).max else np.int32
        c = codes.astype(dt)
        nbytes = len(zlib.compress(c.tobytes(), 9)) + TRIVIAL_HEADER
        r.update(
            dtype=np.dtype(dt).name,
            bytes=nbytes,
            ratio=ref.nbytes / nbytes,
            bpv=8.0 * nbytes / ref.size,
        )
        if cmax <= 255:  # side figure: the same codes stored as bytes
            n8 = len(zlib.compress(c.astype(np.uint8).tobytes(), 9)) + TRIVIAL_HEADER
            r["bpv_uint8_codes"] = 8.0 * n8 / ref.size
    return r


def trivial_at(ref: np.ndarray, target: float, iters: int = 40) -> dict:
    """The trivial codec with its step bisected (in log) to the largest step meeting ``target``."""
    span = float(ref.max()) - float(ref.min())
    lo, hi = math.log(1e-3), math.log(max(span, 1.0) * 2.0)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if trivial_point(ref, math.exp(mid), compress=False)["psnr"] >= target:
            lo = mid
        else:
            hi = mid
    return trivial_point(ref, math.exp(lo))


# ============================================================================ parts


def part_table2(vols: dict, quick: bool) -> dict:
    ns = [4] if quick else [2, 4, 8, 16]
    cs = [8, 10] if quick else list(range(0, 13))
    out = {"c": PAPER_C, "ns": ns, "cs": cs, "volumes": {}}
    for name in [v for v in TABLE2_VOLUMES if v in vols] or list(vols)[:1]:
        arr = vols[name]
        vol = as_volume(arr)
        paper = PAPER_HIPIP if name != "headsq_ct" else PAPER_LOBSTER
        entry = {"shape": list(arr.shape), "dtype": str(arr.dtype), "raw_bytes": arr.nbytes}
        rows = {}
        for n in ns:
            for ov in (1, 0):
                key = f"n{n}_ov{ov}"
                at_c = cvr_point(
                    arr, codec.EncodeSettings(block=n, overlap=ov, bits=PAPER_C), vol, detail=True
                )
                at_40 = cvr_point(arr, codec.EncodeSettings(block=n, overlap=ov, psnr=40.0), vol)
                sweep = {}
                for c in cs:
                    if c == PAPER_C:
                        sweep[c] = {k: at_c[k] for k in ("bytes", "ratio", "bpv", "psnr")}
                        continue
                    pt = cvr_point(arr, codec.EncodeSettings(block=n, overlap=ov, bits=c), vol)
                    sweep[c] = {k: pt[k] for k in ("bytes", "ratio", "bpv", "psnr")}
                pr = _paper_ratio(paper, n)
                need = None
                if pr is not None:
                    ok = [c for c in cs if sweep[c]["ratio"] >= pr]
                    need = max(ok) if ok else None
                rows[key] = {
                    "n": n,
                    "overlap": ov,
                    "paper_ratio": pr,
                    "at_c10": at_c,
                    "at_40db": at_40,
                    "c_sweep": sweep,
                    "c_needed": need,
                    "inflation": (n + 2 * ov) ** 3 / n**3,
                }
        entry["rows"] = rows
        entry["paper"] = "hipip" if paper is PAPER_HIPIP else "lobster (a different CT volume)"
        out["volumes"][name] = entry
    return out


def part_rd(vols: dict, quick: bool) -> dict:
    ns = [4] if quick else [4, 8, 16]
    targets = [40.0] if quick else [40.0, 50.0]
    curve_targets = [35.0, 40.0] if quick else [30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0]
    zfp_exps = range(2, 8) if quick else range(-2, 15)
    iters = 10 if quick else 24
    out = {"ns": ns, "targets": targets, "curve_targets": curve_targets, "volumes": {}}
    for name, arr in vols.items():
        vol = as_volume(arr)
        e = {
            "shape": list(arr.shape),
            "dtype": str(arr.dtype),
            "raw_bytes": arr.nbytes,
            "cvr": {},
            "trivial": {},
            "zfp": {},
        }
        for n in ns:
            e["cvr"][str(n)] = {
                str(t): cvr_point(arr, codec.EncodeSettings(block=n, psnr=t), vol)
                for t in sorted(set(curve_targets) | set(targets))
            }
        e["trivial"] = {
            str(t): trivial_at(arr, t, iters=20 if quick else 40)
            for t in sorted(set(curve_targets) | set(targets))
        }
        if zfpy is not None:
            e["zfp"] = {str(t): zfp_at(arr, t, iters) for t in targets}
            e["zfp_curve"] = zfp_curve(arr, zfp_exps)
        out["volumes"][name] = e
    return out


LEVER_DB = 2.0  # second default point, this many dB below the target (for the slope)

LEVERS = [
    ("overlap", "overlap=1 (paper)", {"overlap": 1}),
    *(
        ("deadzone", f"θ={dz:g}", {"deadzone": dz})
        for dz in (0.0, 0.1, 0.2, 0.3)
        if dz != _DEFAULT_DZ
    ),
    ("freq_weight", "w=0.5", {"freq_weight": 0.5}),
    ("freq_weight", "w=1", {"freq_weight": 1.0}),
    ("freq_weight", "w=2", {"freq_weight": 2.0}),
    ("zigzag", "zigzag=ranked", {"zigzag": "ranked"}),
    ("transform", "DHT (v1)", {"transform": "dht"}),
]


def part_levers(vols: dict, quick: bool) -> dict:
    ns = [4] if quick else [4, 8, 16]
    targets = [40.0] if quick else [40.0, 50.0]
    out = {
        "ns": ns,
        "targets": targets,
        "levers": [[g, lab, kw] for g, lab, kw in LEVERS],
        "volumes": {},
    }
    for name, arr in vols.items():
        vol = as_volume(arr)
        e = {}
        for t in targets:
            for n in ns:
                key = f"{t:g}dB_n{n}"
                base = cvr_point(arr, codec.EncodeSettings(block=n, psnr=t), vol)
                # Local slope d ln(bytes) / d PSNR of the defaults, to bring every variant
                # to exactly the target (PSNR mode lands 0-0.4 dB above it).
                lower = cvr_point(arr, codec.EncodeSettings(block=n, psnr=t - LEVER_DB), vol)
                slope = math.log(base["bytes"] / lower["bytes"]) / (base["psnr"] - lower["psnr"])
                res = {"default": base, "_slope": slope}
                for _, label, kw in LEVERS:
                    res[label] = cvr_point(arr, codec.EncodeSettings(block=n, psnr=t, **kw), vol)
                e[key] = res
        out["volumes"][name] = e
    return out


# ----------------------------------------------------------------- SZ3 (benchmark only)


def sz3_point(ref: np.ndarray, bound: float) -> dict:
    """SZ3 (``pysz``) with an absolute error bound on the float32 copy of ``ref``."""
    f32 = np.ascontiguousarray(ref, dtype=np.float32)
    conf = pysz.szConfig(f32.shape)
    conf.errorBoundMode = pysz.szErrorBoundMode.ABS
    conf.absErrorBound = float(bound)
    blob, _ = pysz.sz.compress(f32, conf)
    rec, _ = pysz.sz.decompress(blob, np.float32, f32.shape)
    return {
        "bound": float(bound),
        "bytes": int(blob.nbytes),
        "ratio": ref.nbytes / blob.nbytes,
        "bpv": 8.0 * blob.nbytes / ref.size,
        "psnr": psnr(ref, rec),
    }


def sz3_at(ref: np.ndarray, target: float, iters: int = 20) -> dict:
    """SZ3 bisected over the logarithm of its absolute bound, 1e-7 to 1 times the value
    range (:func:`bisect_at`)."""
    span = max(float(ref.max()) - float(ref.min()), 1e-30)
    bounds = (math.log(span * 1e-7), math.log(span))
    return bisect_at(lambda x: sz3_point(ref, math.exp(x)), *bounds, ref, target, iters)


PEER_CODECS = ("CVR v2 (DCT)", "CVR v1 (DHT)", "zfp", "SZ3", "trivial")
_PEER_SETTINGS = {"CVR v2 (DCT)": "dct", "CVR v1 (DHT)": "dht"}


def _peer_volume(arr: np.ndarray, targets: list, curve: list, iters: int) -> dict:
    """Every codec of :data:`PEER_CODECS` on one volume: its curve and the exact-target
    bits/voxel (CVR: PSNR mode at each curve target, log-rate interpolated between the
    point for the target and the best point below it; the others: bisection, then the same
    interpolation)."""
    vol = as_volume(arr)
    e = {"shape": list(arr.shape), "dtype": str(arr.dtype), "raw_bytes": arr.nbytes}
    pts = sorted(set(curve) | set(targets))
    for label, tr in _PEER_SETTINGS.items():
        e[label] = {
            str(t): cvr_point(arr, codec.EncodeSettings(psnr=t, transform=tr), vol) for t in pts
        }
    e["trivial"] = {str(t): trivial_at(arr, t, iters=iters + 16) for t in pts}
    e["zfp"] = {str(t): zfp_at(arr, t, iters) for t in pts} if zfpy is not None else {}
    e["SZ3"] = {str(t): sz3_at(arr, t, iters) for t in pts} if pysz is not None else {}
    e["at"] = {}
    for t in targets:
        row = {}
        for label in _PEER_SETTINGS:
            row[label] = cvr_exact_bpv(e[label], t)
        row["trivial"] = e["trivial"][str(t)]["bpv"]
        for label in ("zfp", "SZ3"):
            row[label] = e[label][str(t)]["interp_bpv"] if e[label] else None
        e["at"][str(t)] = row
    return e


def part_peers(vols: dict, quick: bool) -> dict:
    """CVR v2 and v1 against zfp, SZ3 and the trivial codec on every volume (n = 8)."""
    targets = [40.0] if quick else [40.0, 50.0]
    curve = [35.0, 40.0] if quick else [30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0]
    out = {"targets": targets, "curve": curve, "codecs": list(PEER_CODECS), "volumes": {}}
    out["sz3"] = package_version("pysz") if pysz is not None else None
    out["zfp"] = package_version("zfpy") if zfpy is not None else None
    for name, arr in vols.items():
        print(f"[bench_codec] peers: {name}", flush=True)
        out["volumes"][name] = _peer_volume(arr, targets, curve, 8 if quick else 20)
    return out


def peers_summary(res: dict, t: float) -> dict:
    """Per volume at ``t`` dB: each codec's bits/voxel and CVR v2's ratio over each (other
    codec's bits / v2's bits: above 1 means v2 is smaller); geometric means over volumes."""
    per, ratios = {}, {c: [] for c in PEER_CODECS[1:]}
    for name, e in res["volumes"].items():
        at = e["at"].get(str(t))
        if not at or not at.get("CVR v2 (DCT)"):
            continue
        v2 = at["CVR v2 (DCT)"]
        row = {"bpv": at, "v2_over": {}}
        for c in PEER_CODECS[1:]:
            r = at[c] / v2 if at.get(c) else None
            row["v2_over"][c] = r
            ratios[c].append(r)
        per[name] = row
    return {"per_volume": per, "geomean": {c: geomean(v) for c, v in ratios.items()}}


def throughput_volume(quick: bool) -> tuple[str, np.ndarray]:
    """The throughput volume: bonsai resampled trilinearly to 512^3 uint8 (a real CT at
    the size the throughput figures are quoted for), else the synthetic smooth volume;
    32^3 in quick mode."""
    size = 32 if quick else 512
    src = load_shared("bonsai")
    if src is None:
        return f"synthetic {size}^3", synthetic_smooth(size)
    from scipy import ndimage

    zoom = [size / s for s in src.shape]
    big = ndimage.zoom(src.astype(np.float32), zoom, order=1, prefilter=False)
    return f"bonsai resampled to {size}^3", np.clip(np.rint(big), 0, 255).astype(np.uint8)


THROUGHPUT_CASES = (  # (label, transform, threads); None threads = every core
    ("v2 (DCT), 1 thread", "dct", 1),
    ("v2 (DCT), all cores", "dct", None),
    ("v1 (DHT), all cores", "dht", None),
)


def part_throughput(quick: bool) -> dict:
    """Encode and decode MB/s of raw uint8 at 40 dB, n = 8, per :data:`THROUGHPUT_CASES`."""
    label, arr = throughput_volume(quick)
    vol = as_volume(arr)
    repeat = 1 if quick else 3
    out = {"volume": label, "shape": list(arr.shape), "raw_bytes": arr.nbytes, "psnr": 40.0}
    out.update(repeat=repeat, cores=os.cpu_count(), rows=[])
    out["loadavg_start"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    settings = {tr: codec.EncodeSettings(psnr=40.0, transform=tr) for tr in ("dct", "dht")}
    cvs = {tr: codec.encode(vol, s) for tr, s in settings.items()}  # warm-up, and the files
    blobs = {tr: cvrfile.to_bytes(cv) for tr, cv in cvs.items()}
    enc, dec = {}, {}
    for case, tr, th in THROUGHPUT_CASES:
        enc[case] = lambda tr=tr, th=th: codec.encode(vol, settings[tr], threads=th)
        dec[case] = lambda tr=tr, th=th: codec.decode(cvrfile.from_bytes(blobs[tr]), threads=th)
    t_enc, t_dec = interleaved(enc, repeat, warmup=0), interleaved(dec, repeat, warmup=1)
    for case, tr, th in THROUGHPUT_CASES:
        (me, runs_e), (md, runs_d) = t_enc[case], t_dec[case]
        out["rows"].append(
            {
                "case": case,
                "transform": tr,
                "threads": th or os.cpu_count(),
                "psnr": cvs[tr].stats["psnr_db"],
                "ratio": arr.nbytes / len(blobs[tr]),
                "encode_s": me,
                "decode_s": md,
                "encode_runs": runs_e,
                "decode_runs": runs_d,
                "encode_MBps": arr.nbytes / me / 1e6,
                "decode_MBps": arr.nbytes / md / 1e6,
            }
        )
    out["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return out


# ============================================================================ plots


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def plot_table2(res: dict, out: Path) -> list[str]:
    plt = _plt()
    if plt is None or not res.get("volumes"):
        return []
    names = list(res["volumes"])
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4.5), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        e = res["volumes"][name]
        for i, n in enumerate(res["ns"]):
            col = f"C{i}"
            for ov, ls in ((1, "-"), (0, "--")):
                r = e["rows"][f"n{n}_ov{ov}"]
                cs = sorted(int(c) for c in r["c_sweep"])
                ax.plot(
                    cs,
                    [r["c_sweep"][str(c)]["ratio"] for c in cs],
                    ls,
                    color=col,
                    marker=".",
                    label=f"n={n}, overlap={ov}",
                )
            pr = e["rows"][f"n{n}_ov1"]["paper_ratio"]
            if pr:
                ax.plot(
                    [PAPER_C],
                    [pr],
                    "*",
                    color=col,
                    ms=14,
                    mec="k",
                    label=f"paper n={n} ({e['paper'].split()[0]})",
                )
        ax.axvline(PAPER_C, color="0.6", lw=0.8)
        ax.set_yscale("log")
        ax.set_xlabel("c (bits mode, Eq. 4)")
        ax.set_ylabel("compression ratio (original / .cvr bytes)")
        ax.set_title(f"{name} {tuple(e['shape'])} {e['dtype']}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fn = "table2_ratio_vs_c.png"
    fig.savefig(out / fn, dpi=110)
    plt.close(fig)
    return [fn]


def plot_rd(res: dict, out: Path) -> list[str]:
    plt = _plt()
    if plt is None or not res.get("volumes"):
        return []
    names = list(res["volumes"])
    cols = 3
    rows = -(-(len(names) + 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    flat = axes.ravel()
    ratio_curves = {}
    for ax, name in zip(flat, names, strict=False):
        e = res["volumes"][name]
        for i, n in enumerate(res["ns"]):
            pts = sorted(e["cvr"][str(n)].values(), key=lambda p: p["psnr"])
            ax.plot(
                [p["psnr"] for p in pts],
                [p["bpv"] for p in pts],
                "-o",
                ms=3,
                color=f"C{i}",
                label=f"CVR n={n}",
            )
        if e.get("zfp_curve"):
            zc = [p for p in e["zfp_curve"] if _finite(p["psnr"]) and p["psnr"] <= 75]
            ax.plot(
                [p["psnr"] for p in zc],
                [p["bpv"] for p in zc],
                "-s",
                ms=3,
                color="k",
                label="zfp (tolerance 2^k)",
            )
            n_ref = 8 if "8" in e["cvr"] else res["ns"][0]
            rc = []
            for p in sorted(e["cvr"][str(n_ref)].values(), key=lambda p: p["psnr"]):
                z = curve_interp(e["zfp_curve"], p["psnr"])
                if z is not None:
                    rc.append((p["psnr"], z / p["bpv"]))
            ratio_curves[name] = (n_ref, rc)
        tv = sorted(e["trivial"].values(), key=lambda p: p["psnr"])
        ax.plot(
            [p["psnr"] for p in tv],
            [p["bpv"] for p in tv],
            "-^",
            ms=3,
            color="C3",
            label="uniform quantizer + zlib",
        )
        ax.set_yscale("log")
        ax.set_xlabel("PSNR (dB, peak = value range)")
        ax.set_ylabel("bits / voxel")
        ax.set_title(f"{name} {tuple(e['shape'])} {e['dtype']}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    last = flat[len(names)]
    for name, (_n_ref, rc) in ratio_curves.items():
        if rc:
            last.plot([a for a, _ in rc], [b for _, b in rc], "-o", ms=3, label=name)
    last.axhline(1.0, color="k", lw=0.8)
    last.axhline(1.5, color="0.5", lw=0.8, ls="--")
    last.set_xlabel("PSNR (dB)")
    last.set_ylabel("zfp bits / CVR bits (n=8)")
    last.set_title("advantage over zfp (>1: CVR smaller)")
    last.grid(True, alpha=0.3)
    if any(rc for _, rc in ratio_curves.values()):
        last.legend(fontsize=7)
    for ax in flat[len(names) + 1 :]:
        ax.set_visible(False)
    fig.tight_layout()
    fn = "rd_bits_vs_psnr.png"
    fig.savefig(out / fn, dpi=110)
    plt.close(fig)
    return [fn]


def plot_levers(res: dict, out: Path) -> list[str]:
    plt = _plt()
    if plt is None or not res.get("volumes"):
        return []
    summ = lever_summary(res)
    keys = list(summ)
    big = [lab for g, lab, _ in res["levers"] if g == "overlap"]
    small = [lab for g, lab, _ in res["levers"] if g != "overlap"]
    fig, axes = plt.subplots(
        1, 2, figsize=(1.0 * len(small) + 6, 4.2), gridspec_kw={"width_ratios": [1, 4]}
    )
    w = 0.8 / max(len(keys), 1)
    for ax, labels in zip(axes, (big, small), strict=True):
        x = np.arange(len(labels))
        for i, k in enumerate(keys):
            vals = [100.0 * ((summ[k].get(lab) or 1.0) - 1.0) for lab in labels]
            ax.bar(x + (i - (len(keys) - 1) / 2) * w, vals, w, label=k.replace("_", ", "))
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, labels, rotation=15)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("file size change vs defaults (%)\n(geometric mean over volumes)")
    axes[1].set_title("levers at the same PSNR (negative = smaller files)")
    axes[1].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fn = "levers.png"
    fig.savefig(out / fn, dpi=110)
    plt.close(fig)
    return [fn]


# ============================================================================ report


def _at_target(r: dict, slope: float | None, t: float) -> float:
    """File bytes brought to exactly ``t`` dB with the local log-rate slope."""
    if slope is None or not _finite(r["psnr"]):
        return float(r["bytes"])
    return float(r["bytes"]) * math.exp(-slope * (r["psnr"] - t))


def lever_summary(res: dict, normalized: bool = True) -> dict:
    """{'40dB_n8': {label: geomean(bytes_variant / bytes_default)}} over the volumes.

    ``normalized``: both sizes first brought to exactly the target PSNR (see
    :func:`_at_target`), so the 1/16-octave landing of PSNR mode is not mistaken
    for an effect of the lever.
    """
    out = {}
    names = list(res["volumes"])
    if not names:
        return out
    for key in res["volumes"][names[0]]:
        t = float(key.split("dB")[0])
        out[key] = {}
        for _, label, _ in res["levers"]:
            rel = []
            for v in names:
                e = res["volumes"][v].get(key)
                if not e:
                    continue
                sl = e.get("_slope") if normalized else None
                rel.append(_at_target(e[label], sl, t) / _at_target(e["default"], sl, t))
            out[key][label] = geomean(rel)
    return out


def _verdict(rel: float | None) -> str:
    if rel is None:
        return "—"
    if rel < 0.99:
        return f"helps ({100 * (1 - rel):.1f}% smaller)"
    if rel > 1.01:
        return f"hurts ({100 * (rel - 1):.1f}% larger)"
    return f"neutral ({100 * (rel - 1):+.1f}%)"


def report_table2(res: dict) -> str:
    L = ["## 1. Table 2 of the paper (bits mode, c = 10)", ""]
    L.append(
        "Ratio = original bytes (stored dtype) / bytes of the real `.cvr` file "
        "(`len(core.format.cvrfile.to_bytes(cv))`: header, Huffman table, index and payload). "
        "PSNR uses peak = the volume's value range. \"ov1\" is the paper's (n+2)^3 "
        'expanded subcube, "ov0" stores n^3. The paper\'s figures are hipip, which has '
        "exactly neghip's size (66^3 bytes); for headsq_ct the nearest paper figures are its "
        "*lobster* CT (a different volume) and are only a scale reference."
    )
    L.append("")
    for name, e in res["volumes"].items():
        L.append(f"### {name} {tuple(e['shape'])} {e['dtype']}, {e['raw_bytes']:,} bytes")
        L.append("")
        hdr = [
            "n",
            "paper",
            "ov1 ratio",
            "ov1 PSNR",
            "ov0 ratio",
            "ov0 PSNR",
            "c for paper ratio ov1 (PSNR)",
            "c for paper ratio ov0 (PSNR)",
            "ratio @40 dB ov1",
            "ratio @40 dB ov0",
        ]
        rows = []
        for n in res["ns"]:
            r1, r0 = e["rows"][f"n{n}_ov1"], e["rows"][f"n{n}_ov0"]

            def need(r):
                if r["paper_ratio"] is None:
                    return "—"
                c = r["c_needed"]
                if c is None:
                    lo = min(int(k) for k in r["c_sweep"])
                    ratio = r["c_sweep"][str(lo)]["ratio"]
                    return f"not reached (c={lo}: {ratio:.1f}:1)"
                p = r["c_sweep"][str(c)]
                return f"c={c} ({p['ratio']:.1f}:1, {p['psnr']:.1f} dB)"

            pr = r1["paper_ratio"]
            rows.append(
                [
                    str(n),
                    f"{pr:.0f}:1" if pr else "—",
                    f"{r1['at_c10']['ratio']:.2f}:1",
                    r1["at_c10"]["psnr"],
                    f"{r0['at_c10']['ratio']:.2f}:1",
                    r0["at_c10"]["psnr"],
                    need(r1),
                    need(r0),
                    f"{r1['at_40db']['ratio']:.1f}:1 ({r1['at_40db']['psnr']:.1f} dB)",
                    f"{r0['at_40db']['ratio']:.1f}:1 ({r0['at_40db']['psnr']:.1f} dB)",
                ]
            )
        L.append(md_table(hdr, rows))
        L.append("")
        L.append(f"Where the bytes go at c = {PAPER_C}:")
        L.append("")
        hdr = [
            "n, overlap",
            "(n+2o)^3/n^3",
            "empty subcubes",
            "stored coef / voxel",
            "nonzero of stored",
            "nonzero / voxel",
            "bits / nonzero",
            "payload B",
            "header+table+index+framing B",
            "bits / voxel",
        ]
        rows = []
        for n in res["ns"]:
            for ov in (1, 0):
                r = e["rows"][f"n{n}_ov{ov}"]
                d = r["at_c10"]
                s = d["sections"]
                rows.append(
                    [
                        f"{n}, {ov}",
                        r["inflation"],
                        f"{d['n_empty']}/{d['n_subcubes']} "
                        f"({100 * d['n_empty'] / d['n_subcubes']:.0f}%)",
                        d["coefs_per_voxel"],
                        f"{100 * d['nnz_frac']:.1f}%",
                        d["nnz_per_voxel"],
                        d["bits_per_nz"],
                        f"{s['payload']:,}",
                        f"{s['header']}+{s['table']}+{s['index']}+{s['framing']}",
                        d["bpv"],
                    ]
                )
        L.append(md_table(hdr, rows))
        L.append("")
        L.extend(table2_explain(name, e, res))
        L.append("")
    L.append("![compression ratio vs c](table2_ratio_vs_c.png)")
    L.append("")
    return "\n".join(L)


def table2_explain(name: str, e: dict, res: dict) -> list[str]:
    """Numbers-backed explanation of the gap to the paper (for the n=8 paper row)."""
    out = []
    n = 8 if "n8_ov1" in e["rows"] else res["ns"][0]
    r1, r0 = e["rows"][f"n{n}_ov1"], e["rows"][f"n{n}_ov0"]
    d1, d0 = r1["at_c10"], r0["at_c10"]
    raw = e["raw_bytes"]
    vox = int(np.prod(e["shape"]))
    bits_src = 8 * raw / vox
    prod1 = d1["coefs_per_voxel"] * d1["nnz_frac"] * d1["bits_per_nz"]
    out.append(f"**Why the ratios differ ({name}, n = {n}).**")
    out.append("")
    out.append(
        f"- Eq. 4 sets each subcube's step to R_i/2^c, so at c = {PAPER_C} every subcube keeps "
        f"about {PAPER_C} bits of precision relative to its own AC range, whatever its content: "
        f"the decoded PSNR is {d1['psnr']:.1f} dB (overlap) / {d0['psnr']:.1f} dB (none), "
        "far above the 40-50 dB used for rate-distortion below; "
        f"{100 * d1['nnz_frac']:.0f}% (overlap) and "
        f"{100 * d0['nnz_frac']:.0f}% (none) of the stored coefficients are nonzero and each costs "
        f"{d1['bits_per_nz']:.1f} / {d0['bits_per_nz']:.1f} bits."
    )
    out.append(
        f"- bits/voxel = stored coefficients per voxel x nonzero fraction x bits per nonzero "
        f"(+ overhead): {d1['coefs_per_voxel']:.2f} x {d1['nnz_frac']:.3f} x "
        f"{d1['bits_per_nz']:.2f} = {prod1:.2f}"
        f" with overlap, against {bits_src:.0f} bits/voxel for the source."
    )
    out.append(
        f"- Overlap multiplies the coefficients by (n+2)^3/n^3 = {r1['inflation']:.2f} "
        f"({d1['coefs_per_voxel']:.2f} vs {d0['coefs_per_voxel']:.2f} stored coefficients per "
        f"voxel after dropping empty subcubes); at the same c the overlapped file is "
        f"{d1['bytes'] / d0['bytes']:.2f}x the other ({d1['bytes']:,} vs {d0['bytes']:,} bytes)."
    )
    pr = r1["paper_ratio"]
    if pr:
        target_bytes = raw / pr
        nonempty = d1["n_subcubes"] - d1["n_empty"]
        out.append(
            f"- The paper's {pr:.0f}:1 is {target_bytes:,.0f} bytes = "
            f"{8 * target_bytes / vox:.3f} bits/voxel, i.e. {target_bytes / max(nonempty, 1):.1f} "
            f"bytes per non-empty {n + 2}^3 subcube ({nonempty} of {d1['n_subcubes']}): "
            f"about {8 * target_bytes / max(nonempty, 1) / (n + 2) ** 3:.3f} bits per stored "
            f"coefficient. Our overhead alone (header {d1['sections']['header']} B, Huffman table "
            f"{d1['sections']['table']} B, index {d1['sections']['index']} B) is "
            f"{d1['overhead_bytes']:,} bytes, {100 * d1['overhead_bytes'] / target_bytes:.0f}% "
            f"of that budget."
        )
        c1 = r1["c_needed"]
        if c1 is None:
            lo = min(int(k) for k in r1["c_sweep"])
            p = r1["c_sweep"][str(lo)]
            what = " (step = the subcube's whole AC range)" if lo == 0 else ", the smallest tried,"
            out.append(
                f"- Even c = {lo}{what} gives only "
                f"{p['ratio']:.1f}:1 at {p['psnr']:.1f} dB with overlap: the paper's ratio is not "
                f"reachable with Eq. 4 steps and a real, self-describing file."
            )
        else:
            p = r1["c_sweep"][str(c1)]
            out.append(
                f"- The paper's ratio needs c <= {c1} here ({p['ratio']:.1f}:1 at "
                f"{p['psnr']:.1f} dB, overlap on)."
            )
        a40 = r0["at_40db"]
        out.append(
            f"- A PSNR target instead of a fixed c spends bits where the error is: at 40 dB "
            f"(no overlap) the ratio is {a40['ratio']:.1f}:1 "
            f"({a40['ratio'] / pr:.2f}x the paper's figure)."
        )
    return out


def cvr_exact_bpv(points: dict, t: float) -> float | None:
    """CVR bits/voxel at exactly ``t`` dB: log-rate interpolation between the point encoded
    for ``t`` (PSNR >= t) and the best point below ``t`` on its curve."""
    above = points.get(str(t))
    below = [p for p in points.values() if _finite(p["psnr"]) and p["psnr"] < t]
    if above is None or not below:
        return None
    return interp_rate(t, above, max(below, key=lambda p: p["psnr"]))


def rd_summary(res: dict, t: float) -> dict:
    """Per volume and per n at target t: ratios vs zfp (interp/bisection) and trivial."""
    summ = {"per_volume": {}, "geomean": {}}
    key = str(t)
    for name, e in res["volumes"].items():
        if name.startswith("synthetic"):
            continue
        row = {}
        tr = e["trivial"][key]
        z = e["zfp"].get(key) if e.get("zfp") else None
        for n in res["ns"]:
            c = e["cvr"][str(n)][key]
            ce = cvr_exact_bpv(e["cvr"][str(n)], t)
            row[str(n)] = {
                "cvr_ratio": c["ratio"],
                "cvr_psnr": c["psnr"],
                "vs_zfp_interp": z["interp_bpv"] / c["bpv"] if z else None,
                "vs_zfp_above": z["above"]["bpv"] / c["bpv"] if z else None,
                "vs_trivial": tr["bpv"] / c["bpv"],
                "vs_zfp_both_exact": z["interp_bpv"] / ce if z and ce else None,
            }
        best = min(res["ns"], key=lambda n: e["cvr"][str(n)][key]["bpv"])
        row["best"] = dict(row[str(best)], n=best)
        summ["per_volume"][name] = row
    for n in [str(n) for n in res["ns"]] + ["best"]:
        vals = [summ["per_volume"][v][n] for v in summ["per_volume"]]
        summ["geomean"][n] = {
            k: geomean([x[k] for x in vals])
            for k in (
                "cvr_ratio",
                "vs_zfp_interp",
                "vs_zfp_above",
                "vs_trivial",
                "vs_zfp_both_exact",
            )
        }
    return summ


def report_rd(res: dict) -> str:
    L = ["## 2. Rate-distortion against zfp and a trivial codec", ""]
    L.append(
        f"CVR: PSNR mode, other settings default (format 2: the DCT, overlap 0, dead zone "
        f"{_DEFAULT_DZ}, flat table, the paper's zig-zag); its global step is searched to land "
        "within 0.1 dB above the target (shown). zfp: zfpy "
        "fixed-accuracy on float32; its tolerance only acts through floor(log2 tol), so "
        "bisection lands on the largest "
        'power-of-two tolerance meeting the target ("zfp ≥", its PSNR shown), and "zfp @t" '
        "interpolates bits/voxel linearly in log-rate between that point and the next failing "
        "one to exactly the target. Trivial: one global uniform quantizer (step bisected to "
        "land within 0.01 dB above the target) + zlib -9 on int16/int32 codes, "
        f"+{TRIVIAL_HEADER} B header (the same codes stored as uint8 where they fit are shown "
        "as a side column, not used in the ratios). Sizes are whole files; "
        'bits/voxel = 8 x bytes / voxels; "CVR non-payload B" is the header + Huffman table + '
        "index + framing of the .cvr files (n = " + "/".join(str(n) for n in res["ns"]) + "). "
        '"x zfp" = zfp bits / CVR bits at the same target (> 1: CVR is smaller); '
        '"both@t" also brings CVR to exactly the target (log-rate interpolation between '
        "its point for the target and its curve point below it), the like-for-like figure."
    )
    L.append("")
    for t in res["targets"]:
        key = str(t)
        L.append(f"### {t:g} dB")
        L.append("")
        hdr = ["volume"]
        for n in res["ns"]:
            hdr += [f"CVR n={n} ratio (dB)", f"bpv n={n}"]
        hdr += [
            "zfp ≥ ratio (dB)",
            "zfp @t ratio",
            "zfp @t bpv",
            "trivial ratio",
            "trivial bpv",
            "trivial bpv, uint8 codes",
            "CVR non-payload B",
        ]
        rows = []
        for name, e in res["volumes"].items():
            r = [name]
            for n in res["ns"]:
                c = e["cvr"][str(n)][key]
                r += [f"{c['ratio']:.1f} ({c['psnr']:.2f})", c["bpv"]]
            z = e["zfp"].get(key) if e.get("zfp") else None
            if z:
                r += [
                    f"{z['above']['ratio']:.1f} ({z['above']['psnr']:.2f})",
                    f"{z['interp_ratio']:.1f}",
                    z["interp_bpv"],
                ]
            else:
                r += ["—", "—", "—"]
            tr = e["trivial"][key]
            r += [f"{tr['ratio']:.1f}", tr["bpv"], tr.get("bpv_uint8_codes")]
            r.append(
                " / ".join(str(e["cvr"][str(n)][key].get("overhead_bytes", "?")) for n in res["ns"])
            )
            rows.append(r)
        L.append(md_table(hdr, rows, digits=3))
        L.append("")
        summ = rd_summary(res, t)
        if summ["per_volume"]:
            hdr = ["volume"] + [f"n={n}: x zfp@t / x zfp≥ / x trivial / both@t" for n in res["ns"]]
            hdr += ["best n"]
            rows = []
            for name, row in summ["per_volume"].items():
                r = [name]
                for n in [str(n) for n in res["ns"]]:
                    x = row[n]
                    r.append(
                        f"{fmt(x['vs_zfp_interp'])} / {fmt(x['vs_zfp_above'])} / "
                        f"{fmt(x['vs_trivial'])} / {fmt(x['vs_zfp_both_exact'])}"
                    )
                r.append(str(row["best"]["n"]))
                rows.append(r)
            g = summ["geomean"]
            r = ["**geometric mean**"]
            for n in [str(n) for n in res["ns"]]:
                r.append(
                    f"**{fmt(g[n]['vs_zfp_interp'])} / {fmt(g[n]['vs_zfp_above'])} / "
                    f"{fmt(g[n]['vs_trivial'])} / {fmt(g[n]['vs_zfp_both_exact'])}**"
                )
            r.append(
                f"best-n: {fmt(g['best']['vs_zfp_interp'])} / "
                f"{fmt(g['best']['vs_zfp_above'])} / {fmt(g['best']['vs_trivial'])} / "
                f"{fmt(g['best']['vs_zfp_both_exact'])}"
            )
            rows.append(r)
            L.append(md_table(hdr, rows))
            L.append("")
            if t == 40.0:
                L.extend(rd_goal_lines(summ, res["ns"]))
                L.append("")
    L.append("![bits per voxel vs PSNR](rd_bits_vs_psnr.png)")
    L.append("")
    return "\n".join(L)


def rd_goal_lines(summ: dict, ns: list[int]) -> list[str]:
    g = summ["geomean"]
    out = ["Goal at 40 dB: ≥ 1.5x zfp and ≥ 1.2x the trivial codec (geometric means):", ""]
    for n in [str(n) for n in ns] + ["best"]:
        z, tr = g[n]["vs_zfp_interp"], g[n]["vs_trivial"]
        ok_z = "met" if z is not None and z >= 1.5 else "not met"
        ok_t = "met" if tr is not None and tr >= 1.2 else "not met"
        lab = f"n = {n}" if n != "best" else "best n per volume"
        out.append(
            f"- {lab}: {fmt(z)}x zfp (interpolated; {ok_z}), "
            f"{fmt(g[n]['vs_zfp_above'])}x zfp at its bisected point, "
            f"{fmt(g[n]['vs_zfp_both_exact'])}x zfp with both at exactly 40 dB, "
            f"{fmt(tr)}x trivial ({ok_t})."
        )
    return out


def report_levers(res: dict) -> str:
    L = ["## 3. Levers (one setting changed from the defaults)", ""]
    L.append(
        f"PSNR mode; defaults are the DCT (format 2), overlap 0, dead zone θ = {_DEFAULT_DZ}, "
        "frequency weight w = 0, the paper's zig-zag. Each cell is the geometric mean over "
        "the volumes of "
        "file bytes(variant) / file bytes(default) at the same target (< 1: the lever "
        "helps). Every encode meets the target (PSNR mode searches the step for each "
        "variant), but lands up to 0.1 dB (the DHT: 0.4 dB) above it, which alone "
        "moves sizes by up to a few percent; so both sizes are first brought to exactly the "
        "target with the local slope d ln(bytes)/d PSNR of the defaults (measured from a "
        f"second encode {LEVER_DB:g} dB lower). The raw (as landed) ratios follow the "
        "normalized table."
    )
    L.append("")
    summ = lever_summary(res)
    keys = list(summ)
    hdr = ["lever"] + [k.replace("_", ", ") for k in keys]
    rows = []
    for _, label, _ in res["levers"]:
        rows.append([label] + [fmt(summ[k][label], 3) for k in keys])
    L.append(md_table(hdr, rows))
    L.append("")
    raw = lever_summary(res, normalized=False)
    L.append("As landed (not normalized to the exact target):")
    L.append("")
    rows = [[label] + [fmt(raw[k][label], 3) for k in keys] for _, label, _ in res["levers"]]
    L.append(md_table(hdr, rows))
    L.append("")
    # Per-volume detail at the first key, as absolute ratios.
    k0 = "40dB_n8" if "40dB_n8" in keys else keys[0]
    L.append(f"Per volume at {k0.replace('_', ', ')} (compression ratio; default first):")
    L.append("")
    labels = ["default"] + [lab for _, lab, _ in res["levers"]]
    hdr = ["volume"] + labels
    rows = []
    for name, e in res["volumes"].items():
        rows.append([name] + [f"{e[k0][lab]['ratio']:.2f}" for lab in labels])
    L.append(md_table(hdr, rows))
    L.append("")
    L.append("Findings (geometric mean, all keys):")
    L.append("")
    for group in ("overlap", "deadzone", "freq_weight", "zigzag"):
        labs = [lab for g, lab, _ in res["levers"] if g == group]
        parts = []
        for lab in labs:
            vals = ", ".join(f"{k.replace('_', ' ')}: {_verdict(summ[k][lab])}" for k in keys)
            parts.append(f"{lab} → {vals}")
        base = {
            "overlap": "overlap=0",
            "deadzone": f"θ={_DEFAULT_DZ}",
            "freq_weight": "w=0",
            "zigzag": "ranked",
        }[group]
        L.append(f"- **{group}** (vs {base}): " + "; ".join(parts))
    L.append("")
    L.append("![levers](levers.png)")
    L.append("")
    return "\n".join(L)


def plot_peers(res: dict, out: Path) -> list[str]:
    """Bits/voxel against PSNR, every codec of the peers part, one panel per volume."""
    plt = _plt()
    if plt is None or not res.get("volumes"):
        return []
    names = list(res["volumes"])
    cols = 3
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    style = {"CVR v2 (DCT)": "-o", "CVR v1 (DHT)": "--o", "zfp": "-s", "SZ3": "-D"}
    for ax, name in zip(axes.ravel(), names, strict=False):
        e = res["volumes"][name]
        for i, c in enumerate(PEER_CODECS):
            if not e.get(c):
                continue
            pts = [p.get("above", p) for p in e[c].values()]
            pts = sorted((p for p in pts if _finite(p["psnr"])), key=lambda p: p["psnr"])
            ax.plot(
                [p["psnr"] for p in pts],
                [p["bpv"] for p in pts],
                style.get(c, "-^"),
                ms=3,
                color=f"C{i}",
                label=c,
            )
        ax.set_yscale("log")
        ax.set_xlabel("PSNR (dB, peak = value range)")
        ax.set_ylabel("bits / voxel")
        ax.set_title(f"{name} {tuple(e['shape'])} {e['dtype']}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(names) :]:
        ax.set_visible(False)
    fig.tight_layout()
    fn = "peers_bits_vs_psnr.png"
    fig.savefig(out / fn, dpi=110)
    plt.close(fig)
    return [fn]


def report_peers(res: dict) -> str:
    """Section: CVR v2 against v1, zfp, SZ3 and the trivial codec, per volume."""
    L = ["## 4. CVR v2 against other codecs", ""]
    L.append(
        "Bits per voxel of the file (native bytes x 8 / voxels) at exactly the target PSNR "
        "(peak = the volume's value range), n = 8. CVR: PSNR mode (`--psnr T`) at each curve "
        "target, interpolated in log-rate between the point encoded for T and the best point "
        "below it; zfp (`zfpy` fixed accuracy) and SZ3 (`pysz`, absolute error bound, on the "
        "float32 copy) bisected to just above T and interpolated the same way; trivial: one "
        "uniform quantizer + zlib -9. 'x' columns: the other codec's bits over CVR v2's "
        f"(above 1: v2 is smaller). SZ3 {res.get('sz3') or 'not installed'}, zfp "
        f"{res.get('zfp') or 'not installed'}. Plot: `peers_bits_vs_psnr.png`."
    )
    L.append("")
    others = PEER_CODECS[1:]
    for t in res["targets"]:
        summ = peers_summary(res, t)
        L.append(f"### {t:g} dB")
        L.append("")
        hdr = ["volume", *(f"{c} bpv" for c in PEER_CODECS), *(f"x {c}" for c in others)]
        rows = []
        for name, r in summ["per_volume"].items():
            e = res["volumes"][name]
            rows.append(
                [
                    f"{name} {'x'.join(map(str, e['shape']))} {e['dtype']}",
                    *(r["bpv"].get(c) for c in PEER_CODECS),
                    *(r["v2_over"].get(c) for c in others),
                ]
            )
        g = summ["geomean"]
        rows.append(["**geometric mean**", *([""] * len(PEER_CODECS)), *(g[c] for c in others)])
        L.append(md_table(hdr, rows, digits=3))
        L.append("")
        worst = (
            {
                c: min((r["v2_over"][c] or math.inf) for r in summ["per_volume"].values())
                for c in others
            }
            if summ["per_volume"]
            else {}
        )
        if worst:
            L.append(
                "Smallest per-volume advantage of v2: "
                + ", ".join(f"{fmt(v, 3)}x {c}" for c, v in worst.items())
                + "."
            )
            L.append("")
    L.extend(_peers_overhead(res))
    return "\n".join(L)


def _peers_overhead(res: dict) -> list[str]:
    """Where a v2 file's bytes go at the first target: header, tables, the index (the
    price of random access: one stream length per stored subcube and per DC row) and the
    payload, as shares of the file."""
    t = str(res["targets"][0])
    L = [f"File sections of CVR v2 at {float(t):g} dB (share of the file):", ""]
    hdr = ["volume", "file bytes", "header", "tables", "index", "payload"]
    rows = []
    for name, e in res["volumes"].items():
        sec = e["CVR v2 (DCT)"][t].get("sections")
        if not sec:
            continue
        tot = sec["total"]
        cells = [f"{100 * sec[k] / tot:.1f}%" for k in ("header", "table", "index", "payload")]
        rows.append([name, str(tot), *cells])
    L.append(md_table(hdr, rows))
    L.append("")
    return L


def report_throughput(res: dict) -> str:
    L = ["## 5. Throughput", ""]
    L.append(
        f"{res['volume']} ({'x'.join(map(str, res['shape']))} uint8, "
        f"{res['raw_bytes'] / 1e6:.0f} MB raw), `--psnr {res['psnr']:g}`, n = 8, on "
        f"{res['cores']} cores. MB/s = raw source bytes (1 byte/voxel) per second of wall time; "
        f"medians of {res['repeat']} interleaved runs after one warm-up. Encode includes the "
        "step search and the stats; decode is `decode(from_bytes(blob))` (checksums, parse, "
        "entropy decoding, inverse transform)."
    )
    L.append("")
    hdr = ["case", "PSNR dB", "ratio", "encode s", "encode MB/s", "decode s", "decode MB/s"]
    rows = [
        [
            r["case"],
            r["psnr"],
            r["ratio"],
            r["encode_s"],
            r["encode_MBps"],
            r["decode_s"],
            r["decode_MBps"],
        ]
        for r in res["rows"]
    ]
    L.append(md_table(hdr, rows))
    L.append("")
    la, lb = res.get("loadavg_start"), res.get("loadavg_end")
    if la and lb:
        L.append(f"Load average (1 min): {la[0]:.1f} at the start, {lb[0]:.1f} at the end.")
        L.append("")
    return "\n".join(L)


def headline(data: dict) -> list[str]:
    """The few numbers that answer "what does the codec achieve" (top of the report)."""
    L = ["## Headline", ""]
    t2 = data.get("table2", {}).get("volumes", {}).get("neghip")
    if t2:
        cells = []
        for n in (2, 4, 8):
            r1, r0 = t2["rows"].get(f"n{n}_ov1"), t2["rows"].get(f"n{n}_ov0")
            if r1 and r0 and r1["paper_ratio"]:
                cells.append(
                    f"n={n}: {r1['at_c10']['ratio']:.2f}:1 with overlap / "
                    f"{r0['at_c10']['ratio']:.2f}:1 without (paper {r1['paper_ratio']:.0f}:1)"
                )
        if cells:
            L.append(
                f"- Table 2 on neghip (hipip size) at c = {PAPER_C}: " + "; ".join(cells) + "."
            )
    rd = data.get("rd")
    if rd and 40.0 in rd.get("targets", []):
        g = rd_summary(rd, 40.0)["geomean"]
        cells = [
            f"n={n}: {fmt(g[str(n)]['vs_zfp_interp'])}x zfp, "
            f"{fmt(g[str(n)]['vs_trivial'])}x trivial"
            for n in rd["ns"]
        ]
        cells.append(
            f"best n per volume: {fmt(g['best']['vs_zfp_interp'])}x zfp, "
            f"{fmt(g['best']['vs_trivial'])}x trivial"
        )
        L.append(
            "- 40 dB, geometric mean over the volumes of (other codec bits / CVR bits), "
            "zfp interpolated to exactly 40 dB: "
            + "; ".join(cells)
            + " (goal: 1.5x zfp, 1.2x trivial)."
        )
    lv = data.get("levers")
    if lv and lv.get("volumes"):
        summ = lever_summary(lv)
        k = "40dB_n8" if "40dB_n8" in summ else next(iter(summ))
        cells = [f"{lab} {fmt(summ[k][lab], 3)}" for _, lab, _ in lv["levers"]]
        L.append(
            f"- Levers at {k.replace('_', ', ')} (file size relative to the defaults): "
            + ", ".join(cells)
            + "."
        )
    pe = data.get("peers")
    if pe and pe.get("volumes"):
        for t in pe["targets"]:
            g = peers_summary(pe, t)["geomean"]
            L.append(
                f"- {t:g} dB, n = 8, geometric mean over the volumes of (other codec's bits / "
                "CVR v2's bits): " + ", ".join(f"{fmt(g[c])}x {c}" for c in PEER_CODECS[1:]) + "."
            )
    tp = data.get("throughput")
    if tp and "rows" in tp and tp["rows"] and "case" in tp["rows"][0]:
        cells = [
            f"{r['case']}: encode {r['encode_MBps']:.0f} MB/s, decode {r['decode_MBps']:.0f} MB/s"
            for r in tp["rows"]
        ]
        L.append(f"- Throughput on {tp['volume']}: " + "; ".join(cells) + ".")
    L.append("")
    return L


def write_report(out: Path, data: dict) -> Path:
    meta = data.get("meta", {})
    L = ["# CVR codec benchmarks", ""]
    L.append(
        "Generated by `benchmarks/bench_codec.py`; raw numbers in "
        f"[`{JSON_NAME}`]({JSON_NAME}). Paper: Chiueh et al., *Integrated Volume Compression "
        "and Visualization*, Section 2 and Table 2."
    )
    L.append("")
    L.append(f"- command: `{meta.get('command', '?')}`")
    for part in PARTS:
        if part in data:
            when = data[part].get("_run", {})
            L.append(
                f"- {part}: run {when.get('date', '?')}, {when.get('seconds', 0):.0f} s"
                f"{' (quick)' if when.get('quick') else ''}"
            )
    L.append(f"- code: its git revision is stored in `{JSON_NAME}` (`meta.source`)")
    L.append(
        f"- data: `{meta.get('data_root', '?')}` (volumes: {', '.join(meta.get('volumes', []))})"
    )
    L.append("")
    L.extend(headline(data))
    L.append("Machine:")
    L.append("")
    if "machine" in meta:
        L.append(machine_md(meta["machine"]))
    L.append("")
    L.append(
        "Other processes shared this 2-core machine, so times are medians and every ratio "
        "compares numbers measured in the same run."
    )
    L.append("")
    writers = {
        "table2": report_table2,
        "rd": report_rd,
        "levers": report_levers,
        "peers": report_peers,
        "throughput": report_throughput,
    }
    for part in PARTS:
        if part in data:
            L.append(writers[part](data[part]))
    path = out / "report.md"
    path.write_text("\n".join(L).rstrip() + "\n")
    return path


# ============================================================================ main

PLOTS = {"table2": plot_table2, "rd": plot_rd, "levers": plot_levers, "peers": plot_peers}


def _normalize(x):
    """JSON round trip, so the report is written from exactly what is stored."""
    import json

    from benchmarks.common import _jsonable

    return json.loads(json.dumps(_jsonable(x)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny configuration (smoke run)")
    ap.add_argument("--part", choices=PARTS + ["all"], default="all")
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="rewrite report.md and the plots from the JSON in --out without measuring",
    )
    ap.add_argument(
        "--out",
        default=None,
        help="output folder (default results/codec, or results/tmp/codec-quick with --quick)",
    )
    args = ap.parse_args(argv)
    out = results_dir(
        args.out or (ROOT / ("results/tmp/codec-quick" if args.quick else "results/codec"))
    )
    parts = PARTS if args.part == "all" else [args.part]
    json_path = out / JSON_NAME
    if args.report_only:
        data = read_json(json_path)
        for part, plot in PLOTS.items():
            if part in data:
                plot(data[part], out)
        print(f"[bench_codec] wrote {write_report(out, data)}")
        return 0
    data = read_json(json_path) if args.part != "all" else {}
    names = ["neghip"] if args.quick else VOLUMES
    vols = load_volumes(names, args.quick)
    given = list(sys.argv[1:] if argv is None else argv)
    data["meta"] = {
        "command": " ".join(["python -m benchmarks.bench_codec", *given]),
        "machine": machine_info(),
        "data_root": str(shared_data_root()),
        "volumes": list(vols),
        "source": git_state(),
    }
    for part in parts:
        t0 = time.perf_counter()
        print(f"[bench_codec] {part} ...", flush=True)
        if part == "table2":
            res = part_table2(vols, args.quick)
        elif part == "rd":
            res = part_rd(vols, args.quick)
        elif part == "levers":
            res = part_levers(vols, args.quick)
        elif part == "peers":
            res = part_peers(vols, args.quick)
        else:
            res = part_throughput(args.quick)
        res["_run"] = {
            "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "seconds": time.perf_counter() - t0,
            "quick": args.quick,
        }
        data[part] = _normalize(res)
        write_json(json_path, data)
        plot = PLOTS.get(part)
        if plot is not None:
            plot(data[part], out)
        print(f"[bench_codec] {part} done in {res['_run']['seconds']:.1f} s", flush=True)
    path = write_report(out, data)
    print(f"[bench_codec] wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
