"""Command line: ``python -m core encode|decode|info|render ...`` (also installed as ``cvr``).

Every CvrError (missing file, unknown format, bad flags, corrupt .cvr) prints one
line ``cvr: error: ...`` on stderr and exits with status 2; nothing prints a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .errors import CvrError, CvrSettingsError

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like CvrErrors
        self.exit(2, f"cvr: error: {message}\n")


def _triple(kind):
    def parse(text: str):
        parts = [p for p in text.replace("x", ",").split(",") if p.strip()]
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(
                f"expected three comma-separated numbers, got {text!r}"
            )
        try:
            return tuple(kind(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected three numbers, got {text!r}") from None

    return parse


def _pair(text: str):
    parts = text.replace("x", ",").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected W,H, got {text!r}")
    try:
        return tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two integers W,H, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cvr", description="Compressed-domain volume rendering (CVR).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    e = sub.add_parser("encode", help="compress a volume file into a .cvr")
    e.add_argument("input", help="volume file (.npy, .nrrd/.nhdr, .nii[.gz], .mrc, .tif, raw)")
    e.add_argument("-o", "--output", required=True, help="output .cvr path")
    e.add_argument("--block", type=int, default=None, help="subcube size n (2..64, default 8)")
    q = e.add_mutually_exclusive_group()
    q.add_argument("--bits", type=int, help="the paper's c: step = AC range / 2^c per subcube")
    q.add_argument("--psnr", type=float, help="target PSNR in dB (default 45; peak = value range)")
    e.add_argument("--pad", type=int, default=None, help="render zero padding Z (default n/2)")
    e.add_argument(
        "--overlap",
        type=int,
        choices=(0, 1),
        default=0,
        help="1 = the paper's (n+2)^3 overlapped subcubes (default 0)",
    )
    e.add_argument(
        "--freq-weight",
        type=float,
        default=0.0,
        help="frequency-dependent quantization table weight (0 = flat)",
    )
    e.add_argument("--deadzone", type=float, default=None, help="dead-zone width in [0, 0.5)")
    e.add_argument("--raw-shape", type=_triple(int), help="raw files: shape i0,i1,i2 (i2 fastest)")
    e.add_argument("--raw-dtype", help="raw files: dtype, e.g. uint8, int16, float32")
    e.add_argument("--raw-endian", choices=("little", "big"), default="little")
    e.add_argument("--raw-offset", type=int, default=0, help="raw files: header bytes to skip")
    e.add_argument(
        "--nan",
        choices=("raise", "zero"),
        default="raise",
        help="NaN/Inf voxels: refuse (default) or replace with 0",
    )

    d = sub.add_parser("decode", help="reconstruct a .cvr into a float32 .npy")
    d.add_argument("input")
    d.add_argument("-o", "--output", required=True)

    i = sub.add_parser("info", help="describe a .cvr file")
    i.add_argument("input")
    i.add_argument("--json", action="store_true", help="print the header and figures as JSON")

    r = sub.add_parser("render", help="render a .cvr to OpenEXR (and optionally PNG)")
    r.add_argument("input")
    r.add_argument("-o", "--output", required=True, help="output .exr")
    r.add_argument("--view-dir", type=_triple(float), default=(1.0, 0.0, 0.0))
    r.add_argument("--up", type=_triple(float), default=None)
    r.add_argument("--size", type=_pair, default=None, help="W,H in pixels")
    r.add_argument("--pixel-size", type=float, default=1.0, help="pixel size in voxels")
    r.add_argument(
        "--tf", choices=("xray", "exponential", "linear", "table"), default="exponential"
    )
    r.add_argument("--k", type=float, default=1.0)
    r.add_argument("--table", help="transfer-function table file (CSV/JSON: D,R,G,B,A)")
    r.add_argument("--method", choices=("fourier", "raycast"), default="fourier")
    r.add_argument("--quality", choices=("paper", "fast", "balanced", "high"), default="balanced")
    r.add_argument(
        "--supersample",
        type=int,
        default=1,
        help="with --method raycast: K x K rays per pixel, averaged (antialiased ground truth)",
    )
    r.add_argument("--half", action="store_true", help="write half-float channels")
    r.add_argument("--preview", help="also write an 8-bit PNG preview here")
    return p


def _encode(a) -> int:
    from . import codec, cvrfile, io_formats

    vol = io_formats.read(
        a.input,
        raw_shape=a.raw_shape,
        raw_dtype=a.raw_dtype,
        raw_endian=a.raw_endian,
        raw_offset=a.raw_offset,
        nan_policy=a.nan,
    )
    s = codec.EncodeSettings(
        block=a.block or codec.DEFAULT_BLOCK,
        overlap=a.overlap,
        pad=a.pad,
        bits=a.bits,
        psnr=a.psnr,
        freq_weight=a.freq_weight,
        deadzone=a.deadzone,
    )
    cv = codec.encode(vol, s)
    nbytes = cvrfile.write(a.output, cv)
    ps = cv.stats.get("psnr_db")
    print(
        f"{a.output}: {vol.shape[0]}x{vol.shape[1]}x{vol.shape[2]} {vol.source_dtype}, "
        f"{cv.stats['raw_bytes']} -> {nbytes} bytes ({cv.stats['raw_bytes'] / nbytes:.1f}:1), "
        f"PSNR {'inf' if ps is None else f'{ps:.2f}'} dB, "
        f"{cv.stats['n_empty']}/{cv.stats['n_subcubes']} subcubes empty"
    )
    return 0


def _decode(a) -> int:
    from . import codec, cvrfile
    from .atomic import atomic_write

    cv = cvrfile.read(a.input)
    vol = codec.decode(cv)
    out = Path(a.output)
    if out.suffix.lower() != ".npy":
        raise CvrSettingsError(f"decode writes .npy files; got output {out.name!r}")
    atomic_write(out, lambda f: np.save(f, vol))
    print(f"{out}: float32 {vol.shape}")
    return 0


def _info(a) -> int:
    from . import cvrfile

    h = cvrfile.read_header(a.input)
    st = h.get("stats") or {}
    raw = st.get("raw_bytes") or 0
    size = h["file_bytes"]
    n_sub = int(np.prod(h["grid"]))
    info = {
        "file": a.input,
        "shape": h["shape"],
        "source_dtype": h["source_dtype"],
        "spacing": h["spacing"],
        "origin": h["origin"],
        "value_range": [h["value_min"], h["value_max"]],
        "settings": h["settings"],
        "transform": h["transform"],
        "file_bytes": size,
        "raw_bytes": raw,
        "ratio": raw / size if size else None,
        "bits_per_voxel": 8.0 * size / max(1, int(np.prod(h["shape"]))),
        "subcubes": n_sub,
        "empty_subcubes": n_sub - int(h["n_stored"]),
        "psnr_db": st.get("psnr_db"),
        "max_abs_error": st.get("max_abs_error"),
        "tool": h.get("tool"),
    }
    if a.json:
        print(json.dumps(info, indent=2))
        return 0
    s = h["settings"]
    mode = f"c = {s['bits']}" if s.get("bits") is not None else f"target {s['psnr']} dB"
    print(f"{a.input}")
    print(
        f"  shape     {' x '.join(map(str, h['shape']))} {h['source_dtype']}, spacing "
        f"{', '.join(f'{v:g}' for v in h['spacing'])}"
    )
    print(f"  values    {h['value_min']:g} .. {h['value_max']:g}")
    print(
        f"  codec     {h['transform'].upper()}, n = {s['block']}, overlap {s['overlap']}, "
        f"Z = {s['pad']}, {mode}, dead zone {s['deadzone']}, table weight {s['freq_weight']}"
    )
    print(
        f"  size      {size} bytes (raw {raw}), ratio {info['ratio']:.2f}:1, "
        f"{info['bits_per_voxel']:.3f} bits/voxel"
    )
    ps = info["psnr_db"]
    print(
        f"  quality   PSNR {'inf' if ps is None else f'{ps:.2f}'} dB, max error "
        f"{info['max_abs_error']:g}"
    )
    print(f"  subcubes  {n_sub} ({info['empty_subcubes']} empty)")
    return 0


def _render(a) -> int:
    from .render_cli import render_command

    return render_command(a)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit status."""
    args = build_parser().parse_args(argv)
    try:
        return {"encode": _encode, "decode": _decode, "info": _info, "render": _render}[
            args.command
        ](args)
    except CvrError as e:
        print(f"cvr: error: {e}", file=sys.stderr)
        return 2
    except MemoryError:
        print("cvr: error: out of memory (try a smaller volume or image)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cvr: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
