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
from .import_job import CANCELLED, FAILED, RUNNING, ImportJob
from .properties import STORAGE_ITEMS
from .volume_object import create_volume_object, remove_volume_object

__all__ = [
    "CVR_OT_import_volume",
    "CVR_FH_import_volume",
    "menu_func_import",
    "add_volume_objects",
    "AddVolumeError",
    "status_line",
]

# the codec's ranges and defaults (cvr_addon.pipeline.encode_limits)
LIMITS = pipeline.ENCODE_LIMITS

#: How often the background import's progress is polled, seconds.
POLL_SECONDS = 0.1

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
    run_in_background: BoolProperty(
        name="Run in Background",
        description="Read and encode in a worker thread with progress and Esc to cancel "
        "(set when the import starts from the interface; scripts run synchronously)",
        default=False,
        options={"HIDDEN", "SKIP_SAVE"},
    )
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
        self.run_in_background = True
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
        requests = [self._request(path) for path in self._paths()]
        if self.run_in_background and has_event_loop(context):
            # The job's own progress and Esc from here on; a redo runs synchronously.
            self.run_in_background = False
            return self._start_job(context, requests)
        return self._run_here(context, requests)

    def _run_here(
        self, context: bpy.types.Context, requests: list[pipeline.ImportRequest]
    ) -> set[str]:
        """Read, encode and add the objects in this call (scripts, background Blender)."""
        errors = core_module("errors")
        wm = context.window_manager
        wm.progress_begin(0, 1000)
        job = ImportJob(requests, on_progress=lambda f, _m: wm.progress_update(int(1000 * f)))
        try:
            job.run()
        except (errors.CvrError, OSError, MemoryError, ImportError) as e:
            self.report({"ERROR"}, _failure(job.current_path, e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        return self._finish(context, job.results)

    def _start_job(
        self, context: bpy.types.Context, requests: list[pipeline.ImportRequest]
    ) -> set[str]:
        """Start the read + encode in a worker thread; :meth:`modal` follows it."""
        wm = context.window_manager
        self._job = ImportJob(requests)
        self._job.start()
        self._timer = wm.event_timer_add(POLL_SECONDS, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1000)
        _show_status(context, status_line(self._job))
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            _show_status(context, status_line(job))
            return {"RUNNING_MODAL"}  # Esc is ours while the import runs
        if event.type != "TIMER":  # any timer's event: Blender's Event does not say whose
            return {"PASS_THROUGH"}
        state = job.step()
        if state == RUNNING:
            context.window_manager.progress_update(int(1000 * job.progress[0]))
            _show_status(context, status_line(job))
            return {"PASS_THROUGH"}
        self._end_job(context)
        if state == CANCELLED:
            self.report({"WARNING"}, "Import cancelled: nothing was added")
            return {"CANCELLED"}
        if state == FAILED:
            self.report({"ERROR"}, _failure(job.current_path, job.error))
            return {"CANCELLED"}
        return self._finish(context, job.results)

    def cancel(self, context: bpy.types.Context) -> None:
        """Blender ends the operator (a file is loaded, the window closes): stop the job."""
        job = getattr(self, "_job", None)
        if job is not None:
            job.cancel()  # the worker stops at its next poll; it never touches bpy
            self._end_job(context)

    def _end_job(self, context: bpy.types.Context) -> None:
        wm = context.window_manager
        timer, self._timer = getattr(self, "_timer", None), None
        if timer is not None:
            wm.event_timer_remove(timer)
        wm.progress_end()
        _show_status(context, None)

    def _finish(
        self, context: bpy.types.Context, prepared: list[pipeline.PreparedVolume]
    ) -> set[str]:
        """Add an object for each prepared volume (all or none); select them."""
        try:
            add_volume_objects(context, prepared, self.storage, self.unit)
        except AddVolumeError as e:
            self.report({"ERROR"}, _failure(e.path, e.cause))
            return {"CANCELLED"}
        for line in map(pipeline.summary, prepared):
            self.report({"INFO"}, line)
        return {"FINISHED"}


class AddVolumeError(Exception):
    """Adding the object of ``path`` failed with ``cause``; nothing was left behind."""

    def __init__(self, path: str, cause: BaseException) -> None:
        super().__init__(str(cause))
        self.path, self.cause = path, cause


def add_volume_objects(
    context: bpy.types.Context,
    prepared: list[pipeline.PreparedVolume],
    storage_mode: str,
    unit: str,
) -> list[bpy.types.Object]:
    """Add an object for each prepared volume, select them and make the last one active.

    ``storage_mode`` is ``"EMBEDDED"`` or ``"SIDECAR"`` (a new ``.cvr`` is written beside
    the .blend unless the input is one), ``unit`` an item of ``formats.UNIT_ITEMS``.  All
    or nothing: on failure the objects and sidecar files made so far are removed and
    :class:`AddVolumeError` names the file (other exceptions propagate after the same
    clean-up).  Main thread only; both the synchronous and the background import end here.
    """
    errors = core_module("errors")
    created: list[tuple[bpy.types.Object, bpy.types.Mesh]] = []
    written: list[Path] = []
    path = prepared[0].source_path if prepared else ""
    try:
        for item in prepared:
            path = item.source_path
            sidecar = _sidecar_for(item, written) if storage_mode == "SIDECAR" else ""
            scale = unit_scale(unit, path, context.scene.unit_settings.scale_length)
            obj = create_volume_object(context, item, storage_mode, sidecar, scale)
            created.append((obj, obj.data))
    except (errors.CvrError, OSError, MemoryError) as e:
        _roll_back(created, written)
        raise AddVolumeError(path, e) from e
    except BaseException:
        _roll_back(created, written)
        raise
    for obj in context.view_layer.objects:  # a timer's context has no selected_objects
        obj.select_set(False)
    for obj, _mesh in created:
        obj.select_set(True)
    if created:
        context.view_layer.objects.active = created[-1][0]
    return [obj for obj, _mesh in created]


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


def _roll_back(created: list[tuple[bpy.types.Object, bpy.types.Mesh]], written: list[Path]) -> None:
    for obj, mesh in reversed(created):
        remove_volume_object(obj, mesh)
    for path in written:
        path.unlink(missing_ok=True)


def has_event_loop(context: bpy.types.Context) -> bool:
    """True when Blender runs its UI, so a modal job gets timer events."""
    return not bpy.app.background and context.window is not None


def status_line(job: ImportJob) -> str:
    """The status bar's text while ``job`` runs."""
    fraction, message = job.progress
    name = os.path.basename(job.current_path)
    if job.cancel_requested:
        return f"Importing {name}: cancelling..."
    count = len(job.requests)
    which = f" (file {job.index + 1} of {count})" if count > 1 else ""
    return f"Importing {name}{which}: {100 * fraction:.0f}%, {message}. Esc to cancel"


def _show_status(context: bpy.types.Context, text: str | None) -> None:
    workspace = context.workspace
    if workspace is not None:
        workspace.status_text_set(text)


def _failure(path: str, e: BaseException | None) -> str:
    return f"Cannot import {os.path.basename(path)}: {_message(e)}"


def _message(e: BaseException | None) -> str:
    if e is None:
        return "unknown error"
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
