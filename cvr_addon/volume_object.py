"""Create the Blender object of an imported volume: a proxy box carrying the compressed bytes.

The object is a wire box (8 vertices, 12 edges, no faces) of the volume's
size in units of the voxel spacing, centred at the object origin, with the axis
mapping of :mod:`.geometry` (array axes 2, 1, 0 -> local x, y, z); the object's scale
turns spacing units into scene units (1 mm = 0.001 m for millimetre files).  Having no faces it is
drawn as a frame in the viewport and renders as nothing in any engine, while it
stays in the render's depsgraph, so animated transforms are evaluated for every
frame the volume layer is rendered (an object hidden from renders is left out of
that depsgraph).  Its camera icon (``hide_render``) decides whether the volume
joins scene renders.  ``object.cvr`` holds the settings and information; the
bytes sit on ``object.data`` (see :mod:`.storage`).
"""

from __future__ import annotations

import math

import bpy

from . import storage
from .geometry import box_edges, box_geometry
from .pipeline import PreparedVolume

__all__ = ["create_volume_object", "remove_volume_object"]


def _fill_settings(obj: bpy.types.Object, prepared: PreparedVolume, storage_mode: str) -> None:
    s = obj.cvr
    s.is_cvr = True
    s.source_path = prepared.source_path
    s.storage = storage_mode
    s.compressed_bytes = float(len(prepared.data))
    s.raw_bytes = float(prepared.raw_bytes)
    # Exact reconstruction has infinite PSNR; the property keeps 0 for "lossless".
    s.psnr = 0.0 if math.isinf(prepared.psnr) else prepared.psnr
    s.block = prepared.block
    s.shape = prepared.shape
    s.spacing = prepared.spacing


def create_volume_object(
    context: bpy.types.Context,
    prepared: PreparedVolume,
    storage_mode: str,
    sidecar_path: str = "",
    scale: float = 1.0,
) -> bpy.types.Object:
    """Add a CVR object for ``prepared`` to the active collection, at the 3D cursor.

    ``storage_mode`` is ``"EMBEDDED"`` (bytes on the mesh) or ``"SIDECAR"``
    (``sidecar_path``, already written, is recorded).  ``scale`` is the object's
    uniform scale: scene units per unit of the voxel spacing (the box itself is in
    spacing units).  The volume renders with the scene when the scene's layer follows
    it (``scene.cvr.layer_with_scene``).  If anything fails, the new mesh and object are
    removed again before the exception propagates.
    """
    mesh = bpy.data.meshes.new(prepared.name)
    obj = None
    try:
        verts, _faces = box_geometry(prepared.shape, prepared.spacing)
        mesh.from_pydata(verts, box_edges(), [])
        mesh.update()
        if storage_mode == "EMBEDDED":
            storage.embed(mesh, prepared.data)
        obj = bpy.data.objects.new(prepared.name, mesh)
        obj.display_type = "WIRE"
        obj.location = context.scene.cursor.location
        obj.scale = (scale, scale, scale)
        _fill_settings(obj, prepared, storage_mode)
        obj.cvr.render_with_scene = bool(getattr(context.scene.cvr, "layer_with_scene", False))
        if storage_mode == "SIDECAR":
            obj.cvr.sidecar_path = sidecar_path
        collection = context.collection or context.scene.collection
        collection.objects.link(obj)
    except BaseException:
        remove_volume_object(obj, mesh)
        raise
    return obj


def remove_volume_object(obj: bpy.types.Object | None, mesh: bpy.types.Mesh | None) -> None:
    """Delete an object created by :func:`create_volume_object` and its mesh (no orphans)."""
    if obj is not None:
        bpy.data.objects.remove(obj, do_unlink=True)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)
