"""Where a CVR object's compressed bytes live: embedded in its mesh, or in a sidecar file.

* ``EMBEDDED``: the bytes are a custom-property group (see :mod:`.chunks`) on
  ``object.data`` (the mesh), not on the Object, whose properties Blender copies
  on every update.  The key starts with ``_`` so the Custom Properties panel
  does not try to draw megabytes of bytes.
* ``SIDECAR``: ``object.cvr.sidecar_path`` names a ``.cvr`` file, ``//``-relative
  to the .blend file.  Only a regular file is read: a sidecar path stored in a .blend
  someone sent you may name a FIFO or a device, which is refused, not opened.
  Blender does not remap this path on "Save As" to another folder; move the
  sidecar along with the .blend.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import bpy

from ._core import core_module
from .chunks import from_chunks, to_chunks
from .formats import CVR_SUFFIX

__all__ = [
    "PAYLOAD_KEY",
    "embed",
    "has_embedded",
    "embedded_bytes",
    "new_sidecar_path",
    "write_sidecar",
    "sidecar_bytes",
    "payload_bytes",
    "load_compressed",
    "payload_key",
    "load_compressed_cached",
    "clear_cache",
    "sidecar_file",
]

#: Parsed volumes kept by :func:`load_compressed_cached` (renders of an animation reuse them).
CACHE_SIZE = 4
_cache: OrderedDict[tuple, object] = OrderedDict()

PAYLOAD_KEY = "_cvr_payload"


def embed(id_data: bpy.types.ID, data: bytes) -> None:
    """Store ``data`` on ``id_data`` (normally the CVR object's mesh)."""
    id_data[PAYLOAD_KEY] = to_chunks(data)


def has_embedded(id_data: bpy.types.ID | None) -> bool:
    """True when ``id_data`` holds embedded compressed bytes."""
    return id_data is not None and PAYLOAD_KEY in id_data.keys()


def embedded_bytes(id_data: bpy.types.ID | None) -> bytes:
    """The bytes stored by :func:`embed`."""
    if not has_embedded(id_data):
        name = getattr(id_data, "name", "?")
        raise core_module("errors").CvrFormatError(f"'{name}' holds no embedded compressed volume")
    return from_chunks(id_data[PAYLOAD_KEY])


def new_sidecar_path(stem: str) -> tuple[Path, str]:
    """A free ``.cvr`` file name next to the saved .blend: ``(absolute path, "//name.cvr")``.

    Raises ``CvrSettingsError`` when the .blend has never been saved, because a
    ``//`` path means nothing then.
    """
    errors = core_module("errors")
    if not bpy.data.filepath:
        raise errors.CvrSettingsError(
            "sidecar storage needs a saved .blend file: save it first, or choose Embedded storage"
        )
    folder = Path(bpy.path.abspath("//"))
    safe = bpy.path.clean_name(stem) or "volume"
    for i in range(10000):
        name = f"{safe}{CVR_SUFFIX}" if i == 0 else f"{safe}.{i:03d}{CVR_SUFFIX}"
        path = folder / name
        if not path.exists():
            return path, "//" + name
    raise errors.CvrSettingsError(f"no free sidecar file name for '{safe}' in {folder}")


def write_sidecar(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a partial file never takes the name).

    Only a regular file is ever replaced: a folder, FIFO or device at ``path`` is
    refused with a ``CvrSettingsError``.
    """
    core_module("files.atomic").atomic_write(path, lambda fh: fh.write(data))


def sidecar_file(obj: bpy.types.Object) -> Path:
    """Absolute path of ``obj``'s sidecar ``.cvr`` file (it may not exist)."""
    rel = obj.cvr.sidecar_path
    if not rel:
        raise core_module("errors").CvrInputError(
            f"'{obj.name}' uses sidecar storage but names no sidecar file"
        )
    return Path(bpy.path.abspath(rel, library=obj.library))


def sidecar_bytes(obj: bpy.types.Object) -> bytes:
    """The bytes of ``obj``'s sidecar ``.cvr`` file."""
    errors = core_module("errors")
    rel = obj.cvr.sidecar_path
    path = sidecar_file(obj)
    # A .blend can name any path: a FIFO would block Blender and /dev/zero never ends.
    core_module("files.guards").regular_input(path, f"the sidecar of '{obj.name}' ({rel})")
    try:
        return path.read_bytes()
    except OSError as e:
        raise errors.CvrInputError(
            f"cannot read the sidecar of '{obj.name}' ({rel} -> {path}): {e.strerror or e}"
        ) from None


def payload_bytes(obj: bpy.types.Object) -> bytes:
    """The encoded ``.cvr`` bytes of a CVR object, wherever they are stored."""
    if obj.cvr.storage == "SIDECAR":
        return sidecar_bytes(obj)
    return embedded_bytes(obj.data)


def load_compressed(obj: bpy.types.Object):
    """Decode ``obj``'s bytes into a ``core`` CompressedVolume."""
    return core_module("format.cvrfile").from_bytes(payload_bytes(obj))


def payload_key(obj: bpy.types.Object) -> tuple:
    """A cheap key that changes whenever ``obj``'s stored bytes change."""
    errors = core_module("errors")
    if obj.cvr.storage == "SIDECAR":
        path = sidecar_file(obj)
        st = core_module("files.guards").regular_input(
            path, f"the sidecar of '{obj.name}' ({obj.cvr.sidecar_path})"
        )
        return ("sidecar", str(path), st.st_size, st.st_mtime_ns)
    if not has_embedded(obj.data):
        raise errors.CvrFormatError(f"'{obj.name}' holds no embedded compressed volume")
    group = obj.data[PAYLOAD_KEY]
    return ("embedded", str(group.get("crc32")), float(group.get("size", -1.0)))


def load_compressed_cached(obj: bpy.types.Object):
    """Like :func:`load_compressed`, reusing the last few parsed volumes (keyed by
    :func:`payload_key`), so each frame of an animation does not parse them again."""
    key = payload_key(obj)
    cv = _cache.get(key)
    if cv is None:
        cv = load_compressed(obj)
        _cache[key] = cv
        while len(_cache) > CACHE_SIZE:
            _cache.popitem(last=False)
    else:
        _cache.move_to_end(key)
    return cv


def clear_cache() -> None:
    """Forget every cached volume (called when the add-on is unregistered)."""
    _cache.clear()
