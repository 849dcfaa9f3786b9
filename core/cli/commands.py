"""Command line: ``python -m core encode|decode|info|render ...`` (also installed as ``cvr``).

Every CvrError (missing file, unknown format, bad flags, corrupt .cvr) prints one
line ``cvr: error: ...`` on stderr and exits with status 2; nothing prints a traceback.
A write that fails (no space left, file size limit, read-only folder) is such an error
too, and leaves the file it would have replaced untouched.

Outputs (``-o``, ``--preview``) can write anywhere the user running the command may
write.  They are written atomically and only ever replace a regular file: a folder,
device, FIFO or socket is refused, and so is an output that names one of the command's
inputs or another of its outputs, all checked before any work starts.  A symbolic link
is followed deliberately: the file it points to is replaced and the link stays.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

import numpy as np

from ..errors import CvrError, CvrSettingsError
from ..files.guards import shown

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like CvrErrors
        self.exit(2, f"cvr: error: {shown(message)}\n")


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


def _threads(text: str) -> int:
    from ..workers import check_threads

    try:
        return check_threads(text, "the value")
    except CvrSettingsError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _pair(text: str):
    parts = text.replace("x", ",").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected W,H, got {text!r}")
    try:
        return tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two integers W,H, got {text!r}") from None


_OUTPUTS_HELP = (
    "Outputs are written atomically wherever the user may write; only a regular file is "
    "replaced (never a folder, device or FIFO, an input or another output), and a "
    "symbolic link is followed: the file it points to is replaced, the link stays."
)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="cvr",
        description="Compressed-domain volume rendering (CVR).",
        epilog=_OUTPUTS_HELP,
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    e = sub.add_parser("encode", help="compress a volume file into a .cvr")
    e.add_argument(
        "input",
        help="volume file (.npy, .nrrd/.nhdr, .nii[.gz], .mrc, .tif, .vtk, .vti, "
        ".h5[:/dataset], a .zarr folder, raw)",
    )
    e.add_argument(
        "-o", "--output", required=True, help="output .cvr path (a regular file, not the input)"
    )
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
    e.add_argument(
        "--transform",
        choices=("dct", "dht"),
        default=None,
        help="subcube transform: dct (default; format 2) or the paper's dht (format 1; "
        "the default with --bits or --overlap 1)",
    )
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
    e.add_argument("--dask", metavar="ADDRESS", type=_dask_address, default=None, help=_DASK_HELP)

    d = sub.add_parser("decode", help="reconstruct a .cvr into a float32 .npy")
    d.add_argument("input")
    d.add_argument(
        "-o", "--output", required=True, help="output .npy path (a regular file, not the input)"
    )

    i = sub.add_parser("info", help="describe a .cvr file")
    i.add_argument("input")
    i.add_argument("--json", action="store_true", help="print the header and figures as JSON")

    _add_render_parser(sub)
    return p


def _add_render_parser(sub) -> None:
    """The ``render`` subcommand's options."""
    r = sub.add_parser("render", help="render a .cvr to OpenEXR (and optionally PNG)")
    r.add_argument("input")
    r.add_argument("-o", "--output", required=True, help="output .exr (a regular file)")
    r.add_argument("--view-dir", type=_triple(float), default=(1.0, 0.0, 0.0))
    r.add_argument("--up", type=_triple(float), default=None)
    r.add_argument("--size", type=_pair, default=None, help="W,H in pixels")
    r.add_argument(
        "--pixel-size",
        type=float,
        default=None,
        help="pixel size in voxels (default 1; with --size alone the volume is fitted to it)",
    )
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
    r.add_argument(
        "--threads",
        type=_threads,
        default=None,
        help="worker threads of a fourier render (default: $CVR_THREADS, else every core); "
        "the image does not depend on it",
    )
    r.add_argument("--dask", metavar="ADDRESS", type=_dask_address, default=None, help=_DASK_HELP)
    r.add_argument("--half", action="store_true", help="write half-float channels")
    r.add_argument(
        "--preview",
        help="also write an 8-bit PNG preview here (an old preview is removed before the "
        "new EXR takes its name, so a kill never leaves a new EXR beside an old PNG)",
    )


_DASK_HELP = (
    "run on a Dask cluster: tcp://HOST:PORT (a running scheduler) or local:N (N local "
    "single-threaded worker processes); needs pip install dask[distributed]"
)


def _dask_address(text: str) -> str:
    from ..distributed.cluster import parse_address

    try:
        parse_address(text)
    except CvrSettingsError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _encode_settings(a):
    from .. import codec

    return codec.EncodeSettings(
        block=a.block or codec.DEFAULT_BLOCK,
        overlap=a.overlap,
        pad=a.pad,
        bits=a.bits,
        psnr=a.psnr,
        freq_weight=a.freq_weight,
        deadzone=a.deadzone,
        transform=a.transform,
    )


def _encode_on_cluster(a) -> int:
    """``encode --dask``: the slab tasks on the cluster, the .cvr written atomically."""
    from ..distributed import encode_file

    if a.raw_shape or a.raw_dtype or a.nan != "raise":
        raise CvrSettingsError(
            "--dask reads .npy, Zarr and HDF5 inputs as they are (no --raw-* or --nan)"
        )
    s = _encode_settings(a)  # settings checked before the cluster starts
    s.resolved()
    h = encode_file(a.input, a.output, s, client=a.dask)
    _report_encode(a.output, h["shape"], h["source_dtype"], h["stats"], h["file_bytes"])
    return 0


def _report_encode(output: str, shape, dtype: str, stats: dict, nbytes: int) -> None:
    ps = stats.get("psnr_db")
    print(
        f"{shown(output)}: {shape[0]}x{shape[1]}x{shape[2]} {dtype}, "
        f"{stats['raw_bytes']} -> {nbytes} bytes ({stats['raw_bytes'] / nbytes:.1f}:1), "
        f"PSNR {'inf' if ps is None else f'{ps:.2f}'} dB, "
        f"{stats['n_empty']}/{stats['n_subcubes']} subcubes empty"
    )


def _encode(a) -> int:
    from .. import codec
    from ..files.guards import output_targets
    from ..format import cvrfile
    from ..io import formats as io_formats

    output_targets([a.output], [a.input])  # before the read: a bad output costs nothing
    if a.dask is not None:
        return _encode_on_cluster(a)
    vol = io_formats.read(
        a.input,
        raw_shape=a.raw_shape,
        raw_dtype=a.raw_dtype,
        raw_endian=a.raw_endian,
        raw_offset=a.raw_offset,
        nan_policy=a.nan,
    )
    cv = codec.encode(vol, _encode_settings(a))
    nbytes = cvrfile.write(a.output, cv)
    _report_encode(a.output, cv.shape, cv.source_dtype, cv.stats, nbytes)
    return 0


def _decode(a) -> int:
    from .. import codec
    from ..files.atomic import atomic_write
    from ..files.guards import output_targets
    from ..format import cvrfile

    out = Path(a.output)
    if out.suffix.lower() != ".npy":
        raise CvrSettingsError(f"decode writes .npy files; got output {out.name!r}")
    output_targets([out], [a.input])  # before the decode: a bad output costs nothing
    cv = cvrfile.read(a.input)
    vol = codec.decode(cv)
    atomic_write(out, lambda f: np.save(f, vol), inputs=[a.input])
    print(f"{shown(out)}: float32 {vol.shape}")
    return 0


def _info(a) -> int:
    from ..format import cvrfile

    checked = cvrfile.verify(a.input)  # every CRC, streamed: damage fails before any output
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
        "coder": h.get("coder", "run-length + Huffman, one stream per subcube"),
        "file_bytes": size,
        "raw_bytes": raw,
        "ratio": raw / size if size else None,
        "bits_per_voxel": 8.0 * size / max(1, int(np.prod(h["shape"]))),
        "subcubes": n_sub,
        "empty_subcubes": st.get("n_empty", n_sub - int(h["n_stored"])),
        "psnr_db": st.get("psnr_db"),
        "max_abs_error": st.get("max_abs_error"),
        "tool": h.get("tool"),
        "checks": {"checksums_verified": len(checked), "sections": list(checked)},
    }
    if a.json:
        print(json.dumps(info, indent=2))
        return 0
    s = h["settings"]
    mode = f"c = {s['bits']}" if s.get("bits") is not None else f"target {s['psnr']} dB"
    ps, err = info["psnr_db"], info["max_abs_error"]
    print(shown(a.input))
    print(
        f"  shape     {' x '.join(map(str, h['shape']))} {h['source_dtype']}, spacing "
        f"{', '.join(f'{v:g}' for v in h['spacing'])}"
    )
    print(f"  values    {h['value_min']:g} .. {h['value_max']:g}")
    print(f"  coder     {info['coder']}")
    print(
        f"  codec     {h['transform'].upper()}, n = {s['block']}, overlap {s['overlap']}, "
        f"Z = {s['pad']}, {mode}, dead zone {s['deadzone']}, table weight {s['freq_weight']}"
    )
    print(
        f"  size      {size} bytes (raw {raw}), ratio {info['ratio']:.2f}:1, "
        f"{info['bits_per_voxel']:.3f} bits/voxel"
    )
    print(
        f"  quality   PSNR {'inf' if ps is None else f'{ps:.2f}'} dB, max error "
        f"{'unknown' if err is None else f'{err:g}'}"
    )
    print(f"  subcubes  {n_sub} ({info['empty_subcubes']} empty)")
    print(f"  checksums: all {len(checked)} verified ({', '.join(checked)})")
    return 0


def _render(a) -> int:
    from .render_command import render_command

    return render_command(a)


def _ignore_sigxfsz() -> tuple | None:
    """Ignore SIGXFSZ so a write past the file size limit fails with EFBIG, not a kill."""
    sig = getattr(signal, "SIGXFSZ", None)
    if sig is None:
        return None
    try:
        return sig, signal.signal(sig, signal.SIG_IGN)
    except ValueError:  # signals can be set from the main thread only
        return None


def _drop_unwritable_stdout() -> None:
    """Point stdout at the null device if it cannot take its pending output, so that the
    interpreter's own flush at exit does not print a second, multi-line error."""
    try:
        sys.stdout.flush()
    except OSError:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, sys.stdout.fileno())
            os.close(null)
        except (OSError, ValueError):
            pass


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit status."""

    args = build_parser().parse_args(argv)
    saved = _ignore_sigxfsz()
    try:
        status = {"encode": _encode, "decode": _decode, "info": _info, "render": _render}[
            args.command
        ](args)
        sys.stdout.flush()  # a full disk or a closed pipe on stdout is reported here, in one line
        return status
    except CvrError as e:
        print(f"cvr: error: {shown(str(e))}", file=sys.stderr)  # a name's newline stays escaped
        return 2
    except OSError as e:  # a system error no check turned into a CvrError: still one line
        _drop_unwritable_stdout()
        name = e.filename if isinstance(e.filename, str | bytes) else str(e.filename)
        where = f"{shown(name)}: " if e.filename is not None else ""
        print(f"cvr: error: {where}{shown(e.strerror or str(e))}", file=sys.stderr)
        return 2
    except MemoryError:
        print("cvr: error: out of memory (try a smaller volume or image)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cvr: interrupted", file=sys.stderr)
        return 130
    finally:
        if saved is not None and saved[1] is not None:  # an in-process caller keeps its own
            signal.signal(*saved)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
