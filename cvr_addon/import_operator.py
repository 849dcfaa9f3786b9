"""File > Import > Compressed Volume, and drag-and-drop of volume files into the 3D viewport."""

from __future__ import annotations

import os
from pathlib import Path

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    IntVectorProperty,
    StringProperty,
)
from bpy_extras.io_utils import ImportHelper

from . import pipeline, storage
from ._core import core_module
from .formats import (
    UNIT_ITEMS,
    file_handler_extensions,
    filter_glob,
    is_cvr_path,
    is_raw_path,
    unit_scale,
)
from .properties import STORAGE_ITEMS
from .volume_object import create_volume_object, remove_volume_object

__all__ = ["CVR_OT_import_volume", "CVR_FH_import_volume", "menu_func_import"]

# the codec's ranges and defaults (cvr_addon.pipeline.encode_limits)
LIMITS = pipeline.ENCODE_LIMITS

MENU_LABEL = "Compressed Volume (.cvr, .nrrd, .nii, .mrc, .tif, .npy, raw)"

RATE_ITEMS = [
    ("PSNR", "PSNR Target", "Search the quantization step that reaches a PSNR"),
    ("BITS", "Bits", "The paper's c: each subcube's step is its AC range / 2^c"),
]
DTYPE_ITEMS = [
    (d, d, f"{d} voxels")
    for d in ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float32", "float64")
]
ENDIAN_ITEMS = [
    ("little", "Little Endian", "Least significant byte first (x86, ARM)"),
    ("big", "Big Endian", "Most significant byte first"),
]


class CVR_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Import a volume file, compress it and add it as a CVR object"""

    bl_idname = "cvr.import_volume"
    bl_label = "Import Compressed Volume"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default=filter_glob(), options={"HIDDEN"})
    files: CollectionProperty(
        type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"}
    )
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})

    block: IntProperty(
        name="Block",
        description="Edge length n of the coding subcubes, in voxels",
        default=LIMITS.block_default,
        min=LIMITS.block_min,
        max=LIMITS.block_max,
    )
    rate_mode: EnumProperty(name="Rate", items=RATE_ITEMS, default="PSNR")
    psnr: FloatProperty(
        name="PSNR Target",
        description="Quality of the compressed volume (peak = value range), in dB",
        default=LIMITS.psnr_default,
        min=LIMITS.psnr_min,
        max=LIMITS.psnr_max,
        unit="NONE",
    )
    bits: IntProperty(
        name="Bits",
        description="The paper's c: quantization step = subcube AC range / 2^c",
        default=LIMITS.bits_default,
        min=LIMITS.bits_min,
        max=LIMITS.bits_max,
    )
    auto_pad: BoolProperty(
        name="Automatic Padding",
        description="Zero padding of half the block size when rendering",
        default=True,
    )
    pad: IntProperty(
        name="Padding",
        description="Zero padding Z applied around each subcube when rendering",
        default=LIMITS.block_default // 2,
        min=0,
        max=LIMITS.pad_max,
    )
    raw_shape: IntVectorProperty(
        name="Raw Shape",
        description="Headerless files: number of voxels along array axes 0, 1, 2 "
        "(slowest first; they become local z, y, x)",
        size=3,
        default=(1, 1, 1),
        min=1,
    )
    raw_dtype: EnumProperty(
        name="Raw Type", description="Headerless files: voxel type", items=DTYPE_ITEMS
    )
    raw_endian: EnumProperty(
        name="Byte Order", description="Headerless files: byte order", items=ENDIAN_ITEMS
    )
    raw_offset: IntProperty(
        name="Header Bytes",
        description="Headerless files: bytes to skip before the first voxel (a foreign header)",
        default=0,
        min=0,
    )
    storage: EnumProperty(name="Storage", items=STORAGE_ITEMS, default="EMBEDDED")
    unit: EnumProperty(
        name="Spacing Unit",
        description="What one unit of the file's voxel spacing is in the scene (the "
        "object's scale; the scene's Unit Scale is taken into account)",
        items=UNIT_ITEMS,
        default="AUTO",
    )

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column(heading="Encoding")
        col.active = not is_cvr_path(self.filepath)
        col.prop(self, "block")
        col.prop(self, "rate_mode")
        col.prop(self, "psnr" if self.rate_mode == "PSNR" else "bits")
        col.prop(self, "auto_pad")
        sub = col.column()
        sub.active = not self.auto_pad
        sub.prop(self, "pad")
        col = layout.column(heading="Raw Files")
        col.active = is_raw_path(self.filepath)
        col.prop(self, "raw_shape")
        col.prop(self, "raw_dtype")
        col.prop(self, "raw_endian")
        col.prop(self, "raw_offset")
        layout.prop(self, "unit")
        layout.prop(self, "storage")

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if self.properties.is_property_set("filepath"):
            # Dropped onto the viewport: ask for the settings, not for a file.
            return self.invoke_popup(context)
        return super().invoke(context, event)

    def _paths(self) -> list[str]:
        names = [f.name for f in self.files if f.name]
        if names:
            folder = self.directory or os.path.dirname(self.filepath)
            return [os.path.join(folder, n) for n in names]
        return [self.filepath]

    def _request(self, path: str) -> pipeline.ImportRequest:
        return pipeline.ImportRequest(
            path=bpy.path.abspath(path),
            block=self.block,
            rate_mode=self.rate_mode,
            psnr=self.psnr,
            bits=self.bits,
            pad=None if self.auto_pad else self.pad,
            raw_shape=tuple(self.raw_shape),
            raw_dtype=self.raw_dtype,
            raw_endian=self.raw_endian,
            raw_offset=self.raw_offset,
        )

    def execute(self, context: bpy.types.Context) -> set[str]:
        errors = core_module("errors")
        wm = context.window_manager
        paths = self._paths()
        created: list[tuple[bpy.types.Object, bpy.types.Mesh]] = []
        written: list[Path] = []
        lines: list[str] = []
        path = paths[0]
        wm.progress_begin(0, 1000)
        try:
            for i, path in enumerate(paths):

                def progress(fraction: float, _message: str, i: int = i) -> None:
                    wm.progress_update(int(1000 * (i + fraction) / len(paths)))

                prepared = pipeline.prepare(self._request(path), progress=progress)
                sidecar = ""
                if self.storage == "SIDECAR":
                    sidecar = self._sidecar_for(prepared, written)
                scale = unit_scale(self.unit, path, context.scene.unit_settings.scale_length)
                obj = create_volume_object(context, prepared, self.storage, sidecar, scale)
                created.append((obj, obj.data))
                lines.append(pipeline.summary(prepared))
        except (errors.CvrError, OSError, MemoryError, ImportError) as e:
            self._roll_back(created, written)
            self.report({"ERROR"}, f"Cannot import {os.path.basename(path)}: {_message(e)}")
            return {"CANCELLED"}
        except BaseException:
            self._roll_back(created, written)
            raise
        finally:
            wm.progress_end()

        for obj in context.selected_objects:
            obj.select_set(False)
        for obj, _mesh in created:
            obj.select_set(True)
        context.view_layer.objects.active = created[-1][0]
        for line in lines:
            self.report({"INFO"}, line)
        return {"FINISHED"}

    @staticmethod
    def _sidecar_for(prepared: pipeline.PreparedVolume, written: list[Path]) -> str:
        """The ``sidecar_path`` to record; writes a new ``.cvr`` unless the input is one."""
        if not prepared.reencoded:
            # A .cvr input already is the sidecar: reference it where it is.
            if bpy.data.filepath:
                try:
                    return bpy.path.relpath(prepared.source_path)
                except ValueError:  # another drive (Windows): no relative path exists
                    pass
            return prepared.source_path
        target, rel = storage.new_sidecar_path(prepared.name)
        storage.write_sidecar(target, prepared.data)
        written.append(target)
        return rel

    @staticmethod
    def _roll_back(
        created: list[tuple[bpy.types.Object, bpy.types.Mesh]], written: list[Path]
    ) -> None:
        for obj, mesh in reversed(created):
            remove_volume_object(obj, mesh)
        for path in written:
            path.unlink(missing_ok=True)


def _message(e: BaseException) -> str:
    if isinstance(e, OSError):
        where = f": {e.filename}" if e.filename else ""
        return f"{e.strerror or e}{where}"
    if isinstance(e, MemoryError):
        return "not enough memory to import this volume"
    if isinstance(e, ImportError) and not isinstance(e, core_module("errors").CvrError):
        return f"the CVR extension is incomplete or damaged (reinstall it): {e}"
    return str(e)


class CVR_FH_import_volume(bpy.types.FileHandler):
    """Drop volume files onto the 3D viewport to import them."""

    bl_idname = "CVR_FH_import_volume"
    bl_label = "Compressed Volume"
    bl_import_operator = "cvr.import_volume"
    bl_file_extensions = file_handler_extensions()

    @classmethod
    def poll_drop(cls, context: bpy.types.Context) -> bool:
        return context.area is not None and context.area.type == "VIEW_3D"


def menu_func_import(self: bpy.types.Menu, context: bpy.types.Context) -> None:
    """File > Import entry."""
    self.layout.operator(CVR_OT_import_volume.bl_idname, text=MENU_LABEL)
