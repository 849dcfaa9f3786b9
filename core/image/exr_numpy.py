"""OpenEXR files written and read with NumPy and zlib alone (no OpenEXR library).

Inside Blender no second copy of the OpenEXR or Imath libraries may be loaded beside
the one Blender links (a different version crashes it), so the add-on writes its layer
with this module; :mod:`core.image.exr` uses it too when the ``OpenEXR`` package is
missing or the process is Blender.

What is written: a single-part scanline image (OpenEXR 2.x layout), lines in
increasing y (array row 0 is the top scanline), ZIP compression (zlib over 16
scanlines with the format's byte interleave and delta predictor) or none; channels
``R, G, B, A`` (float32, or float16 with ``half=True``) and ``Z`` (float32), or with
``multilayer=True`` Blender's pass names ``ViewLayer.Combined.R/G/B/A`` and
``ViewLayer.Depth.Z`` plus the ``BlenderMultiChannel`` string Blender writes itself.
Header attributes as in :mod:`core.image.exr`: ``string``, ``int`` (32-bit),
``float`` (32-bit) and, for a 4x4 matrix, ``m44d`` (float64) plus ``<name>_text``.

What is read (:func:`read_exr`): single-part scanline files with no, ZIPS or ZIP
compression and HALF, FLOAT or UINT channels, which covers what :func:`write_exr`
writes and what Blender writes with the ZIP codec; other files raise
``CvrFormatError``.
"""

from __future__ import annotations

import os
import struct
import zlib
from typing import Any

import numpy as np

from ..errors import CvrFormatError, CvrInputError, CvrSettingsError
from ..files.atomic import atomic_write
from ..files.guards import shown

__all__ = [
    "write_exr",
    "read_exr",
    "encode_exr",
    "matrix_text",
    "header_attributes",
    "checked_image",
    "HALF_MAX",
    "RESERVED",
    "NO_COMPRESSION",
    "ZIPS_COMPRESSION",
    "ZIP_COMPRESSION",
]

#: Largest finite float16 value.
HALF_MAX = 65504.0
#: Compression codes of the format (the ``compression`` attribute).
NO_COMPRESSION, ZIPS_COMPRESSION, ZIP_COMPRESSION = 0, 2, 3
_LINES_PER_CHUNK = {NO_COMPRESSION: 1, ZIPS_COMPRESSION: 1, ZIP_COMPRESSION: 16}
_MAGIC = 20000630
_LONG_NAMES = 0x400
_SINGLE_PART_FLAGS = 0x200 | 0x800 | 0x1000  # tiled, deep, multi-part
_PIXEL_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
_MULTILAYER_TAG = "Blender V2.55.1 and newer"
_MAX_HEADER = 1 << 24

#: Attribute names the writer sets itself.
RESERVED = frozenset(
    {
        "channels",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "type",
        "BlenderMultiChannel",
    }
)


def checked_image(a: Any, name: str, shape: tuple[int, ...] | None, ndim: int) -> np.ndarray:
    """``a`` as finite float32 of ``ndim`` dimensions (and ``shape``), or ``CvrInputError``."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise CvrInputError(f"{name} must be numeric, got dtype {arr.dtype}")
    if arr.ndim != ndim or (shape is not None and arr.shape != shape) or 0 in arr.shape:
        want = "(H, W, 4)" if ndim == 3 else f"(H, W) = {shape[:2] if shape else '(H, W)'}"
        raise CvrInputError(f"{name} must have shape {want}, got {arr.shape}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise CvrInputError(f"{name} contains NaN or Inf; replace them before writing the EXR")
    return arr


def matrix_text(m: np.ndarray) -> str:
    """The 16 numbers of a 4x4 matrix, row-major, space-separated, round-trip exact."""
    return " ".join(repr(float(x)) for x in np.asarray(m, np.float64).ravel())


def _attribute_value(key: str, value: Any, attributes: dict) -> Any:
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        raise CvrSettingsError(f"EXR attribute {key!r}: write booleans as 0/1 or a string")
    if isinstance(value, (int, np.integer)):
        if not -(2**31) <= int(value) < 2**31:
            raise CvrSettingsError(f"EXR attribute {key!r}: int {value} exceeds 32 bits")
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            raise CvrSettingsError(f"EXR attribute {key!r} is not finite: {value}")
        return float(value)
    m = np.asarray(value)
    if m.shape != (4, 4) or m.dtype.kind not in "iuf" or not np.isfinite(m).all():
        raise CvrSettingsError(
            f"EXR attribute {key!r}: use a string, int, float or finite 4x4 matrix, "
            f"got {type(value).__name__} {getattr(m, 'shape', '')}"
        )
    if f"{key}_text" in attributes:
        raise CvrSettingsError(f"EXR attribute {key}_text would be written twice")
    return np.ascontiguousarray(m, dtype=np.float64)


def header_attributes(attributes: dict | None) -> dict:
    """Checked attributes: str, int, float, or float64 (4, 4) plus its ``<name>_text``."""
    out: dict[str, Any] = {}
    given = attributes or {}
    for key, value in given.items():
        if not isinstance(key, str) or not key or key in RESERVED or "\0" in key:
            raise CvrSettingsError(f"invalid or reserved EXR attribute name {key!r}")
        out[key] = _attribute_value(key, value, given)
        if isinstance(out[key], np.ndarray):
            out[f"{key}_text"] = matrix_text(out[key])
    return out


# ------------------------------------------------------------------------------ writing


def _attr(name: str, kind: str, payload: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(payload)) + payload


def _user_attr(name: str, value: Any) -> bytes:
    if isinstance(value, str):
        return _attr(name, "string", value.encode("utf-8"))
    if isinstance(value, int):
        return _attr(name, "int", struct.pack("<i", value))
    if isinstance(value, float):
        return _attr(name, "float", struct.pack("<f", value))
    return _attr(name, "m44d", np.asarray(value, "<f8").tobytes())


def _channel_list(channels: dict[str, np.ndarray]) -> bytes:
    codes = {v: k for k, v in _PIXEL_TYPES.items()}
    out = b""
    for name in channels:
        code = codes[channels[name].dtype.newbyteorder("<")]
        out += name.encode() + b"\0" + struct.pack("<iB3xii", code, 0, 1, 1)
    return out + b"\0"


def _header(
    channels: dict[str, np.ndarray], width: int, height: int, compression: int, attributes: dict
) -> bytes:
    box = struct.pack("<4i", 0, 0, width - 1, height - 1)
    parts = [
        _attr("channels", "chlist", _channel_list(channels)),
        _attr("compression", "compression", bytes([compression])),
        _attr("dataWindow", "box2i", box),
        _attr("displayWindow", "box2i", box),
        _attr("lineOrder", "lineOrder", b"\0"),
        _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attr("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
        _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ]
    parts += [_user_attr(k, v) for k, v in attributes.items()]
    names = list(channels) + list(attributes)
    flags = _LONG_NAMES if any(len(n.encode()) > 31 for n in names) else 0
    return struct.pack("<ii", _MAGIC, 2 | flags) + b"".join(parts) + b"\0"


def _zip_pack(raw: bytes) -> bytes:
    """The format's ZIP/ZIPS block: bytes interleaved (even, then odd), delta-coded, zlib."""
    a = np.frombuffer(raw, np.uint8)
    t = np.concatenate([a[0::2], a[1::2]])
    d = t.copy()
    d[1:] = (t[1:].astype(np.int16) - t[:-1] + 128) % 256
    packed = zlib.compress(d.tobytes(), 6)
    return packed if len(packed) < len(raw) else raw  # stored raw when it does not shrink


def _zip_unpack(data: bytes, size: int) -> bytes:
    try:
        d = np.frombuffer(zlib.decompress(data), np.uint8)
    except zlib.error as exc:
        raise CvrFormatError(f"corrupt ZIP block in the EXR data ({exc})") from None
    if d.size != size:
        raise CvrFormatError(f"an EXR block inflates to {d.size} bytes, expected {size}")
    t = ((np.cumsum(d.astype(np.int64) - 128) + 128) % 256).astype(np.uint8)
    half = (size + 1) // 2
    out = np.empty(size, np.uint8)
    out[0::2], out[1::2] = t[:half], t[half:]
    return out.tobytes()


def encode_exr(
    channels: dict[str, np.ndarray],
    attributes: dict | None = None,
    compression: int = ZIP_COMPRESSION,
) -> bytes:
    """The bytes of a scanline EXR holding ``channels`` (name -> (H, W) float16/float32/uint32).

    Channels are stored sorted by name, as the format requires; ``attributes`` are
    checked by :func:`header_attributes`.
    """
    return _encode(channels, header_attributes(attributes), compression)


def _encode(channels: dict[str, np.ndarray], attributes: dict, compression: int) -> bytes:
    if compression not in _LINES_PER_CHUNK:
        raise CvrSettingsError(f"EXR compression must be 0, 2 or 3, got {compression!r}")
    if not channels:
        raise CvrInputError("an EXR file needs at least one channel")
    ordered = {n: np.asarray(channels[n]) for n in sorted(channels)}
    shapes = {a.shape for a in ordered.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise CvrInputError(f"EXR channels must share one (H, W) shape, got {sorted(shapes)}")
    height, width = next(iter(shapes))
    for name, a in ordered.items():
        if a.dtype.newbyteorder("<") not in _PIXEL_TYPES.values() or not name or "\0" in name:
            raise CvrInputError(f"EXR channel {name!r}: dtype {a.dtype} or name not storable")
        ordered[name] = np.ascontiguousarray(a, a.dtype.newbyteorder("<"))
    header = _header(ordered, width, height, compression, attributes)
    step = _LINES_PER_CHUNK[compression]
    lines = np.concatenate([a.reshape(height, -1).view(np.uint8) for a in ordered.values()], 1)
    chunks = []
    for y in range(0, height, step):
        raw = lines[y : y + step].tobytes()
        data = raw if compression == NO_COMPRESSION else _zip_pack(raw)
        chunks.append(struct.pack("<ii", y, len(data)) + data)
    offsets = np.cumsum([0] + [len(c) for c in chunks[:-1]], dtype=np.int64)
    offsets += len(header) + 8 * len(chunks)
    return header + offsets.astype("<u8").tobytes() + b"".join(chunks)


def write_exr(
    path: str | os.PathLike,
    rgba: np.ndarray,
    *,
    depth: np.ndarray | None = None,
    attributes: dict | None = None,
    half: bool = False,
    multilayer: bool = False,
    compression: int = ZIP_COMPRESSION,
) -> None:
    """Write premultiplied RGBA (H, W, 4) and optional depth (H, W) to ``path``, atomically.

    The arguments are those of :func:`core.image.exr.write_exr` (pixels linear, row 0
    the top scanline, depth in scene units with e.g. 1e10 for empty pixels), plus
    ``compression`` (:data:`ZIP_COMPRESSION` or :data:`NO_COMPRESSION`).  Raises
    ``CvrInputError`` (shapes, non-finite pixels), ``CvrSettingsError`` (attributes,
    half-float overflow, an unusable path or a failed write).
    """
    img = checked_image(rgba, "rgba", None, 3)
    if img.shape[2] != 4:
        raise CvrInputError(f"rgba must have shape (H, W, 4), got {img.shape}")
    z = None if depth is None else checked_image(depth, "depth", img.shape[:2], 2)
    if half and float(np.abs(img).max()) > HALF_MAX:
        raise CvrSettingsError(
            f"pixel values up to {float(np.abs(img).max()):g} exceed the half-float range "
            f"({HALF_MAX:g}); write full float (half=False) or scale the image"
        )
    ctype = np.float16 if half else np.float32
    prefix = "ViewLayer.Combined." if multilayer else ""
    channels = {prefix + c: img[..., i].astype(ctype) for i, c in enumerate("RGBA")}
    if z is not None:
        channels["ViewLayer.Depth.Z" if multilayer else "Z"] = z
    attrs = header_attributes(attributes)
    if multilayer:
        attrs["BlenderMultiChannel"] = _MULTILAYER_TAG
    data = _encode(channels, attrs, compression)
    atomic_write(path, lambda fh: fh.write(data))


# ------------------------------------------------------------------------------ reading


def _cstring(b: bytes, pos: int, where: str) -> tuple[str, int]:
    end = b.find(b"\0", pos, pos + 256)
    if end < 0:
        raise CvrFormatError(f"{where}: unterminated name in the EXR header")
    return b[pos:end].decode("utf-8", "replace"), end + 1


def _decode_attr(kind: str, v: bytes) -> Any:
    simple = {"int": "<i", "float": "<f", "double": "<d", "box2i": "<4i", "v2f": "<2f"}
    if kind == "string":
        return v.decode("utf-8", "replace")
    if kind in simple and len(v) == struct.calcsize(simple[kind]):
        out = struct.unpack(simple[kind], v)
        return out[0] if len(out) == 1 else out
    if kind in ("m44d", "m44f") and len(v) in (128, 64):
        return np.frombuffer(v, "<f8" if kind == "m44d" else "<f4").astype(np.float64).reshape(4, 4)
    if kind in ("compression", "lineOrder") and len(v) == 1:
        return v[0]
    return v


def _channels(v: bytes, where: str) -> list[tuple[str, np.dtype]]:
    out, pos = [], 0
    while pos < len(v) and v[pos] != 0:
        name, pos = _cstring(v, pos, where)
        if pos + 16 > len(v):
            raise CvrFormatError(f"{where}: truncated EXR channel list")
        code, _lin, xs, ys = struct.unpack_from("<iB3xii", v, pos)
        pos += 16
        if code not in _PIXEL_TYPES or (xs, ys) != (1, 1):
            raise CvrFormatError(f"{where}: EXR channel {name!r} is subsampled or of type {code}")
        out.append((name, _PIXEL_TYPES[code]))
    return out


def _parse(b: bytes, where: str) -> dict:
    if len(b) < 9 or struct.unpack_from("<i", b, 0)[0] != _MAGIC:
        raise CvrFormatError(f"{where} is not an OpenEXR file")
    version = struct.unpack_from("<i", b, 4)[0]
    if version & 0xFF != 2 or version & _SINGLE_PART_FLAGS:
        raise CvrFormatError(f"{where}: only single-part scanline EXR files can be read here")
    attrs, pos = {}, 8
    while True:
        if pos >= min(len(b), _MAX_HEADER):
            raise CvrFormatError(f"{where}: truncated EXR header")
        if b[pos] == 0:
            pos += 1
            break
        name, pos = _cstring(b, pos, where)
        kind, pos = _cstring(b, pos, where)
        if pos + 4 > len(b):
            raise CvrFormatError(f"{where}: truncated EXR header")
        (size,) = struct.unpack_from("<i", b, pos)
        if size < 0 or pos + 4 + size > len(b):
            raise CvrFormatError(f"{where}: EXR attribute {name!r} runs past the file")
        value = b[pos + 4 : pos + 4 + size]
        attrs[name] = _channels(value, where) if kind == "chlist" else _decode_attr(kind, value)
        pos += 4 + size
    for need in ("channels", "compression", "dataWindow"):
        if need not in attrs:
            raise CvrFormatError(f"{where}: the EXR header has no {need}")
    x0, y0, x1, y1 = attrs["dataWindow"]
    w, h = x1 - x0 + 1, y1 - y0 + 1
    comp = attrs["compression"]
    if comp not in _LINES_PER_CHUNK:
        raise CvrFormatError(
            f"{where}: EXR compression {comp} is not readable here (none, ZIPS or ZIP only); "
            "install the OpenEXR package to read it"
        )
    if not (0 < w <= 1 << 20 and 0 < h <= 1 << 20):
        raise CvrFormatError(f"{where}: EXR data window {w}x{h} is not usable")
    count = -(-h // _LINES_PER_CHUNK[comp])
    if pos + 8 * count > len(b):
        raise CvrFormatError(f"{where}: truncated EXR offset table")
    offsets = np.frombuffer(b, "<u8", count, pos).astype(np.int64)
    return {"attrs": attrs, "w": w, "h": h, "y0": y0, "comp": comp, "offsets": offsets}


def _decode_chunks(b: bytes, f: dict, where: str) -> np.ndarray:
    chans, w, h = f["attrs"]["channels"], f["w"], f["h"]
    line_bytes = sum(w * dt.itemsize for _n, dt in chans)
    step = _LINES_PER_CHUNK[f["comp"]]
    out = np.empty((h, line_bytes), np.uint8)
    for off in f["offsets"]:
        if off < 0 or off + 8 > len(b):
            raise CvrFormatError(f"{where}: EXR chunk offset {off} is outside the file")
        y, size = struct.unpack_from("<ii", b, int(off))
        row = y - f["y0"]
        if row % step or not 0 <= row < h or size < 0 or off + 8 + size > len(b):
            raise CvrFormatError(f"{where}: bad EXR chunk at offset {off}")
        n = min(step, h - row)
        data = b[int(off) + 8 : int(off) + 8 + size]
        expect = n * line_bytes
        if size != expect:
            data = _zip_unpack(data, expect)
        out[row : row + n] = np.frombuffer(data, np.uint8).reshape(n, line_bytes)
    return out


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a single-part scanline EXR (see the module docstring for what is supported).

    Returns ``(channels, attributes)`` like :func:`core.image.exr.read_exr`: each channel
    (H, W) in its stored dtype (float16, float32 or uint32), row 0 the top scanline;
    attributes decoded (``m44d`` as float64 (4, 4), ``box2i`` as a 4-tuple, unknown
    types as bytes), without ``channels``.  ``CvrInputError`` when the file does not
    exist, ``CvrFormatError`` when it cannot be read.
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise CvrInputError(f"EXR file not found: {shown(p)}")
    where = shown(p)
    with open(p, "rb") as fh:
        b = fh.read()
    f = _parse(b, where)
    lines = _decode_chunks(b, f, where)
    channels, col = {}, 0
    for name, dt in f["attrs"]["channels"]:
        nb = f["w"] * dt.itemsize
        channels[name] = (
            np.ascontiguousarray(lines[:, col : col + nb]).view(dt).astype(dt.newbyteorder("="))
        )
        col += nb
    attrs = dict(f["attrs"])
    attrs.pop("channels")
    return channels, attrs
