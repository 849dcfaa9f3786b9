"""Per-object CVR settings, registered as ``bpy.types.Object.cvr``."""

from __future__ import annotations

import sys

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    IntVectorProperty,
    PointerProperty,
    StringProperty,
)

from ._core import core_module
from .layers import quality_items
from .outputs import DEFAULT_EXR

__all__ = [
    "CVRObjectSettings",
    "CVRSceneSettings",
    "STORAGE_ITEMS",
    "COMPOSITING_ITEMS",
    "path_options",
]


def path_options() -> set[str]:
    """Options of a FILE_PATH property that may hold a ``//`` (blend-relative) path.

    Newer Blender versions (5.0 does) warn about a ``//`` value unless the
    property declares ``PATH_SUPPORTS_BLEND_RELATIVE``; older ones (4.2) do not
    know that option, so it is added only where Blender has it.
    """
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties.keys():
        return {"PATH_SUPPORTS_BLEND_RELATIVE"}
    return set()


STORAGE_ITEMS = [
    (
        "EMBEDDED",
        "Embedded",
        "Keep the compressed volume inside the .blend file (on the object's mesh data)",
    ),
    (
        "SIDECAR",
        "Sidecar File",
        "Keep the compressed volume in a .cvr file next to the .blend file",
    ),
]

TRANSFER_ITEMS = [
    ("XRAY", "X-Ray", "Line integral of the values (the paper's Fourier projection)"),
    ("EXPONENTIAL", "Exponential", "Exponential attenuation of the line integral, scaled by k"),
    ("LINEAR", "Linear", "Line integral scaled linearly by k"),
    ("TABLE", "Colour Ramp", "Colour and opacity from a colour ramp (alpha = opacity per voxel)"),
]

# the core's presets and their descriptions (core.render.pipeline.QUALITY_PRESETS)
QUALITY_ITEMS = quality_items()

METHOD_ITEMS = [
    ("FOURIER", "Fourier Projection", "Render projections by slicing the 3-D spectrum"),
    ("RAYCAST", "Ray Casting", "Render by marching rays through the decoded volume"),
]


def _transfer_update(self, context: bpy.types.Context) -> None:
    # A colour ramp is created the first time the transfer function becomes TABLE,
    # so the panel can show Blender's own ColorRamp widget right away.
    if self.transfer_function == "TABLE" and self.ramp is None:
        from .transfer_ramp import new_ramp_texture

        self.ramp = new_ramp_texture(self.id_data.name)
    _preview_update(self, context)


def _preview_update(self, context: bpy.types.Context) -> None:
    """The viewport preview follows the transfer function, its ramp and k."""
    obj = self.id_data
    if not isinstance(obj, bpy.types.Object) or not self.is_cvr:
        return
    from . import preview

    if not preview.previews_of(obj):
        return
    try:
        preview.refresh_previews(obj)
    except (core_module("errors").CvrError, OSError, RuntimeError) as e:
        # An update callback cannot report: one line on the console, the old preview stays.
        print(f"CVR: cannot update the preview of '{obj.name}': {e}", file=sys.stderr)


def _ramp_poll(self, texture: bpy.types.Texture) -> bool:
    return texture.use_color_ramp


class CVRObjectSettings(bpy.types.PropertyGroup):
    """Settings and read-only information of one compressed-volume object."""

    is_cvr: BoolProperty(
        name="Compressed Volume",
        description="This object is a CVR compressed volume",
        default=False,
    )
    source_path: StringProperty(
        name="Source",
        description="File the volume was imported from",
        subtype="FILE_PATH",
        options=path_options(),
    )
    storage: EnumProperty(
        name="Storage",
        description="Where the compressed bytes are kept",
        items=STORAGE_ITEMS,
        default="EMBEDDED",
    )
    sidecar_path: StringProperty(
        name="Sidecar",
        description="The .cvr file holding the compressed volume ('//' = the .blend's folder)",
        subtype="FILE_PATH",
        options=path_options(),
    )
    transfer_function: EnumProperty(
        name="Transfer Function",
        description="How integrated values become image intensities",
        items=TRANSFER_ITEMS,
        default="XRAY",
        update=_transfer_update,
    )
    ramp: PointerProperty(
        name="Colour Ramp",
        description="Texture holding the colour ramp of the Colour Ramp transfer function",
        type=bpy.types.Texture,
        poll=_ramp_poll,
        update=_preview_update,
    )
    k: FloatProperty(
        name="k",
        description="Scale of the transfer function",
        default=1.0,
        min=0.0,
        soft_max=10.0,
        update=_preview_update,
    )
    quality: EnumProperty(
        name="Quality",
        description="Speed / quality trade-off of rendering",
        items=QUALITY_ITEMS,
        default="BALANCED",
    )
    method: EnumProperty(
        name="Method",
        description="Rendering method",
        items=METHOD_ITEMS,
        default="FOURIER",
    )
    render_with_scene: BoolProperty(
        name="Render with Scene",
        description="Render this volume into the CVR layer before every scene render "
        "(F12 and animations), to be composited (see Setup Compositing); the object's "
        "Disable in Renders (camera icon) leaves it out",
        default=False,
    )
    is_preview: BoolProperty(
        name="CVR Preview",
        description="This object is the low-resolution viewport preview of its parent volume",
        default=False,
    )
    # Information written by the importer.  Byte counts are floats because a
    # Blender IntProperty is 32-bit and volumes can exceed 2 GiB.
    compressed_bytes: FloatProperty(
        name="Compressed Size",
        description="Size of the compressed volume in bytes",
        default=0.0,
        min=0.0,
    )
    raw_bytes: FloatProperty(
        name="Original Size",
        description="Size of the voxels in their source data type, in bytes",
        default=0.0,
        min=0.0,
    )
    psnr: FloatProperty(
        name="PSNR",
        description="Peak signal-to-noise ratio of the compressed volume (dB)",
        default=0.0,
    )
    block: IntProperty(
        name="Block",
        description="Edge length of the coding subcubes (voxels)",
        default=0,
        min=0,
    )
    shape: IntVectorProperty(
        name="Shape",
        description="Array shape of the volume (axis 0, 1, 2 = local z, y, x)",
        size=3,
        default=(0, 0, 0),
        min=0,
    )
    spacing: FloatVectorProperty(
        name="Spacing",
        description="Voxel spacing along array axes 0, 1, 2 (local z, y, x)",
        size=3,
        default=(1.0, 1.0, 1.0),
        min=0.0,
    )


COMPOSITING_ITEMS = [
    ("ALPHA_OVER", "Alpha Over", "The volume layer over the rendered scene"),
    ("Z_COMBINE", "Z Combine", "Volume and scene combined by depth (Z pass)"),
]


class CVRSceneSettings(bpy.types.PropertyGroup):
    """Scene-wide settings of the CVR volume layer, registered as ``bpy.types.Scene.cvr``."""

    output_path: StringProperty(
        name="Output",
        description="OpenEXR file of the volume layer ('//' = the .blend's folder, or the "
        "temporary folder while the file is unsaved; '#' = frame number)",
        subtype="FILE_PATH",
        default=DEFAULT_EXR,
        options=path_options(),
    )
    write_png: BoolProperty(
        name="PNG Preview",
        description="Also write an 8-bit PNG preview beside the OpenEXR file",
        default=False,
    )
    resample_magnified: BoolProperty(
        name="Resample Magnified Views",
        description="Where the camera magnifies a volume (pixels narrower than a voxel), "
        "render it with one-voxel pixels and resample the image (ray casting, the High "
        "quality and a camera inside or next to the volume; Fast and Balanced Fourier "
        "renders keep their base plane at the voxels themselves)",
        default=True,
    )
    compositing_mode: EnumProperty(
        name="Compositing",
        description="How Setup Compositing combines the volume layer with the scene",
        items=COMPOSITING_ITEMS,
        default="ALPHA_OVER",
    )
    layer_with_scene: BoolProperty(
        name="Layer Follows Scene",
        description="Every scene render (F12, animations) renders the volume layer from the "
        "volumes that render shows, and an empty layer when it shows none (turned on by "
        "Setup Compositing)",
        default=False,
    )
    last_error: StringProperty(
        name="Last Error",
        description="Why the volume layer could not be rendered with the scene last time, "
        "or what was left out of it",
        default="",
    )
