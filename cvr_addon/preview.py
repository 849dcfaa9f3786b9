"""``bpy.ops.cvr.build_preview``: a low-resolution viewport preview without decoding.

Box means of the volume, ``cells^3`` per subcube (:func:`cvr_addon.preview_grid.mean_grid`:
from the subcubes' coefficients by three small matrix products, without the inverse
transform; one cell per subcube, its DC coefficient, for volumes too large for
finer cells), go through the object's transfer function and k
(:func:`cvr_addon.preview_grid.proxy_grids`) and become

* a Blender Volume object through the OpenVDB bindings bundled with Blender (one voxel
  per cell, placed to fill the CVR box) with grids ``density`` (what Solid shading
  draws: the extinction, or ``k D`` for X-ray), ``absorption`` and ``emission`` (RGB) and
  the material ``CVR Preview`` built from the last two (Material Preview and Rendered
  shading), or
* where ``openvdb`` cannot be imported, a point cloud: a mesh of the cell
  centres with a ``density`` attribute (the transfer function's display value over its
  peak) and a ``cvr_color`` attribute (:func:`~.preview_grid.point_colours`), and a
  Geometry Nodes modifier turning it into points whose radius follows the density, with
  the material ``CVR Preview Points`` showing the colour (Material Preview and Rendered
  shading).

Changing the transfer function or k of the CVR object updates its preview
(:func:`refresh_previews`, called from those properties' update): the coarse density is
cached, so only the transfer function is evaluated again and a new small ``.vdb`` written.
Edits inside a colour ramp (its stops, colours, interpolation) fire no property update
of the object: :func:`follow_ramps`, run after each depsgraph update that changed a
texture, compares the recorded :func:`ramp_fingerprint` of the previews whose ramp it is
with the ramp's and refreshes those that differ.

The preview is a child of the CVR object (it follows its transform), is not
rendered by the scene (``hide_render``), is flagged ``cvr.is_preview`` and is
never a CVR volume itself, so the CVR render leaves it out.  Building it again
replaces the previous one.  The ``.vdb`` file is written beside the saved
.blend (``//<name>_preview.vdb``, then ``<name>_preview.<n>.vdb`` for each update, the
previous one deleted: Blender caches a file it has read by its path) or in Blender's
temporary folder.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty

from . import storage
from ._core import core_module
from .preview_grid import (
    cell_centres_local,
    cell_voxels,
    mean_grid,
    point_colours,
    preview_transform,
    proxy_grids,
    vdb_array,
)
from .transfer_ramp import transfer_function

__all__ = [
    "CVR_OT_build_preview",
    "openvdb_module",
    "previews_of",
    "remove_previews",
    "build_preview",
    "refresh_previews",
    "coarse_density",
    "ramp_fingerprint",
    "follow_ramps",
    "POINTS_GROUP",
    "POINTS_MATERIAL",
]

POINTS_GROUP = "CVR Preview Points"
#: Material of a point-cloud preview (the ``cvr_color`` point attribute).
POINTS_MATERIAL = "CVR Preview Points"
#: Point attribute holding the transfer function's colour of each cell.
COLOR_ATTRIBUTE = "cvr_color"
#: ID property of a preview object: the :func:`ramp_fingerprint` it was built with.
RAMP_KEY = "cvr_ramp"
#: Subcubes below this normalised mean are left out of the point-cloud fallback.
POINT_THRESHOLD = 0.02


def openvdb_module():
    """Blender's bundled ``openvdb`` module, or None where it cannot be imported."""
    try:
        return importlib.import_module("openvdb")
    except ImportError:
        pass
    site = os.path.join(
        bpy.utils.resource_path("LOCAL"),
        "python",
        "lib",
        f"python{sys.version_info.major}.{sys.version_info.minor}",
        "site-packages",
    )
    if not os.path.isdir(site):
        return None
    if site not in sys.path:
        sys.path.append(site)
    try:
        return importlib.import_module("openvdb")
    except ImportError:
        return None


def previews_of(obj: bpy.types.Object) -> list[bpy.types.Object]:
    """The preview objects of a CVR object."""
    return [c for c in obj.children if c.cvr.is_preview]


def remove_previews(obj: bpy.types.Object) -> None:
    """Delete the previews of ``obj`` and their data."""
    for child in previews_of(obj):
        data = child.data
        bpy.data.objects.remove(child, do_unlink=True)
        if data is not None and data.users == 0:
            for coll in (bpy.data.volumes, bpy.data.meshes):
                if data.name in coll and coll[data.name] == data:
                    coll.remove(data)
                    break


#: Coarse density grids kept by :func:`coarse_density` (a transfer-function change reuses them).
_grid_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
GRID_CACHE_SIZE = 4
#: Material of a Volume preview (emission and absorption from its grids).
MATERIAL_NAME = "CVR Preview"


def coarse_density(obj: bpy.types.Object, cv=None) -> np.ndarray:
    """The normalised box-mean grid of ``obj`` (:func:`~.preview_grid.mean_grid`), cached
    by the stored bytes' key, so changing the transfer function decodes nothing."""
    key = storage.payload_key(obj)
    grid = _grid_cache.get(key)
    if grid is None:
        grid = mean_grid(cv if cv is not None else storage.load_compressed_cached(obj))
        _grid_cache[key] = grid
        while len(_grid_cache) > GRID_CACHE_SIZE:
            _grid_cache.popitem(last=False)
    _grid_cache.move_to_end(key)
    return grid


def _vdb_path(name: str, generation: int) -> tuple[Path, str]:
    # A new name for each update: Blender keeps a .vdb file it has read cached by path.
    safe = bpy.path.clean_name(name) or "volume"
    file = f"{safe}_preview.vdb" if generation == 0 else f"{safe}_preview.{generation}.vdb"
    if bpy.data.filepath:
        return Path(bpy.path.abspath("//")) / file, f"//{file}"
    folder = Path(bpy.app.tempdir or os.path.join(os.path.expanduser("~"), ".cache"))
    return folder / file, str(folder / file)


def _proxy(obj: bpy.types.Object, grid: np.ndarray) -> dict[str, np.ndarray]:
    """The transfer function and k of ``obj`` applied to ``grid`` (per object-local unit)."""
    voxel = float(np.mean([float(v) for v in obj.cvr.spacing]))
    return proxy_grids(grid, transfer_function(obj), voxel)


def _write_vdb(vdb, obj, grids: dict[str, np.ndarray], generation: int) -> tuple[Path, str]:
    shape = tuple(int(v) for v in obj.cvr.shape)
    cell = cell_voxels(obj.cvr.block, grids["absorption"].shape, shape)
    m = preview_transform(shape, obj.cvr.spacing, cell)
    out = []
    for name in ("density", "absorption", "emission"):
        g = vdb.Vec3SGrid() if grids[name].ndim == 4 else vdb.FloatGrid()
        g.copyFromArray(vdb_array(grids[name]))
        g.name = name
        # OpenVDB matrices are row-vector (translation in the last row): transpose ours.
        g.transform = vdb.createLinearTransform(m.T.tolist())
        out.append(g)
    path, rel = _vdb_path(obj.name, generation)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        vdb.write(str(tmp), grids=out)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path, rel


def _node_material(name: str, build: Callable) -> bpy.types.Material:
    """The material ``name``; made when missing, its node tree emptied but for a Material
    Output and handed to ``build(nodes, links, output)``."""
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    for n in list(nodes):
        nodes.remove(n)
    build(nodes, links, nodes.new("ShaderNodeOutputMaterial"))
    return mat


def _proxy_material() -> bpy.types.Material:
    """Absorption from grid ``absorption`` plus emission from grid ``emission`` (EEVEE and
    Cycles read them in material preview and rendered shading)."""

    def build(nodes, links, out) -> None:
        absorb_attr = nodes.new("ShaderNodeAttribute")
        emit_attr = nodes.new("ShaderNodeAttribute")
        absorb_attr.attribute_name, emit_attr.attribute_name = "absorption", "emission"
        absorb = nodes.new("ShaderNodeVolumeAbsorption")
        absorb.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        links.new(absorb_attr.outputs["Fac"], absorb.inputs["Density"])
        emit = nodes.new("ShaderNodeEmission")
        emit.inputs["Strength"].default_value = 1.0
        links.new(emit_attr.outputs["Vector"], emit.inputs["Color"])
        add = nodes.new("ShaderNodeAddShader")
        links.new(absorb.outputs[0], add.inputs[0])
        links.new(emit.outputs[0], add.inputs[1])
        links.new(add.outputs[0], out.inputs["Volume"])

    return _node_material(MATERIAL_NAME, build)


def _load_grids(vol: bpy.types.Volume) -> None:
    """Load the grids; make ``density`` the active one (what Solid shading draws)."""
    vol.grids.load()
    names = [g.name for g in vol.grids]
    if "density" in names:
        vol.grids.active_index = names.index("density")


def _volume_data(vdb, obj, cv) -> bpy.types.Volume:
    _path, rel = _write_vdb(vdb, obj, _proxy(obj, coarse_density(obj, cv)), 0)
    vol = bpy.data.volumes.new(f"{obj.name} Preview")
    vol.filepath = rel
    _load_grids(vol)
    vol.materials.append(_proxy_material())
    vol["cvr_generation"] = 0
    return vol


def refresh_previews(obj: bpy.types.Object) -> int:
    """Apply ``obj``'s current transfer function and k to its previews; returns how many.

    A Volume preview gets new grids from the cached coarse density (a new ``.vdb`` file;
    the previous one is deleted); a point-cloud preview is rebuilt.
    """
    kids = previews_of(obj) if obj.cvr.is_cvr else []
    for child in kids:
        if child.type != "VOLUME":
            build_preview(obj, use_openvdb=False)
            continue
        child[RAMP_KEY] = ramp_fingerprint(obj)
        vdb = openvdb_module()
        if vdb is None:
            raise core_module("errors").CvrInputError("Blender's openvdb module is missing")
        vol = child.data
        old = Path(bpy.path.abspath(vol.filepath))
        generation = int(vol.get("cvr_generation", 0)) + 1
        _path, rel = _write_vdb(vdb, obj, _proxy(obj, coarse_density(obj)), generation)
        vol.filepath = rel
        vol["cvr_generation"] = generation
        _load_grids(vol)
        if old != _path and old.suffix == ".vdb" and "_preview" in old.name:
            old.unlink(missing_ok=True)  # the file this function or build_preview wrote
    return len(kids)


def ramp_fingerprint(obj: bpy.types.Object) -> str:
    """What of ``obj``'s colour ramp the preview depends on, as a string ("" unless the
    transfer function is the Colour Ramp): its texture, modes and every stop."""
    s = obj.cvr
    tex = s.ramp
    if s.transfer_function != "TABLE" or tex is None or tex.color_ramp is None:
        return ""
    ramp = tex.color_ramp
    stops = [(round(e.position, 6), tuple(round(c, 6) for c in e.color)) for e in ramp.elements]
    modes = (ramp.interpolation, ramp.color_mode, ramp.hue_interpolation)
    return repr((tex.name, tex.use_color_ramp, modes, stops))


_following = {"busy": False}


def follow_ramps(textures: set[str]) -> int:
    """Refresh the previews whose colour ramp, one of the textures named ``textures`` (those
    a depsgraph update changed: a ramp's stops are edited without any update of the
    object's properties), differs from the one they were made with; returns how many CVR
    objects were refreshed."""
    if _following["busy"] or not textures:
        return 0  # (the refresh's own depsgraph updates)
    errors = core_module("errors")
    done = 0
    _following["busy"] = True
    try:
        users = [o for o in bpy.data.objects if o.cvr.is_cvr and o.cvr.ramp is not None]
        for obj in [o for o in users if o.cvr.ramp.name in textures]:
            kids = previews_of(obj)
            now = ramp_fingerprint(obj) if kids else ""
            if not kids or all(k.get(RAMP_KEY, "") == now for k in kids):
                continue
            try:
                refresh_previews(obj)
            except (errors.CvrError, OSError, RuntimeError) as e:
                for k in previews_of(obj):
                    k[RAMP_KEY] = now  # one line per change, not one per update
                print(f"CVR: cannot update the preview of '{obj.name}': {e}", file=sys.stderr)
            done += 1
    finally:
        _following["busy"] = False
    return done


def _points_material() -> bpy.types.Material:
    """Emission coloured by the ``cvr_color`` point attribute."""

    def build(nodes, links, out) -> None:
        attr = nodes.new("ShaderNodeAttribute")
        attr.attribute_type, attr.attribute_name = "GEOMETRY", COLOR_ATTRIBUTE
        emit = nodes.new("ShaderNodeEmission")
        emit.inputs["Strength"].default_value = 1.0
        links.new(attr.outputs["Color"], emit.inputs["Color"])
        links.new(emit.outputs[0], out.inputs["Surface"])

    return _node_material(POINTS_MATERIAL, build)


def _points_group() -> bpy.types.NodeTree:
    group = bpy.data.node_groups.get(POINTS_GROUP)
    if group is not None and group.bl_idname == "GeometryNodeTree":
        if any(n.bl_idname == "GeometryNodeSetMaterial" for n in group.nodes):
            return group
        bpy.data.node_groups.remove(group)  # a group without the material: make it again
    group = bpy.data.node_groups.new(POINTS_GROUP, "GeometryNodeTree")
    iface = group.interface
    iface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    iface.new_socket("Cell Size", in_out="INPUT", socket_type="NodeSocketFloat")
    iface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    gin = nodes.new("NodeGroupInput")
    gout = nodes.new("NodeGroupOutput")
    attr = nodes.new("GeometryNodeInputNamedAttribute")
    attr.data_type = "FLOAT"
    attr.inputs["Name"].default_value = "density"
    mul = nodes.new("ShaderNodeMath")
    mul.operation = "MULTIPLY"
    to_points = nodes.new("GeometryNodeMeshToPoints")
    material = nodes.new("GeometryNodeSetMaterial")
    material.inputs["Material"].default_value = _points_material()
    links.new(attr.outputs["Attribute"], mul.inputs[0])
    links.new(gin.outputs["Cell Size"], mul.inputs[1])
    links.new(gin.outputs["Geometry"], to_points.inputs["Mesh"])
    links.new(mul.outputs[0], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], material.inputs["Geometry"])
    links.new(material.outputs["Geometry"], gout.inputs["Geometry"])
    return group


def _points_data(obj, cv, grid: np.ndarray) -> tuple[bpy.types.Mesh, float]:
    cell = cell_voxels(cv.settings.block, grid.shape, cv.shape)
    centres = cell_centres_local(grid.shape, cv.shape, cv.spacing, cell)
    shown = _proxy(obj, grid)["density"]
    peak = float(shown.max())
    shown = shown / peak if peak > 0 else shown  # the transfer function's display, in [0, 1]
    keep = shown > POINT_THRESHOLD
    pts = centres[keep]
    mesh = bpy.data.meshes.new(f"{obj.name} Preview")
    mesh.vertices.add(len(pts))
    mesh.vertices.foreach_set("co", pts.astype(np.float32).ravel())
    attr = mesh.attributes.new("density", "FLOAT", "POINT")
    attr.data.foreach_set("value", shown[keep].astype(np.float32))
    rgb = point_colours(grid, transfer_function(obj))[keep]
    rgba = np.concatenate([rgb, np.ones((len(rgb), 1), np.float32)], axis=1)
    colour = mesh.attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    colour.data.foreach_set("color", rgba.ravel())
    mesh.update()
    # half the widest cell side: on anisotropic voxels the points touch along every axis
    return mesh, float(cell * max(cv.spacing)) / 2.0


def build_preview(obj: bpy.types.Object, use_openvdb: bool = True) -> bpy.types.Object:
    """Build (or rebuild) the preview of CVR object ``obj``; returns the preview object."""
    errors = core_module("errors")
    if not obj.cvr.is_cvr:
        raise errors.CvrInputError(f"'{obj.name}' is not a compressed volume")
    cv = storage.load_compressed_cached(obj)
    vdb = openvdb_module() if use_openvdb else None
    cell = 0.0
    data = _volume_data(vdb, obj, cv) if vdb is not None else None
    if data is None:
        data, cell = _points_data(obj, cv, coarse_density(obj, cv))
    remove_previews(obj)
    child = bpy.data.objects.new(f"{obj.name} Preview", data)
    try:
        child.cvr.is_preview = True
        child[RAMP_KEY] = ramp_fingerprint(obj)
        child.parent = obj
        child.hide_render = True
        child.hide_select = True
        if vdb is None:
            mod = child.modifiers.new("CVR Preview Points", "NODES")
            group = _points_group()
            mod.node_group = group
            for item in group.interface.items_tree:
                if getattr(item, "in_out", None) == "INPUT" and item.name == "Cell Size":
                    mod[item.identifier] = cell
        for coll in obj.users_collection:
            coll.objects.link(child)
        if not child.users_collection:
            bpy.context.scene.collection.objects.link(child)
    except BaseException:
        bpy.data.objects.remove(child, do_unlink=True)
        raise
    return child


class CVR_OT_build_preview(bpy.types.Operator):
    """Show a low-resolution preview of the active compressed volume in the viewport,
    from its subcube means (no decoding)"""

    bl_idname = "cvr.build_preview"
    bl_label = "Build Viewport Preview"
    bl_options = {"REGISTER", "UNDO"}

    use_openvdb: BoolProperty(
        name="OpenVDB Volume",
        description="Make a Volume object (off: a point cloud of the subcube means)",
        default=True,
    )

    def execute(self, context: bpy.types.Context) -> set[str]:
        errors = core_module("errors")
        obj = context.active_object
        if obj is None or not obj.cvr.is_cvr:
            self.report({"ERROR"}, "Cannot build a preview: the active object is not a volume")
            return {"CANCELLED"}
        try:
            child = build_preview(obj, self.use_openvdb)
        except (errors.CvrError, OSError, MemoryError, RuntimeError) as e:
            self.report({"ERROR"}, f"Cannot build a preview of '{obj.name}': {e}")
            return {"CANCELLED"}
        kind = "volume" if child.type == "VOLUME" else "point cloud"
        self.report({"INFO"}, f"Preview of '{obj.name}': {kind} '{child.name}'")
        return {"FINISHED"}
