"""Panels: Properties > Object > "Compressed Volume" (CVR objects only) and
Properties > Render > "CVR Volume Layer" (scene-wide output and compositing).

Drawing never raises: a missing sidecar file is a message in the panel.
"""

from __future__ import annotations

import os

import bpy

from .formats import volume_name

__all__ = [
    "CVR_PT_compressed_volume",
    "CVR_PT_volume_layer",
    "format_bytes",
    "sidecar_problem",
    "draw_layer",
]


def format_bytes(n: float) -> str:
    """Human-readable byte count: ``1536`` -> ``"1.5 KiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024.0 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} TiB"


def sidecar_problem(obj: bpy.types.Object) -> str:
    """Why ``obj``'s sidecar cannot be read, or ``""`` when it is fine (or embedded)."""
    s = obj.cvr
    if s.storage != "SIDECAR":
        return ""
    if not s.sidecar_path:
        return "No sidecar file is named"
    path = bpy.path.abspath(s.sidecar_path, library=obj.library)
    if not os.path.isfile(path):
        return f"Sidecar file not found: {path}"
    return ""


def draw_layer(layout: bpy.types.UILayout, scene: bpy.types.Scene, settings: bool = True) -> None:
    """The Render / Setup Compositing buttons, after the scene-wide settings if ``settings``."""
    sc = scene.cvr
    if settings:
        col = layout.column()
        col.prop(sc, "output_path")
        col.prop(sc, "write_png")
        col.prop(sc, "resample_magnified")
        col.prop(sc, "compositing_mode")
        col.prop(sc, "layer_with_scene")
    row = layout.row(align=True)
    op = row.operator("cvr.render", text="Render", icon="RENDER_STILL")
    op.filepath = sc.output_path
    op.write_png = sc.write_png
    op = row.operator("cvr.setup_compositing", text="Setup Compositing", icon="NODE_COMPOSITING")
    op.mode = sc.compositing_mode
    if scene.camera is None:
        layout.label(text="The scene has no camera", icon="ERROR")
    if sc.last_error:
        box = layout.box()
        box.label(text="Last render with the scene:", icon="ERROR")
        box.label(text=sc.last_error)


class CVR_PT_compressed_volume(bpy.types.Panel):
    """Settings and information of a compressed volume."""

    bl_idname = "CVR_PT_compressed_volume"
    bl_label = "Compressed Volume"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        obj = context.object
        return obj is not None and obj.cvr.is_cvr

    def draw(self, context: bpy.types.Context) -> None:
        obj = context.object
        s = obj.cvr
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False

        problem = sidecar_problem(obj)
        if problem:
            box = layout.box()
            box.label(text=problem, icon="ERROR")
            box.label(text="Point Sidecar at the .cvr file, or import the volume again")

        col = layout.column()
        col.prop(s, "method")
        col.prop(s, "transfer_function")
        if s.transfer_function == "TABLE":
            col.prop(s, "ramp")
            if s.ramp is not None and s.ramp.use_color_ramp:
                layout.template_color_ramp(s.ramp, "color_ramp", expand=True)
        col = layout.column()
        col.prop(s, "k")
        col.prop(s, "quality")
        col.prop(s, "render_with_scene")

        box = layout.box()
        info = box.column(align=True)
        info.label(text=f"Source: {volume_name(s.source_path) if s.source_path else '-'}")
        info.label(text="Shape: {} x {} x {} (z, y, x)".format(*s.shape))
        info.label(text="Spacing: {:.4g} x {:.4g} x {:.4g}".format(*s.spacing))
        info.label(text=f"Block: {s.block}")
        ratio = s.raw_bytes / s.compressed_bytes if s.compressed_bytes else 0.0
        if s.storage == "SIDECAR":
            info.label(text=f"Size on disk: {format_bytes(s.compressed_bytes)}")
        else:  # the bytes are inside the .blend file, not a file of their own
            info.label(text=f"Compressed: {format_bytes(s.compressed_bytes)} inside the .blend")
        info.label(text=f"Original: {format_bytes(s.raw_bytes)} (ratio {ratio:.1f}:1)")
        info.label(text=f"PSNR: {s.psnr:.1f} dB" if s.psnr > 0 else "PSNR: lossless")
        row = box.row()
        row.enabled = False
        row.prop(s, "storage")
        if s.storage == "SIDECAR":
            box.prop(s, "sidecar_path")

        row = layout.row(align=True)
        row.operator("cvr.build_preview", text="Viewport Preview", icon="VOLUME_DATA")
        draw_layer(layout, context.scene, settings=False)


class CVR_PT_volume_layer(bpy.types.Panel):
    """Output and compositing of the CVR volume layer."""

    bl_idname = "CVR_PT_volume_layer"
    bl_label = "CVR Volume Layer"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        draw_layer(layout, context.scene)
