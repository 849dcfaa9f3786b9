"""Render handlers: render the CVR layer before every scene render (F12, animations);
and one viewport handler, after each depsgraph update, that keeps the viewport previews in
step with edits inside their colour ramps (:func:`cvr_addon.preview.follow_ramps`).

Registered with the add-on (and removed with it), all persistent across file
loads.  They do nothing unless the scene keeps a volume layer (:func:`engaged`:
*Layer Follows Scene*, which Setup Compositing turns on, or a volume with *Render
with Scene* on).  Then, for every frame, the layer is made from the volumes with
*Render with Scene* on that this render shows (the camera icon, collections
disabled for renders or excluded from the view layer, animated visibility:
:func:`cvr_addon.scene_render.render_visible`), rendered through the scene camera,
its OpenEXR file written (``scene.cvr.output_path``, ``#`` = frame number) and the
``CVR Render``/``CVR Depth`` images the compositor reads are filled
(:mod:`cvr_addon.compositing`).  When the render shows no volume (all deleted or
hidden) the layer is empty, so the frame is the scene's own render.

When, measured with Blender 5.0: for every frame of a render job ``render_pre``
fires first, then ``frame_change_post`` with the render's depsgraph evaluated at
that frame, then the frame is rendered and composited.  ``render_pre`` still sees
the objects where they were before the job (animation is not evaluated on the
original data during an animation render), so:

* ``render_pre`` renders the layer from the original data (correct for F12 on the
  current frame, and a fallback should a Blender version not call the frame
  handler);
* ``frame_change_post`` (only between ``render_init`` and ``render_complete`` /
  ``render_cancel``) renders it again from the evaluated depsgraph, unless the
  result would be the same (same frame, matrices, settings and volumes).

A handler cannot add to an operator's report.  A volume that cannot be read (a
missing or damaged sidecar) is left out of the frame, which still renders; the
warning is printed to the console, kept in ``scene.cvr.last_error`` (shown in the
panels), written into the layer file (``cvr.warnings``) and into the rendered
image's metadata (the render's ``Note``, restored when the job ends).  A layer that
cannot be made at all (no camera) is reported the same way and the layer images
are emptied, so that no stale volume is composited.
"""

from __future__ import annotations

import sys

import bpy
import numpy as np
from bpy.app.handlers import persistent

from . import scene_render
from ._core import core_module

__all__ = ["HANDLERS", "register", "unregister", "registered", "render_layer", "engaged"]

_state: dict = {"job": False, "key": None, "note": None}


def engaged(scene: bpy.types.Scene) -> bool:
    """Whether scene renders keep the volume layer: *Layer Follows Scene* is on, or some
    volume of the scene has *Render with Scene* on (whether the render shows it or not)."""
    if getattr(scene.cvr, "layer_with_scene", False):
        return True
    return any(o.cvr.is_cvr and o.cvr.render_with_scene for o in scene.objects)


def _blank_images(scene: bpy.types.Scene) -> None:
    """Empty CVR images of the render size (when they exist), so no stale volume shows."""
    if bpy.data.images.get(scene_render.IMAGE_NAME) is None:
        return
    try:
        w, h = scene_render.render_size_of(scene)
    except core_module("errors").CvrError:
        scene_render.clear_images()
        return
    scene_render.store_images(np.zeros((h, w, 4), np.float32), np.full((h, w), np.inf, np.float32))


def _set_note(scene: bpy.types.Scene, warnings: tuple[str, ...]) -> None:
    """The render's metadata note (``Note`` in the written image): the user's own note,
    plus this frame's CVR warnings; restored when the render job ends."""
    r = scene.render
    if _state["note"] is None:
        if not warnings:
            return
        _state["note"] = (r.use_stamp_note, r.stamp_note_text)
    use, text = _state["note"]
    if warnings:
        own = f"{text} | " if use and text else ""
        r.use_stamp_note = True
        r.stamp_note_text = own + "CVR warning: " + "; ".join(warnings)
    else:
        r.use_stamp_note, r.stamp_note_text = use, text


def _restore_note(scene) -> None:
    if _state["note"] is not None and scene is not None:
        try:
            scene.render.use_stamp_note, scene.render.stamp_note_text = _state["note"]
        except ReferenceError:
            pass
    _state["note"] = None


def _report(scene: bpy.types.Scene, warnings: tuple[str, ...]) -> None:
    message = "; ".join(warnings)
    if message:
        print(f"CVR warning: {message}", file=sys.stderr)
    if scene.cvr.last_error != message:
        scene.cvr.last_error = message
    _set_note(scene, warnings)


def render_layer(scene: bpy.types.Scene, depsgraph=None) -> bool:
    """Render the volume layer of ``scene`` now, from the volumes the render shows.

    A volume that cannot be read is left out with a warning (console, ``last_error``,
    the layer's ``cvr.warnings`` and the render's metadata note); no volume gives an
    empty layer.  Returns False (``last_error`` set, images emptied) when no layer
    could be made at all (no camera, say).
    """
    errors = core_module("errors")
    try:
        prepared = scene_render.prepare(
            scene,
            None,
            "RENDER_WITH_SCENE",
            scene.cvr.output_path,
            scene.cvr.write_png,
            depsgraph=depsgraph,
            skip_unreadable=True,
        )
        key = scene_render.job_key(prepared)
        if key != _state["key"]:
            if prepared.jobs:
                scene_render.render(prepared)
            else:
                scene_render.publish_empty(prepared, scene)
            _state["key"] = key
    except (errors.CvrError, OSError, MemoryError) as e:
        message = str(e) or type(e).__name__
        print(f"CVR: the volume layer was not rendered: {message}", file=sys.stderr)
        scene.cvr.last_error = message
        _set_note(scene, (f"the volume layer was not rendered: {message}",))
        _blank_images(scene)
        _state["key"] = None
        return False
    _report(scene, prepared.warnings)
    return True


def _usable(scene) -> bool:
    try:
        return scene is not None and hasattr(scene, "cvr") and engaged(scene)
    except ReferenceError:  # the scene is being freed (Blender quitting)
        return False


@persistent
def cvr_render_init(scene: bpy.types.Scene, *_args) -> None:
    _state.update(job=True, key=None)


@persistent
def cvr_render_pre(scene: bpy.types.Scene, *_args) -> None:
    """Render the layer from the scene as it is (see the module docstring)."""
    if _usable(scene):
        render_layer(scene)


@persistent
def cvr_frame_change_post(scene: bpy.types.Scene, depsgraph=None, *_args) -> None:
    """During a render job: render the layer from the frame's evaluated depsgraph."""
    if _state["job"] and depsgraph is not None and _usable(scene):
        render_layer(scene, depsgraph)


@persistent
def cvr_render_end(scene: bpy.types.Scene, *_args) -> None:
    _restore_note(scene)
    _state.update(job=False, key=None)


@persistent
def cvr_depsgraph_post(scene: bpy.types.Scene, depsgraph=None, *_args) -> None:
    """Outside render jobs: refresh the previews whose colour ramp (a texture this update
    changed) was edited."""
    if _state["job"] or depsgraph is None:
        return
    textures = {u.id.name for u in depsgraph.updates if isinstance(u.id, bpy.types.Texture)}
    if textures:
        from .preview import follow_ramps

        follow_ramps(textures)


#: (handler list name in bpy.app.handlers, function)
HANDLERS = (
    ("depsgraph_update_post", cvr_depsgraph_post),
    ("render_init", cvr_render_init),
    ("render_pre", cvr_render_pre),
    ("frame_change_post", cvr_frame_change_post),
    ("render_complete", cvr_render_end),
    ("render_cancel", cvr_render_end),
)


def _ours(func) -> bool:
    # Also matches a copy left by an earlier load of the add-on (same module and name).
    names = {f.__qualname__ for _list, f in HANDLERS}
    return getattr(func, "__module__", "") == __name__ and (
        getattr(func, "__qualname__", "") in names
    )


def registered() -> list:
    """``(list name, function)`` of this module's handlers currently registered."""
    out = []
    for list_name, _func in HANDLERS:
        out += [(list_name, f) for f in getattr(bpy.app.handlers, list_name) if _ours(f)]
    return out


def register() -> None:
    for list_name, func in HANDLERS:
        handlers = getattr(bpy.app.handlers, list_name)
        if func not in handlers:
            handlers.append(func)


def unregister() -> None:
    for list_name, func in registered():
        getattr(bpy.app.handlers, list_name).remove(func)
    _state.update(job=False, key=None, note=None)
