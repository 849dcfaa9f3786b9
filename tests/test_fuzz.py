"""Hostile inputs: mutated .cvr files, damaged volume files and corrupt entropy streams.

Every reader either succeeds or raises a :class:`~core.errors.CvrError` subclass with a
message (for ``core.format.cvrfile.from_bytes``: :class:`~core.errors.CvrFormatError`), and
nothing else:

* never another exception type (a ``TypeError`` escaping from a parser is a bug);
* never a hang: every call runs under a per-example time bound (``SIGALRM``,
  :data:`TIME_BOUND_S`);
* never a huge allocation: the tracemalloc peak of the call must stay below
  :func:`alloc_bound` (``64 * len(input) + 64 MiB``, more for deflate-compressed
  inputs, which may legitimately expand up to 1032 times), and on Linux the address
  space is capped for the duration of the call so that a hostile header asking for
  gigabytes gets a quick ``MemoryError`` (reported as a failure) instead of exhausting
  the machine.

The mutation engine (:func:`mutate_bytes`, :func:`mutate_cvr`, :func:`mutate_nrrd_text`)
draws from a :class:`Source`: Hypothesis' ``st.data()`` in these tests, a seeded
``random.Random`` in ``tools/fuzz.py`` (long campaigns with a summary table), so both
explore the same input space.

Failures found by this fuzzing are listed in :data:`KNOWN`, each with the named
regression test at the bottom of this file (``xfail(strict=True)`` until the fix lands
in ``core/``: then the regression test passes, strict xfail reports it, and its
``KNOWN`` entry and xfail mark are to be removed) and the fix needed.  The property
tests recognise a known failure and do not fail on it again, so the suite stays green
while every *new* failure mode still fails it.
"""

from __future__ import annotations

import binascii
import gzip
import json
import logging
import math
import signal
import struct
import sys
import threading
import time
import traceback
import tracemalloc
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis_profiles import examples

from core import codec
from core.codec import entropy
from core.codec.huffman import HuffmanTable
from core.errors import CvrError, CvrFormatError, CvrInputError
from core.format import cvrfile
from core.io import formats as io_formats
from core.volume import as_volume

try:  # POSIX only: the address-space cap
    import resource
except ImportError:  # pragma: no cover - Windows
    resource = None

# Hostile values make libraries warn (overflow, "file larger than expected"): expected here.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

TIME_BOUND_S = 30.0
"""Longest one parse may take (seconds) before it counts as a hang (2-core shared machines)."""

MIB = 1 << 20
DEFLATE_MAX_RATIO = 1032  # the most deflate (zlib/gzip) can expand its input


def alloc_bound(n_bytes: int, compressed: bool = False) -> int:
    """Largest acceptable allocation peak (bytes) while parsing an input of ``n_bytes``."""
    expand = DEFLATE_MAX_RATIO if compressed else 1
    return 64 * n_bytes * expand + 64 * MIB


# ----------------------------------------------------------------------------- guard


class Hang(BaseException):
    """Raised by the alarm inside a call that exceeds the time bound (not an Exception,
    so library code catching ``Exception`` cannot swallow it)."""


@dataclass
class Outcome:
    """What one guarded call did."""

    value: object
    exc: BaseException | None
    peak: int  # bytes allocated at the peak, above what was allocated before the call
    seconds: float
    hung: bool = False


def _vm_size() -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return None


class _AddressSpaceCap:
    """Cap the address space at its current size + ``extra`` bytes (Linux), then restore."""

    def __init__(self, extra: int):
        self.extra = extra
        self.saved = None

    def __enter__(self):
        vm = _vm_size() if resource is not None and sys.platform.startswith("linux") else None
        if vm is None:
            return self
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        new = vm + self.extra
        if hard != resource.RLIM_INFINITY:
            new = min(new, hard)
        if soft == resource.RLIM_INFINITY or new < soft:
            try:
                resource.setrlimit(resource.RLIMIT_AS, (new, hard))
                self.saved = (soft, hard)
            except (ValueError, OSError):
                self.saved = None
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            resource.setrlimit(resource.RLIMIT_AS, self.saved)
        return False


def guarded(fn: Callable, *args, time_bound: float = TIME_BOUND_S, cap: int = 0, **kwargs):
    """Run ``fn(*args, **kwargs)`` under a time bound, tracemalloc and an address-space cap.

    Never raises (except KeyboardInterrupt); returns an :class:`Outcome`.  ``cap`` is the
    address space the call may add before allocations fail (default 512 MiB, Linux).
    """
    cap = cap or 512 * MIB
    was_tracing = tracemalloc.is_tracing()
    if not was_tracing:
        tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    use_alarm = (
        hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    )
    old_handler = None
    fired = []

    def _alarm(signum, frame):
        fired.append(True)
        raise Hang(f"no answer within {time_bound:g} s")

    if use_alarm:
        old_handler = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, time_bound)
    t0 = time.perf_counter()
    value, exc = None, None
    try:
        with _AddressSpaceCap(cap):
            value = fn(*args, **kwargs)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 - classify everything
        exc = e
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old_handler)
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] - base
        if not was_tracing:
            tracemalloc.stop()
    return Outcome(value, exc, max(0, peak), seconds, hung=bool(fired) or isinstance(exc, Hang))


def _where(exc: BaseException) -> str:
    """``file:function`` of the innermost frame inside ``core`` (else the innermost frame)."""
    frames = traceback.extract_tb(exc.__traceback__)
    inside = [f for f in frames if "/core/" in f.filename.replace("\\", "/")]
    f = (inside or frames or [None])[-1]
    if f is None:
        return "?"
    return f"{Path(f.filename).name}:{f.name}"


def problem(
    out: Outcome,
    bound: int,
    allowed: type[BaseException] | tuple[type[BaseException], ...] = CvrError,
) -> str | None:
    """Why an outcome breaks the contract, or None.  The first word is the failure kind."""
    if out.hung:
        return f"hang: no answer within {out.seconds:.3g} s"
    if isinstance(out.exc, MemoryError):
        return f"alloc: MemoryError at {_where(out.exc)} (the call asked for far more memory)"
    if out.peak > bound:
        return f"alloc: peak {out.peak / MIB:.1f} MiB > bound {bound / MIB:.1f} MiB"
    if out.exc is None:
        return None
    if not isinstance(out.exc, allowed):
        names = (
            "/".join(a.__name__ for a in allowed)
            if isinstance(allowed, tuple)
            else allowed.__name__
        )
        return (
            f"exception: {type(out.exc).__name__} (not {names}) at {_where(out.exc)}: "
            f"{str(out.exc)[:200]}"
        )
    if not str(out.exc).strip():
        return f"message: {type(out.exc).__name__} without a message at {_where(out.exc)}"
    return None


def signature(target: str, why: str, out: Outcome | None) -> str:
    """A short key that tells distinct failures apart (kind, exception type, place)."""
    kind = why.split(":", 1)[0]
    if out is not None and out.exc is not None and not out.hung:
        return f"{target}|{kind}|{type(out.exc).__name__}@{_where(out.exc)}"
    return f"{target}|{kind}"


# ----------------------------------------------------------------------------- sources


class Source:
    """Random choices for the mutators: ``int(lo, hi)`` inclusive, ``pick``, ``blob``."""

    def int(self, lo: int, hi: int) -> int:
        raise NotImplementedError

    def blob(self, lo: int, hi: int) -> bytes:
        raise NotImplementedError

    def pick(self, seq: Sequence):
        return seq[self.int(0, len(seq) - 1)]

    def chance(self, num: int, den: int) -> bool:
        return self.int(1, den) <= num


class HypothesisSource(Source):
    """Draws through Hypothesis (``st.data()``), so failures shrink."""

    def __init__(self, data):
        self.data = data

    def int(self, lo, hi):
        return self.data.draw(st.integers(lo, hi))

    def blob(self, lo, hi):
        return self.data.draw(st.binary(min_size=lo, max_size=hi))

    def pick(self, seq):
        return self.data.draw(st.sampled_from(list(seq)))


class RandomSource(Source):
    """Draws from a ``random.Random`` (fast; for ``tools/fuzz.py``)."""

    def __init__(self, rng):
        self.rng = rng

    def int(self, lo, hi):
        return self.rng.randint(lo, hi)

    def blob(self, lo, hi):
        return self.rng.randbytes(self.rng.randint(lo, hi))


# ----------------------------------------------------------------------------- mutators

INTERESTING_INTS = (
    0,
    1,
    2,
    3,
    7,
    8,
    64,
    255,
    0x7F,
    0x80,
    0xFFFF,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFF,
    2**63 - 1,
    2**64 - 1,
)
INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFF, ord("9"), ord("-"), ord(" "), ord("\n"))


def mutate_bytes(
    src: Source, buf: bytes, others: Sequence[bytes] = (), max_ops: int = 4, focus: int = 0
) -> bytes:
    """Apply 1..max_ops random edits: bit flips, byte sets, truncation, deletion,
    insertion, duplication, little/big-endian integers, splices from ``others``.

    ``focus`` > 0 makes positions fall within the first ``focus`` bytes (headers).
    """
    b = bytearray(buf)
    for _ in range(src.int(1, max_ops)):
        op = src.int(0, 8)
        span = min(len(b), focus) if focus else len(b)
        pos = src.int(0, max(0, span - 1))
        if op == 0 and b:
            b[pos] ^= 1 << src.int(0, 7)
        elif op == 1 and b:
            b[pos] = src.pick(INTERESTING_BYTES) if src.chance(1, 2) else src.int(0, 255)
        elif op == 2:
            del b[src.int(0, len(b)) :]
        elif op == 3 and b:
            del b[pos : pos + src.int(1, 64)]
        elif op == 4:
            b[pos:pos] = src.blob(1, 32)
        elif op == 5 and b:
            n = src.int(1, 64)
            b[pos:pos] = b[pos : pos + n]
        elif op == 6:
            width = src.pick((2, 4, 8))
            if pos + width <= len(b):
                v = src.pick(INTERESTING_INTS) & ((1 << (8 * width)) - 1)
                b[pos : pos + width] = v.to_bytes(width, src.pick(("little", "big")))
        elif op == 7 and others:
            o = src.pick(others)
            b[pos:] = o[src.int(0, len(o)) :]
        elif op == 8:
            b[pos : pos + src.int(0, 16)] = src.blob(0, 16)
    return bytes(b)


# .cvr layout helpers -------------------------------------------------------------------


def cvr_split(blob: bytes) -> tuple[tuple[int, int], list[bytes]]:
    """Version and the four sections (header, table, index, payload) of a valid .cvr."""
    _, major, minor, H, T, I, P = cvrfile._PRE.unpack(blob[: cvrfile._PRE.size])
    pos, secs = cvrfile.PREAMBLE, []
    for n in (H, T, I, P):
        secs.append(blob[pos : pos + n])
        pos += n + 4
    return (major, minor), secs


def _crc(b: bytes) -> bytes:
    return struct.pack("<I", binascii.crc32(b) & 0xFFFFFFFF)


def cvr_join(secs: Sequence[bytes], version=(1, 0), lengths: Sequence[int] | None = None) -> bytes:
    """A .cvr from sections, with correct CRCs (and the true lengths unless given)."""
    lens = list(lengths) if lengths is not None else [len(s) for s in secs]
    pre = cvrfile._PRE.pack(cvrfile.MAGIC, version[0], version[1], *lens)
    out = [pre, _crc(pre)]
    for s in secs:
        out += [s, _crc(s)]
    return b"".join(out)


def cvr_resign(buf: bytes) -> bytes:
    """Recompute every CRC where the declared layout fits, so deeper checks are reached."""
    b = bytearray(buf)
    n = cvrfile._PRE.size
    if len(b) < n + 4:
        return bytes(b)
    b[n : n + 4] = _crc(bytes(b[:n]))
    _, _, _, H, T, I, P = cvrfile._PRE.unpack(bytes(b[:n]))
    pos = cvrfile.PREAMBLE
    for length in (H, T, I, P):
        if pos + length + 4 > len(b):
            break
        b[pos + length : pos + length + 4] = _crc(bytes(b[pos : pos + length]))
        pos += length + 4
    return bytes(b)


def hostile_value(src: Source, depth: int = 0):
    """A JSON value chosen to break a parser: extreme numbers, wrong types, nesting."""
    kind = src.int(0, 9 if depth < 2 else 6)
    if kind == 0:
        return src.pick((0, -1, 1, 2, 3, 64, 65, 2**31, 2**63, -(2**63), 2**64, 10**30, 10**400))
    if kind == 1:
        return src.pick(
            (0.0, -0.0, 0.5, -1.5, 1e-308, 5e-324, 1e38, 3.5e38, 1e308, -1e308)
            + (math.nan, math.inf, -math.inf)
        )
    if kind == 2:
        return src.pick(("", "x", "float32", "uint8", "O", "V8", "<U5", "M8", "dht", "paper"))
    if kind == 3:
        return None
    if kind == 4:
        return bool(src.int(0, 1))
    if kind == 5:
        return src.int(-(2**40), 2**40)
    if kind == 6:
        return src.blob(0, 12).decode("latin-1")
    if kind == 7:
        return [hostile_value(src, depth + 1) for _ in range(src.int(0, 4))]
    if kind == 8:
        return {f"k{i}": hostile_value(src, depth + 1) for i in range(src.int(0, 3))}
    return [src.int(-2, 70) for _ in range(src.pick((0, 1, 2, 3, 3, 3, 4)))]


def mutate_header(src: Source, header: dict) -> dict:
    """Replace, drop or add 1..3 fields (also inside ``settings`` and list fields)."""
    h = json.loads(json.dumps(header))
    for _ in range(src.int(1, 3)):
        op = src.int(0, 4)
        keys = sorted(h)
        if op == 0 and keys:
            h.pop(src.pick(keys))
        elif op == 1 and isinstance(h.get("settings"), dict) and h["settings"]:
            h["settings"][src.pick(sorted(h["settings"]))] = hostile_value(src)
        elif op == 2 and isinstance(h.get("settings"), dict):
            h["settings"][src.pick(("color", "block", "bits", "psnr"))] = hostile_value(src)
        elif op == 3 and keys:
            k = src.pick(keys)
            if isinstance(h[k], list) and h[k]:
                h[k][src.int(0, len(h[k]) - 1)] = hostile_value(src)
            else:
                h[k] = hostile_value(src)
        elif keys:
            h[src.pick(keys)] = hostile_value(src)
    return h


def _json(h) -> bytes:
    return json.dumps(h, allow_nan=True).encode("utf-8")


CVR_MODES = (
    "raw",  # bytes edited, CRCs left as they are
    "raw+crc",  # bytes edited, CRCs recomputed
    "section",  # one section edited, lengths and CRCs consistent
    "header",  # header fields replaced with hostile values
    "random-header",  # an arbitrary JSON value or non-JSON bytes as header
    "lengths",  # hostile section lengths, preamble CRC correct
    "version",  # other version numbers
)


def mutate_cvr(src: Source, blob: bytes, others: Sequence[bytes] = ()) -> bytes:
    """A damaged or hostile variant of the valid .cvr ``blob`` (see :data:`CVR_MODES`)."""
    mode = src.pick(CVR_MODES)
    version, secs = cvr_split(blob)
    if mode == "raw":
        return mutate_bytes(src, blob, others)
    if mode == "raw+crc":
        return cvr_resign(mutate_bytes(src, blob, others))
    if mode == "section":
        k = src.int(0, 3)
        secs[k] = mutate_bytes(src, secs[k], [cvr_split(o)[1][k] for o in others])
        return cvr_join(secs, version)
    if mode == "header":
        secs[0] = _json(mutate_header(src, json.loads(secs[0])))
        if src.chance(1, 4):  # and damage a second section
            k = src.int(1, 3)
            secs[k] = mutate_bytes(src, secs[k], max_ops=2)
        return cvr_join(secs, version)
    if mode == "random-header":
        secs[0] = _json(hostile_value(src)) if src.chance(2, 3) else src.blob(0, 64)
        return cvr_join(secs, version)
    if mode == "lengths":
        lens = [len(s) for s in secs]
        k = src.int(0, 3)
        lens[k] = src.pick(INTERESTING_INTS + (lens[k] - 1, lens[k] + 1, 0)) & (
            (1 << (32 if k < 2 else 64)) - 1
        )
        return cvr_join(secs, version, lens)
    major = src.pick((0, 1, 2, 255, 0xFFFF))
    minor = src.pick((0, 1, 99, 0xFFFF))
    return cvr_join(secs, (major, minor))


# NRRD text -------------------------------------------------------------------------------

NRRD_FIELDS = (
    "type",
    "dimension",
    "sizes",
    "encoding",
    "endian",
    "spacings",
    "space",
    "space dimension",
    "space directions",
    "space origin",
    "byte skip",
    "line skip",
    "data file",
    "kinds",
    "axis mins",
    "thicknesses",
    "centers",
)
NRRD_TOKENS = (
    "",
    "0",
    "-1",
    "1",
    "2",
    "3",
    "4",
    "99999999999",
    "1e308",
    "nan",
    "inf",
    "none",
    "(1,0,0)",
    "(nan,0,0)",
    "(1,0)",
    "(0,0,0)",
    "LIST",
    "raw",
    "gzip",
    "bzip2",
    "hex",
    "ascii",
    "float",
    "double",
    "block",
    "int64",
    "big",
    "little",
    "x%d.raw 1 3 1",
    "x%03d.raw 1 5 1 2",
    "x%d.raw 5 1 -1",
    "x%d.raw 1 5 0",
    "x%d.raw 1 999999999 1",
    "x%s.raw 1 3 1",
    "left-posterior-superior",
    "\x00",
    "\u00e9",
)


def mutate_nrrd_text(src: Source, blob: bytes) -> bytes:
    """Line-level edits of a NRRD header: hostile field values, dropped/duplicated lines."""
    head, sep, data = blob.partition(b"\n\n")
    lines = head.split(b"\n")
    for _ in range(src.int(1, 3)):
        op = src.int(0, 4)
        i = src.int(0, len(lines) - 1) if lines else 0
        value = " ".join(src.pick(NRRD_TOKENS) for _ in range(src.int(1, 4))).encode("utf-8")
        if op == 0 and lines and b":" in lines[i]:
            lines[i] = lines[i].split(b":", 1)[0] + b": " + value
        elif op == 1 and len(lines) > 1 and i > 0:
            del lines[i]
        elif op == 2 and lines:
            lines.insert(i, lines[i])
        elif op == 3:
            lines.insert(max(1, i), src.pick(NRRD_FIELDS).encode() + b": " + value)
        elif lines:
            lines[0] = b"NRRD000" + str(src.int(0, 9)).encode()
    if src.chance(1, 4):
        data = mutate_bytes(src, data, max_ops=2)
    return b"\n".join(lines) + (sep or b"\n\n") + data


# ----------------------------------------------------------------------------- seeds


def sample_volume(shape=(6, 7, 9), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = np.indices(shape).astype(np.float32)
    return (np.sin(g[0] / 2) * np.cos(g[1] / 3) * 40 + g[2] + rng.normal(size=shape)).astype(
        np.float32
    )


def cvr_seeds() -> list[bytes]:
    """Valid .cvr files: PSNR mode; bits mode with overlap and empty subcubes; all empty."""
    a = sample_volume()
    sparse = np.zeros((9, 8, 10), np.float32)
    sparse[1:4, 2:5, 6:9] = sample_volume((3, 3, 3), 1)
    cvs = [
        codec.encode(as_volume(a, spacing=(1, 2, 3)), codec.EncodeSettings(block=4, psnr=40)),
        codec.encode(as_volume(sparse), codec.EncodeSettings(block=3, bits=6, overlap=1)),
        codec.encode(as_volume(np.zeros((4, 5, 6), np.float32)), codec.EncodeSettings(block=2)),
    ]
    return [cvrfile.to_bytes(cv) for cv in cvs]


@dataclass(frozen=True)
class ReaderSeed:
    """A valid input file for one reader target."""

    target: str
    name: str  # file name the data are written under (its extension picks the reader)
    data: bytes
    kwargs: dict
    compressed: bool = False
    text: bool = False  # NRRD header: mutate line by line too
    extra: tuple[tuple[str, bytes], ...] = ()  # files the input refers to (detached data)


def reader_seeds(folder: Path) -> dict[str, ReaderSeed]:
    """Write one valid file per reader target into ``folder`` and return their bytes.

    Targets whose library is missing are left out.  The detached NRRD header's data file
    (``nhdr_data.raw``) stays in ``folder``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    a = (sample_volume((5, 6, 7)) * 50).astype(np.int16)
    out: dict[str, ReaderSeed] = {}

    def add(target, name, write, compressed=False, text=False, extra=(), **kwargs):
        p = folder / f"seed_{target}_{name}"
        try:
            write(p)
        except ImportError:
            return
        out[target] = ReaderSeed(target, name, p.read_bytes(), kwargs, compressed, text, extra)

    add("npy", "v.npy", lambda p: np.save(p, a))
    add("raw", "v.raw", lambda p: p.write_bytes(a.astype("<u2").tobytes()), raw_shape=a.shape,
        raw_dtype="uint16")  # fmt: skip

    def nrrd_write(p, **opts):
        import nrrd

        header = {
            "space": "left-posterior-superior",
            "space directions": np.diag([0.5, 1.0, 2.0]),
            "space origin": np.array([1.0, 2.0, 3.0]),
            **opts,
        }
        nrrd.write(str(p), a.T.copy(), header, index_order="F")

    add("nrrd", "v.nrrd", nrrd_write, text=True)
    add("nrrd-gz", "v.nrrd", lambda p: nrrd_write(p, encoding="gzip"), compressed=True, text=True)

    nhdr_data = ("nhdr_data.raw", a.astype("<i2").tobytes())

    def nhdr_write(p):
        (folder / nhdr_data[0]).write_bytes(nhdr_data[1])
        p.write_bytes(
            b"NRRD0004\ntype: short\ndimension: 3\nsizes: 7 6 5\nencoding: raw\n"
            b"endian: little\nspacings: 1 0.5 2\ndata file: nhdr_data.raw\n\n"
        )

    add("nhdr", "v.nhdr", nhdr_write, text=True, extra=(nhdr_data,))

    def nifti_write(p):
        import nibabel as nib

        aff = np.diag([0.5, 1.0, 2.0, 1.0])
        aff[:3, 3] = [1, 2, 3]
        nib.save(nib.Nifti1Image(a.T.copy(), aff), str(p))

    add("nii", "v.nii", nifti_write)
    add("nii.gz", "v.nii.gz", nifti_write, compressed=True)

    def mrc_write(p):
        import mrcfile

        with mrcfile.new(str(p), overwrite=True) as m:
            m.set_data(a)
            m.voxel_size = (0.5, 1.0, 2.0)

    add("mrc", "v.mrc", mrc_write)

    def tif_write(p, **opts):
        import tifffile

        tifffile.imwrite(str(p), a, **opts)

    add("tif", "v.tif", lambda p: tif_write(p, imagej=True, metadata={"spacing": 2.0}))
    add("tif-zlib", "v.tif", lambda p: tif_write(p, compression="zlib"), compressed=True)
    return out


# Targets of tools/fuzz.py --target (groups of the seeds above).
TARGET_GROUPS = {
    "cvr": ("cvr",),
    "npy": ("npy",),
    "nrrd": ("nrrd", "nrrd-gz", "nhdr"),
    "nifti": ("nii", "nii.gz"),
    "mrc": ("mrc",),
    "tiff": ("tif", "tif-zlib"),
    "raw": ("raw",),
}


# ----------------------------------------------------------------------------- known failures


@dataclass(frozen=True)
class Known:
    """A failure found by fuzzing, reported for a fix in ``core/``.

    ``before(target, data)`` recognises inputs whose call is known to be expensive (a
    hang or a huge allocation): they are not run at all.  ``after(target, data, out)``
    recognises a known bad outcome of a call that did run.
    """

    test: str
    fix: str
    before: Callable[[str, bytes], bool] | None = None
    after: Callable[[str, bytes, Outcome], bool] | None = None


def _exc_at(out: Outcome, types: tuple, functions: tuple[str, ...], text: str = "") -> bool:
    """``out`` raised one of ``types`` from a ``core`` function named in ``functions``."""
    e = out.exc
    if e is None or not isinstance(e, types) or text not in str(e):
        return False
    frames = traceback.extract_tb(e.__traceback__)
    core = [f.name for f in frames if "/core/" in f.filename.replace("\\", "/")]
    return bool(core) and core[-1] in functions


def _npy_header_len_beyond_file(target: str, data: bytes) -> bool:
    if target != "npy" or data[:6] != b"\x93NUMPY" or len(data) < 12 or data[6:8] == b"\1\0":
        return False
    return struct.unpack("<I", data[8:12])[0] > len(data)


def _decompress_prefix(data: bytes, limit: int) -> bytes:
    try:
        d = zlib.decompressobj(zlib.MAX_WBITS | 32)
        return d.decompress(data, limit)
    except zlib.error:
        return b""


def _nifti_data_beyond_file(target: str, data: bytes) -> bool:
    if target not in ("nii", "nii.gz"):
        return False
    raw = _decompress_prefix(data, 1 << 16) if target == "nii.gz" else data
    if len(raw) < 348:
        return False
    for end in "<>":
        if struct.unpack(end + "i", raw[:4])[0] == 348:
            break
    else:
        return False
    dim = struct.unpack(end + "8h", raw[40:56])
    bitpix = struct.unpack(end + "h", raw[72:74])[0]
    (offset,) = struct.unpack(end + "f", raw[108:112])
    if not 1 <= dim[0] <= 7 or not math.isfinite(offset):
        return False
    n = math.prod(max(1, d) for d in dim[1 : dim[0] + 1])
    if target == "nii.gz":  # the whole decompressed size, streamed (no big buffer)
        size, d = 0, zlib.decompressobj(zlib.MAX_WBITS | 32)
        try:
            for i in range(0, len(data), 1 << 16):
                size += len(d.decompress(data[i : i + (1 << 16)]))
        except zlib.error:
            pass
    else:
        size = len(data)
    return max(0.0, offset) + n * max(1, bitpix) / 8 > size


def _tiff_ifd_cycle(target: str, data: bytes) -> bool:
    """The chain of image file directories loops (classic TIFF or BigTIFF)."""
    if target not in ("tif", "tif-zlib") or len(data) < 16 or data[:2] not in (b"II", b"MM"):
        return False
    e = "<" if data[:2] == b"II" else ">"
    version = struct.unpack(e + "H", data[2:4])[0]
    if version == 42:
        first, count, entry, ptr = struct.unpack(e + "I", data[4:8])[0], "H", 12, "I"
    elif version == 43:
        first, count, entry, ptr = struct.unpack(e + "Q", data[8:16])[0], "Q", 20, "Q"
    else:
        return False
    cs, ps = struct.calcsize(count), struct.calcsize(ptr)
    seen, off = set(), first
    while 0 < off < len(data) and len(seen) < 100_000:
        if off in seen:
            return True
        seen.add(off)
        if off + cs > len(data):
            return False
        (n,) = struct.unpack(e + count, data[off : off + cs])
        at = off + cs + n * entry
        if at + ps > len(data):
            return False
        (off,) = struct.unpack(e + ptr, data[at : at + ps])
    return False


def _tiff_strips_beyond_file(target: str, data: bytes) -> bool:
    if target not in ("tif", "tif-zlib") or _tiff_ifd_cycle(target, data):
        return False
    import io
    import itertools

    import tifffile

    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tif:
            for page in itertools.islice(tif.pages, 1000):
                for off, cnt in zip(page.dataoffsets, page.databytecounts, strict=False):
                    if off + cnt > len(data):
                        return True
    except Exception:  # noqa: BLE001 - an unparsable file is not this issue
        return False
    return False


def _mrc_ext_header_beyond_file(target: str, data: bytes) -> bool:
    """The MRC extended-header size (NSYMBT, word 24) exceeds the file."""
    if target != "mrc" or len(data) < 1024:
        return False
    order = "<" if data[212:213] in (b"\x44", b"\x41") or data[212:213] != b"\x11" else ">"
    return any(struct.unpack(e + "i", data[92:96])[0] > len(data) for e in {order, "<"})


def _nrrd_huge_file_range(target: str, data: bytes) -> bool:
    if target not in ("nrrd", "nrrd-gz", "nhdr"):
        return False
    import re

    head = data.partition(b"\n\n")[0].decode("utf-8", "replace")
    for m in re.finditer(
        r"^data ?file\s*:\s*(\S*%\S*)\s+([+-]?\d+)\s+([+-]?\d+)\s+([+-]?\d+)", head, re.M | re.I
    ):
        lo, hi, step = (int(g) for g in m.groups()[1:])
        if step != 0 and (hi - lo) // step + 1 > 10_000:
            return True
    return False


KNOWN: tuple[Known, ...] = ()


def known_before(target: str, data: bytes) -> Known | None:
    for k in KNOWN:
        if k.before is not None and k.before(target, data):
            return k
    return None


def known_after(target: str, data: bytes, out: Outcome) -> Known | None:
    for k in KNOWN:
        try:
            if k.after is not None and k.after(target, data, out):
                return k
        except Exception:  # noqa: BLE001 - a predicate must never hide the real report
            continue
    return None


# ----------------------------------------------------------------------------- checks
# Each check runs one input and returns (why, outcome) for a failure, ("known:<test>", ...)
# for a known one, or (None, outcome).


def check_cvr_bytes(data: bytes) -> tuple[str | None, Outcome | None]:
    """from_bytes: CvrFormatError or a CompressedVolume; small accepted ones must decode."""
    out = guarded(cvrfile.from_bytes, data)
    why = problem(out, alloc_bound(len(data)), CvrFormatError)
    if why:
        k = known_after("cvr", data, out)
        return (f"known:{k.test}" if k else why), out
    cv = out.value
    if cv is None or math.prod(cv.shape) > 1 << 20:
        return None, out
    dec = guarded(codec.decode, cv)
    why = problem(dec, alloc_bound(len(data)) + 16 * math.prod(cv.shape), CvrError)
    if not why and dec.exc is None and not np.isfinite(dec.value).all():
        why = "nonfinite: decode of an accepted file gives NaN/Inf voxels"
    if why:
        k = known_after("cvr-decode", data, dec)
        return (f"known:{k.test}" if k else why), dec
    return None, out


def check_cvr_file(data: bytes, path: Path) -> tuple[str | None, Outcome | None]:
    """read / read_header / read_subcube_spectrum of a file: CvrError or success."""
    path.write_bytes(data)
    first = None
    for fn, args in (
        (cvrfile.read, (path,)),
        (cvrfile.read_header, (path,)),
        (cvrfile.read_subcube_spectrum, (path, 0)),
        (cvrfile.read_subcube_spectrum, (path, 1)),
    ):
        out = guarded(fn, *args)
        first = first or out
        why = problem(out, alloc_bound(len(data)), (CvrFormatError, CvrInputError))
        if why:
            k = known_after("cvr", data, out)
            return (f"known:{k.test}" if k else f"{fn.__name__}: {why}"), out
    return None, first  # the outcome of read()


def check_reader(seed: ReaderSeed, data: bytes, folder: Path) -> tuple[str | None, Outcome | None]:
    """io_formats.read of ``data`` written under the seed's file name."""
    k = known_before(seed.target, data)
    if k is not None:
        return f"known:{k.test}", None
    for name, content in seed.extra:
        if not (folder / name).is_file():
            (folder / name).write_bytes(content)
    path = folder / seed.name
    path.write_bytes(data)
    bound = alloc_bound(len(data), seed.compressed)
    out = guarded(io_formats.read, path, cap=max(4 * bound, 512 * MIB), **seed.kwargs)
    why = problem(out, bound, CvrError)
    if why:
        k = known_after(seed.target, data, out)
        return (f"known:{k.test}" if k else why), out
    return None, out


def mutate_reader_input(src: Source, seed: ReaderSeed, others: Sequence[bytes]) -> bytes:
    """Garbage, a truncation, or a mutation (header-focused) of the seed's bytes."""
    how = src.int(0, 9)
    if how == 0:
        return src.blob(0, 512)
    if how == 1:
        return seed.data[: src.int(0, len(seed.data))]
    if seed.text and how in (2, 3, 4, 5):
        return mutate_nrrd_text(src, seed.data)
    focus = 512 if how < 7 else 0
    return mutate_bytes(src, seed.data, others, max_ops=4, focus=focus)


def run_check(why: str | None, out: Outcome | None) -> None:
    """Fail on a new failure; known ones are recorded by their regression tests."""
    assert why is None or why.startswith("known:"), why


# ----------------------------------------------------------------------------- fixtures


CVR_SEEDS = cvr_seeds()
QUIET_LOGGERS = ("tifffile", "nibabel")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def seeds(workdir) -> dict[str, ReaderSeed]:
    return reader_seeds(workdir / "seeds")


@pytest.fixture(autouse=True, scope="module")
def _quiet_tifffile():
    """tifffile and nibabel log every damaged field; the tests look at exceptions, not logs."""
    logs = [logging.getLogger(name) for name in QUIET_LOGGERS]
    levels = [log.level for log in logs]
    for log in logs:
        log.setLevel(logging.CRITICAL)
    yield
    for log, level in zip(logs, levels, strict=True):
        log.setLevel(level)


# ----------------------------------------------------------------------------- .cvr


def test_seeds_are_valid_and_the_guard_works(workdir):
    for blob in CVR_SEEDS:
        assert check_cvr_bytes(blob)[0] is None
        assert check_cvr_file(blob, workdir / "seed.cvr")[0] is None
    out = guarded(bytearray, 80 * MIB)
    assert problem(out, alloc_bound(10)).startswith("alloc")
    out = guarded(time.sleep, 5, time_bound=0.2)
    assert out.hung and problem(out, alloc_bound(0)).startswith("hang")
    out = guarded(int, "x")
    assert problem(out, alloc_bound(0)).startswith("exception: ValueError")
    assert problem(guarded(lambda: 3), alloc_bound(0)) is None


@settings(max_examples=examples(60))
@given(data=st.data())
def test_mutated_cvr_bytes_rejected_cleanly(data):
    src = HypothesisSource(data)
    k = src.int(0, len(CVR_SEEDS) - 1)
    blob = mutate_cvr(src, CVR_SEEDS[k], CVR_SEEDS[:k] + CVR_SEEDS[k + 1 :])
    run_check(*check_cvr_bytes(blob))


@settings(max_examples=examples(30))
@given(data=st.data())
def test_hostile_headers_with_valid_crcs(data):
    """Only the header changes; every CRC and length is right, so validation must catch it."""
    src = HypothesisSource(data)
    blob = CVR_SEEDS[src.int(0, len(CVR_SEEDS) - 1)]
    version, secs = cvr_split(blob)
    secs[0] = _json(mutate_header(src, json.loads(secs[0])))
    run_check(*check_cvr_bytes(cvr_join(secs, version)))


@settings(max_examples=examples(20))
@given(st.binary(max_size=256), st.booleans())
def test_garbage_bytes(data, with_magic):
    if with_magic:
        data = cvrfile.MAGIC + data
    run_check(*check_cvr_bytes(data))


@settings(max_examples=examples(15))
@given(data=st.data())
def test_mutated_cvr_files_through_the_file_readers(data, workdir):
    src = HypothesisSource(data)
    blob = mutate_cvr(src, CVR_SEEDS[src.int(0, len(CVR_SEEDS) - 1)], CVR_SEEDS)
    run_check(*check_cvr_file(blob, workdir / "m.cvr"))


def test_every_truncation_of_a_small_file(workdir):
    """All prefixes of the smallest seed (deterministic sweep, a few hundred inputs)."""
    blob = min(CVR_SEEDS, key=len)
    for n in range(len(blob)):
        run_check(*check_cvr_bytes(blob[:n]))


# ----------------------------------------------------------------------------- readers

READER_TARGETS = (
    "npy",
    "raw",
    "nrrd",
    "nrrd-gz",
    "nhdr",
    "nii",
    "nii.gz",
    "mrc",
    "tif",
    "tif-zlib",
)


def _seed(seeds, target) -> ReaderSeed:
    if target not in seeds:
        pytest.skip(f"the reader library for {target} is not installed")
    return seeds[target]


@pytest.mark.parametrize("target", READER_TARGETS)
def test_reader_seed_reads(seeds, workdir, target):
    seed = _seed(seeds, target)
    why, out = check_reader(seed, seed.data, workdir)
    assert why is None and out.exc is None, why
    assert out.value.shape == (5, 6, 7)


@pytest.mark.parametrize("target", READER_TARGETS)
@settings(max_examples=examples(12))
@given(data=st.data())
def test_damaged_volume_files(seeds, workdir, target, data):
    seed = _seed(seeds, target)
    src = HypothesisSource(data)
    others = [s.data for t, s in seeds.items() if t != target]
    run_check(*check_reader(seed, mutate_reader_input(src, seed, others), workdir))


@pytest.mark.parametrize("target", ("npy", "nrrd", "nii", "mrc", "tif"))
def test_every_short_prefix(seeds, workdir, target):
    """Truncations inside the header region (every 7th length up to 400 bytes)."""
    seed = _seed(seeds, target)
    for n in range(0, min(400, len(seed.data)), 7):
        run_check(*check_reader(seed, seed.data[:n], workdir))


# ----------------------------------------------------------------------------- entropy streams


def _entropy_sample():
    rng = np.random.default_rng(3)
    rows = rng.integers(-60, 60, (24, 33))
    rows[:, 9:] *= rng.random((24, 24)) < 0.2
    rows[5] = 0
    return rows, entropy.encode_rows(rows)


ROWS, ENC = _entropy_sample()


def check_decode_rows(src: Source) -> tuple[str | None, Outcome | None]:
    """decode_rows on a mutated payload, offsets, lengths, row length or table.

    CvrFormatError / CvrInputError or success; a success on the intact payload and table
    with the true lengths must give back the encoded rows.
    """
    payload = ENC.payload.tobytes()
    if src.chance(2, 3):
        payload = mutate_bytes(src, payload)
    offs = ENC.bit_offsets.astype(np.uint64)
    lens = ENC.bit_lengths.astype(np.uint64)
    pick = np.array(sorted({src.int(0, len(offs) - 1) for _ in range(src.int(0, 6))}), np.int64)
    if src.chance(1, 2):
        offs, lens = offs[pick], lens[pick]
    offs, lens = offs.copy(), lens.copy()
    for arr in (offs, lens):
        for _ in range(src.int(0, 2)):
            if arr.size:
                j = src.int(0, arr.size - 1)
                v = src.pick(INTERESTING_INTS + (int(arr[j]) + 1, max(0, int(arr[j]) - 1)))
                arr[j] = np.uint64(v & (2**64 - 1))
    if src.chance(1, 6):
        offs = offs.astype(np.int64) - src.int(0, 3)  # negative offsets
    row_length = ENC.row_length if src.chance(3, 4) else src.pick((1, 2, 8, 32, 34, 4096))
    table = ENC.table
    if src.chance(1, 6):
        try:
            table = HuffmanTable.from_bytes(mutate_bytes(src, ENC.table.to_bytes(), max_ops=2))
        except CvrFormatError:
            table = ENC.table
    with_lengths = src.chance(2, 3)
    out = guarded(
        entropy.decode_rows, payload, offs, table, row_length, lens if with_lengths else None
    )
    why = problem(out, alloc_bound(len(payload) + 16 * offs.size * row_length), CvrError)
    if why or out.exc is not None:
        return why, out
    got = out.value
    if got.shape != (offs.size, row_length) or got.dtype != np.int32:
        return f"wrong: decode_rows returned {got.dtype} {got.shape}", out
    intact = payload == ENC.payload.tobytes() and table is ENC.table and with_lengths
    if intact and row_length == ENC.row_length:
        idx = np.minimum(np.searchsorted(ENC.bit_offsets, offs.astype(np.uint64)), len(ROWS) - 1)
        if np.array_equal(ENC.bit_offsets[idx], offs) and not np.array_equal(got, ROWS[idx]):
            return "wrong: decode_rows accepted intact streams but returned other rows", out
    return None, out


@settings(max_examples=examples(60))
@given(data=st.data())
def test_decode_rows_with_mutated_payloads_and_offsets(data):
    run_check(*check_decode_rows(HypothesisSource(data)))


# ----------------------------------------------------------------------------- regressions
# One named test per distinct failure found by the fuzzing above (minimal reproductions).
# xfail(strict=True): the bug is present today; when core/ is fixed the test passes, strict
# xfail turns that into a failure, and the mark and the KNOWN entry are to be removed.


def _cvr_with_header(change, k: int = 0) -> bytes:
    version, secs = cvr_split(CVR_SEEDS[k])
    h = json.loads(secs[0])
    change(h)
    secs[0] = _json(h)
    return cvr_join(secs, version)


@pytest.mark.parametrize("stats", [5, "text", [1, 2], 1.5])
def test_regression_cvr_stats_not_an_object(stats):
    """A header whose 'stats' is not an object: found by fuzzing, fixed in cvrfile."""
    blob = _cvr_with_header(lambda h: h.update(stats=stats))
    with pytest.raises(CvrFormatError, match="stats"):
        cvrfile.from_bytes(blob)


@pytest.mark.parametrize("dim", [1e308, 10**400], ids=["1e308", "10**400"])
def test_regression_cvr_shape_overflow(dim):
    """Found by fuzzing (OverflowError from the float product); fixed in cvrfile."""
    blob = _cvr_with_header(lambda h: h.update(shape=[dim, 7, 9]))
    with pytest.raises(CvrFormatError, match="shape|digits"):  # 10**400: refused as JSON
        cvrfile.from_bytes(blob)


@pytest.mark.parametrize("header", [b"\xff\xfe{", b"{not json"])
def test_regression_cvr_read_header_not_json(tmp_path, header):
    """Found by fuzzing (UnicodeDecodeError/JSONDecodeError from read_header); fixed."""
    version, secs = cvr_split(CVR_SEEDS[0])
    p = tmp_path / "bad.cvr"
    p.write_bytes(cvr_join([header, *secs[1:]], version))
    with pytest.raises(CvrFormatError):  # cvrfile.read already gets this right
        cvrfile.read(p)
    with pytest.raises(CvrFormatError, match="JSON"):
        cvrfile.read_header(p)


@pytest.mark.parametrize(
    "change",
    [
        {"dc_step": 1e308},
        {"step_base": 2**20},
        {"value_min": -1e300},
        {"settings": {"freq_weight": 1e308}},
    ],
    ids=["dc_step", "step_base", "value_min", "freq_weight"],
)
def test_regression_cvr_hostile_steps_decode_to_inf(change):
    """Found by fuzzing (Inf/NaN voxels and pixels); fixed by range checks in cvrfile/codec.

    Accepting such a header is fine only if decoding and rendering stay finite.
    """
    from core.render import pipeline as render
    from core.render.camera import orthographic_view
    from core.render.transfer import TransferFunction

    def apply(h):
        for key, v in change.items():
            if isinstance(v, dict):
                h[key].update(v)
            else:
                h[key] = v

    blob = _cvr_with_header(apply)
    try:
        cv = cvrfile.from_bytes(blob)
    except CvrFormatError:
        return  # refused up front: fixed
    with np.errstate(all="ignore"):
        try:
            vol = codec.decode(cv)
        except CvrError:
            return  # refused at decode time: fixed too
        assert np.isfinite(vol).all(), "decode gives Inf/NaN voxels"
        img = render.render(
            cv, orthographic_view(cv.shape, (0.3, 0.5, 0.8)), TransferFunction("exponential")
        )
        assert np.isfinite(img.rgba).all(), "render gives NaN pixels"


def test_regression_npy_header_length_beyond_file(tmp_path):
    """A 100-byte .npy (version 2.0 header length 0xFFFFFFF0) asks for 4 GiB."""
    hdr = b"{'descr': '<i2', 'fortran_order': False, 'shape': (2, 2, 2), }"
    p = tmp_path / "hostile.npy"
    p.write_bytes(b"\x93NUMPY\x02\x00" + struct.pack("<I", 0xFFFF_FFF0) + hdr + b"\n" + bytes(16))
    assert _npy_header_len_beyond_file("npy", p.read_bytes())
    out = guarded(io_formats.read, p)
    assert isinstance(out.exc, CvrInputError), problem(out, alloc_bound(100))
    assert problem(out, alloc_bound(p.stat().st_size)) is None


def _nifti_declaring(tmp_path: Path, dims, gz: bool) -> Path:
    import nibabel as nib

    p = tmp_path / ("n.nii.gz" if gz else "n.nii")
    nib.save(nib.Nifti1Image(np.zeros((2, 2, 2), np.float32), np.eye(4)), str(p))
    raw = bytearray(gzip.decompress(p.read_bytes()) if gz else p.read_bytes())
    struct.pack_into("<4h", raw, 40, 3, *dims)
    p.write_bytes(gzip.compress(bytes(raw)) if gz else bytes(raw))
    return p


@pytest.mark.parametrize("gz", [False, True], ids=["nii", "nii.gz"])
def test_regression_nifti_data_beyond_file(tmp_path, gz):
    """A 380-byte NIfTI whose dims say 1024^3 float32: 4 GiB allocated (16 s) today."""
    pytest.importorskip("nibabel")
    p = _nifti_declaring(tmp_path, (1024, 1024, 1024), gz)
    assert _nifti_data_beyond_file("nii.gz" if gz else "nii", p.read_bytes())
    out = guarded(io_formats.read, p, cap=1 << 30)  # MemoryError quickly instead of 4 GiB
    assert isinstance(out.exc, CvrInputError), problem(out, alloc_bound(p.stat().st_size, gz))
    assert problem(out, alloc_bound(p.stat().st_size, gz)) is None


def test_regression_tiff_strip_beyond_file(tmp_path):
    """A 400-byte zlib TIFF whose StripByteCounts says 512 MiB makes tifffile read 512 MiB.

    (Uncompressed pages are safe: tifffile clips them to the file.)
    """
    tifffile = pytest.importorskip("tifffile")
    p = tmp_path / "t.tif"
    tifffile.imwrite(
        str(p), np.zeros((3, 4, 5), np.int16), compression="zlib", photometric="minisblack"
    )
    with tifffile.TiffFile(str(p)) as tif:
        tag = tif.pages[0].tags["StripByteCounts"]
        at = tag.valueoffset
    raw = bytearray(p.read_bytes())
    struct.pack_into("<I", raw, at, 512 * MIB)
    p.write_bytes(bytes(raw))
    assert _tiff_strips_beyond_file("tif-zlib", bytes(raw))
    out = guarded(io_formats.read, p)
    assert problem(out, alloc_bound(len(raw))) is None
    assert isinstance(out.exc, CvrInputError)


def test_regression_nrrd_spacings_count_mismatch(tmp_path):
    pytest.importorskip("nrrd")
    p = tmp_path / "s.nrrd"
    p.write_bytes(
        b"NRRD0004\ntype: float\ndimension: 3\nsizes: 2 2 2\nspacings: 1 1\n"
        b"encoding: ascii\n\n1 2 3 4 5 6 7 8\n"
    )
    with pytest.raises(CvrInputError, match="spacings"):
        io_formats.read(p)


def test_regression_nrrd_data_file_range_huge(tmp_path):
    """'data file: s%d.raw 1 100000 1' for sizes 2 2 2 (2 files needed): must refuse at once."""
    pytest.importorskip("nrrd")
    p = tmp_path / "r.nhdr"
    p.write_bytes(
        b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n"
        b"data file: s%d.raw 1 100000 1\n\n"
    )
    assert _nrrd_huge_file_range("nhdr", p.read_bytes())
    out = guarded(io_formats.read, p)
    assert isinstance(out.exc, CvrInputError)
    # 100k names take ~0.8 s and ~7 MiB today; 2e9 would take hours.  A fix refuses in ms.
    assert out.seconds < 0.2 and out.peak < 2 * MIB, (out.seconds, out.peak)


def _tiff_with_circular_ifd(tmp_path: Path) -> Path:
    """A valid one-page TIFF whose next-IFD pointer leads to an empty IFD pointing to itself."""
    tifffile = pytest.importorskip("tifffile")
    p = tmp_path / "loop.tif"
    tifffile.imwrite(str(p), np.zeros((4, 5), np.uint8), metadata=None)  # generic series
    raw = bytearray(p.read_bytes())
    if len(raw) % 2:
        raw += b"\0"
    loop = len(raw)
    raw += struct.pack("<HI", 0, loop)  # 0 tags, next IFD = itself
    (first,) = struct.unpack("<I", raw[4:8])
    (n,) = struct.unpack("<H", raw[first : first + 2])
    struct.pack_into("<I", raw, first + 2 + 12 * n, loop)
    p.write_bytes(bytes(raw))
    return p


def test_regression_tiff_circular_ifd_chain_hangs(tmp_path):
    """io_formats.read of this 200-byte TIFF never returns today (found by tools/fuzz.py)."""
    p = _tiff_with_circular_ifd(tmp_path)
    assert _tiff_ifd_cycle("tif", p.read_bytes())
    out = guarded(io_formats.read, p, time_bound=1.0)
    assert not out.hung, "io_formats.read did not answer within 1 s"
    assert isinstance(out.exc, CvrInputError) or out.exc is None


def test_regression_nrrd_data_file_list_bad_subdim(tmp_path):
    pytest.importorskip("nrrd")
    (tmp_path / "a.raw").write_bytes(bytes(4))
    p = tmp_path / "l.nhdr"
    p.write_bytes(
        b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 2 2 1\nencoding: raw\n"
        b"data file: LIST (nan,0,0)\na.raw\n\n"
    )
    with pytest.raises(CvrInputError, match="subdim|data file"):
        io_formats.read(p)


def test_regression_nrrd_data_file_name_too_long(tmp_path):
    pytest.importorskip("nrrd")
    p = tmp_path / "long.nhdr"
    p.write_bytes(
        b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n"
        b"data file: " + b"x" * 5000 + b".raw\n\n"
    )
    with pytest.raises(CvrInputError):
        io_formats.read(p)


def test_regression_mrc_extended_header_beyond_file(tmp_path):
    """A 1.1 KB MRC whose NSYMBT says 1.2e9: mrcfile allocates 1.2 GB before failing."""
    mrcfile = pytest.importorskip("mrcfile")
    p = tmp_path / "ext.mrc"
    with mrcfile.new(str(p), overwrite=True) as m:
        m.set_data(np.zeros((5, 6, 7), np.int16))
    raw = bytearray(p.read_bytes())
    struct.pack_into("<i", raw, 92, 1_200_000_000)
    p.write_bytes(bytes(raw))
    assert _mrc_ext_header_beyond_file("mrc", bytes(raw))
    out = guarded(io_formats.read, p, cap=256 * MIB)  # MemoryError at once instead of 1.2 GB
    assert problem(out, alloc_bound(len(raw))) is None
    assert isinstance(out.exc, CvrInputError)
