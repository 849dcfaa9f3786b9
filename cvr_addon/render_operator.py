"""``bpy.ops.cvr.render``: render the scene's compressed volumes through the scene camera.

Run from a script (or in the background) the operator blocks and reports progress
through ``wm.progress_*``.  Invoked from the interface it renders in a worker
thread, keeps Blender responsive, and Esc cancels through the core's ``cancel``
callback.  Either way a failure (no camera, no volume, a missing sidecar, a
cancelled render) is an ERROR report and changes nothing: the images and files
are written only once the whole layer is rendered.
"""

from __future__ import annotations

import threading
import time

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import layers, scene_render
from ._core import core_module
from .outputs import DEFAULT_EXR
from .properties import path_options

__all__ = ["CVR_OT_render", "SCOPE_ITEMS"]

SCOPE_ITEMS = [
    ("VISIBLE", "Visible Volumes", "Every compressed volume visible in the view layer"),
    ("ACTIVE", "Active Volume", "The active object only"),
    ("RENDER_WITH_SCENE", "Render with Scene", "The volumes with Render with Scene on"),
]

_PROGRESS_STEPS = 1000


def _message(e: BaseException) -> str:
    if isinstance(e, MemoryError):
        return "not enough memory to render the volume layer"
    if isinstance(e, OSError):
        return f"{e.strerror or e}" + (f": {e.filename}" if e.filename else "")
    return str(e)


class CVR_OT_render(bpy.types.Operator):
    """Render the compressed volumes through the scene camera into the CVR layer
    (image "CVR Render" and an OpenEXR file)"""

    bl_idname = "cvr.render"
    bl_label = "Render Volume Layer"
    bl_options = {"REGISTER"}

    scope: EnumProperty(name="Volumes", items=SCOPE_ITEMS, default="VISIBLE")
    filepath: StringProperty(
        name="Output",
        description="OpenEXR file to write ('//' = the .blend's folder, or the temporary "
        "folder while the file is unsaved; '#' = frame number)",
        subtype="FILE_PATH",
        default=DEFAULT_EXR,
        options=path_options(),
    )
    write_png: BoolProperty(
        name="PNG Preview", description="Also write an 8-bit PNG preview", default=False
    )

    # -- shared ---------------------------------------------------------------------------

    def _prepare(self, context: bpy.types.Context):
        return scene_render.prepare(
            context.scene, context.view_layer, self.scope, self.filepath, self.write_png
        )

    def _done(self, outcome: scene_render.Outcome) -> set[str]:
        h, w = outcome.rgba.shape[:2]
        names = ", ".join(layer.name for layer in outcome.layers)
        self.report(
            {"INFO"},
            f"CVR layer {w}x{h} of {names} in {outcome.seconds:.2f} s -> {outcome.exr_path}",
        )
        return {"FINISHED"}

    def _fail(self, e: BaseException) -> set[str]:
        self.report({"ERROR"}, f"Cannot render the volume layer: {_message(e)}")
        return {"CANCELLED"}

    # -- blocking -------------------------------------------------------------------------

    def execute(self, context: bpy.types.Context) -> set[str]:
        errors = core_module("errors")
        wm = context.window_manager
        wm.progress_begin(0, _PROGRESS_STEPS)
        try:
            prepared = self._prepare(context)

            def progress(fraction: float, _message: str) -> None:
                wm.progress_update(int(_PROGRESS_STEPS * min(1.0, max(0.0, fraction))))

            outcome = scene_render.render(prepared, progress=progress)
        except (errors.CvrError, OSError, MemoryError) as e:
            return self._fail(e)
        finally:
            wm.progress_end()
        return self._done(outcome)

    # -- interactive ----------------------------------------------------------------------

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if context.window is None:  # no interface (background, bpy module)
            return self.execute(context)
        errors = core_module("errors")
        try:
            self._prepared = self._prepare(context)
        except (errors.CvrError, OSError, MemoryError) as e:
            return self._fail(e)
        self._cancel = threading.Event()
        self._fraction = 0.0
        self._result = None
        self._error = None
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._work, name="cvr-render", daemon=True)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, _PROGRESS_STEPS)
        self._thread.start()
        self.report({"INFO"}, "Rendering the volume layer (Esc to cancel)")
        return {"RUNNING_MODAL"}

    def _work(self) -> None:
        # Worker thread: pure NumPy on prepared jobs, never bpy.
        def progress(fraction: float, _message: str) -> None:
            self._fraction = fraction

        try:
            self._result = layers.render_all(
                self._prepared.jobs, progress=progress, cancel=self._cancel.is_set
            )
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            self._error = e

    def cancel(self, context: bpy.types.Context) -> None:
        """Blender ends the operator (its window closes, Blender quits): stop the worker
        quietly, leaving the images and files as they were."""
        self._cancel.set()
        self._thread.join(timeout=5.0)
        try:
            wm = context.window_manager
            wm.event_timer_remove(self._timer)
            wm.progress_end()
        except (ReferenceError, RuntimeError, AttributeError):
            pass  # the window manager is already gone

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if event.type == "ESC" and event.value == "PRESS":
            self._cancel.set()
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        wm = context.window_manager
        wm.progress_update(int(_PROGRESS_STEPS * min(1.0, max(0.0, self._fraction))))
        if self._thread.is_alive():
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        errors = core_module("errors")
        if self._error is not None:
            if isinstance(self._error, errors.CvrCancelled):
                self.report({"WARNING"}, "Volume layer render cancelled; nothing was changed")
                return {"CANCELLED"}
            if isinstance(self._error, (errors.CvrError, OSError, MemoryError)):
                return self._fail(self._error)
            raise self._error
        rgba, z, rendered = self._result
        try:
            outcome = scene_render.publish(
                self._prepared, rgba, z, rendered, time.perf_counter() - self._t0
            )
        except (errors.CvrError, OSError, MemoryError) as e:
            return self._fail(e)
        return self._done(outcome)
