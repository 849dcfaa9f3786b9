"""Where a volume sits in its Blender object: the axis mapping and the proxy box (no bpy).

Axis mapping (array index -> object-local axis)::

    array axis 2 (fastest, "columns") -> local x
    array axis 1 ("rows")             -> local y
    array axis 0 (slowest, "slices")  -> local z

so a CT stored slice by slice (z, y, x order, the order every reader in
``core.io.formats`` produces) stands upright in Blender, whose z axis points up.

One Blender unit is one unit of the file's voxel spacing (usually mm).  The box
covers whole voxel cells: along each axis it is ``shape[k] * spacing[k]`` long
and it is centred at the object origin, so voxel ``(i0, i1, i2)`` has its
centre at local position::

    x = (i2 + 0.5) * spacing[2] - shape[2] * spacing[2] / 2
    y = (i1 + 0.5) * spacing[1] - shape[1] * spacing[1] / 2
    z = (i0 + 0.5) * spacing[0] - shape[0] * spacing[0] / 2
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["box_dimensions", "box_geometry", "box_edges", "voxel_center_local"]

# Faces of the unit box, wound counter-clockwise seen from outside (normals point out).
_BOX_FACES: tuple[tuple[int, int, int, int], ...] = (
    (0, 3, 2, 1),  # -z
    (4, 5, 6, 7),  # +z
    (0, 1, 5, 4),  # -y
    (2, 3, 7, 6),  # +y
    (0, 4, 7, 3),  # -x
    (1, 2, 6, 5),  # +x
)


def _checked(shape: Sequence[int], spacing: Sequence[float]) -> tuple[tuple[int, ...], tuple]:
    shp = tuple(int(n) for n in shape)
    sp = tuple(float(s) for s in spacing)
    if len(shp) != 3 or len(sp) != 3:
        raise ValueError(f"shape and spacing need 3 values each, got {shp} and {sp}")
    if min(shp) < 1 or not all(s > 0 for s in sp):
        raise ValueError(f"shape must be >= 1 and spacing > 0, got {shp} and {sp}")
    return shp, sp


def box_dimensions(shape: Sequence[int], spacing: Sequence[float]) -> tuple[float, float, float]:
    """Physical size ``(x, y, z)`` of a volume of array ``shape`` and voxel ``spacing``."""
    shp, sp = _checked(shape, spacing)
    return (shp[2] * sp[2], shp[1] * sp[1], shp[0] * sp[0])


def box_geometry(
    shape: Sequence[int], spacing: Sequence[float]
) -> tuple[list[tuple[float, float, float]], list[tuple[int, int, int, int]]]:
    """Vertices (8) and quad faces (6, outward normals) of the box centred at the origin."""
    hx, hy, hz = (d / 2.0 for d in box_dimensions(shape, spacing))
    verts = [
        (-hx, -hy, -hz),
        (hx, -hy, -hz),
        (hx, hy, -hz),
        (-hx, hy, -hz),
        (-hx, -hy, hz),
        (hx, -hy, hz),
        (hx, hy, hz),
        (-hx, hy, hz),
    ]
    return verts, [tuple(f) for f in _BOX_FACES]


def box_edges() -> list[tuple[int, int]]:
    """The 12 edges of the box of :func:`box_geometry` (vertex index pairs, sorted)."""
    edges = set()
    for face in _BOX_FACES:
        for a, b in zip(face, face[1:] + face[:1], strict=True):
            edges.add((min(a, b), max(a, b)))
    return sorted(edges)


def voxel_center_local(
    index: Sequence[float], shape: Sequence[int], spacing: Sequence[float]
) -> tuple[float, float, float]:
    """Object-local ``(x, y, z)`` of the centre of voxel ``index = (i0, i1, i2)``."""
    shp, sp = _checked(shape, spacing)
    i0, i1, i2 = (float(i) for i in index)
    return (
        (i2 + 0.5) * sp[2] - shp[2] * sp[2] / 2.0,
        (i1 + 0.5) * sp[1] - shp[1] * sp[1] / 2.0,
        (i0 + 0.5) * sp[0] - shp[0] * sp[0] / 2.0,
    )
