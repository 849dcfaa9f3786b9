"""Render a scene's compressed volumes through its camera into the CVR layer.

Three steps, each usable on its own (the operator runs step 2 in a worker thread):

1. :func:`prepare` reads everything from Blender (camera, objects, stored bytes,
   transfer functions) into pure :class:`~cvr_addon.layers.VolumeJob` objects; it
   raises ``CvrError`` for a missing camera, no volume, a missing sidecar and the
   like, before anything is changed;
2. :func:`cvr_addon.layers.render_all` renders and composites them (no bpy);
3. :func:`publish` writes the OpenEXR (and PNG) file, then the images
   ``"CVR Render"`` (premultiplied RGBA) and ``"CVR Depth"`` (Blender Z in R, G and
   B, non-colour) that the compositor reads.  Files first: if writing fails the
   images are left as they were.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from . import layers, outputs, storage
from ._core import core_module
from .camera_map import ORTHO, PERSP, build_mapping, render_size
from .transfer_ramp import transfer_function

__all__ = [
    "IMAGE_NAME",
    "DEPTH_IMAGE_NAME",
    "SCOPES",
    "Prepared",
    "Outcome",
    "scene_camera",
    "volume_objects",
    "render_visible",
    "mapping_for",
    "prepare",
    "job_key",
    "publish",
    "render",
    "store_images",
    "clear_images",
    "render_size_of",
    "publish_empty",
]

IMAGE_NAME = "CVR Render"
DEPTH_IMAGE_NAME = "CVR Depth"
SCOPES = ("VISIBLE", "ACTIVE", "RENDER_WITH_SCENE")


def _errors():
    return core_module("errors")


@dataclass(frozen=True, eq=False)
class Prepared:
    """Everything :func:`publish` needs besides the pixels."""

    jobs: list
    exr_path: Path
    png_path: Path | None
    frame: int
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Outcome:
    """A finished volume layer."""

    rgba: np.ndarray
    z: np.ndarray
    layers: list
    seconds: float
    exr_path: Path
    png_path: Path | None
    attributes: dict


def scene_camera(scene: bpy.types.Scene) -> bpy.types.Object:
    """The scene camera; ``CvrInputError`` when there is none or it cannot be used."""
    cam = scene.camera
    if cam is None:
        raise _errors().CvrInputError(
            f"scene '{scene.name}' has no camera: add one and make it active"
        )
    if cam.type != "CAMERA":
        raise _errors().CvrInputError(f"the scene camera '{cam.name}' is not a camera object")
    if cam.data.type not in (ORTHO, PERSP):
        kind = "panoramic" if cam.data.type == "PANO" else cam.data.type.lower()
        raise _errors().CvrSettingsError(
            f"camera '{cam.name}' is {kind}: only perspective and orthographic cameras "
            "are supported"
        )
    return cam


def _layer_collection_visible(lc, obj) -> bool:
    """Whether ``obj`` is reached through ``lc`` with no excluded or render-hidden step."""
    if lc.exclude or lc.collection.hide_render:
        return False
    if obj.name in lc.collection.objects:
        return True
    return any(_layer_collection_visible(child, obj) for child in lc.children)


def render_visible(scene: bpy.types.Scene, obj, depsgraph=None) -> bool:
    """Whether a scene render shows ``obj``.

    With a render depsgraph (``depsgraph.mode == "RENDER"``, the one a frame-change
    handler gets during a render job): ``obj`` is among its evaluated objects, which
    applies the frame's animated visibility.  Otherwise from the original data: the
    object's camera icon (``hide_render``), and in some view layer that renders
    (``use``) a path of collections to it that are neither excluded from the view layer
    nor disabled for renders.
    """
    if depsgraph is not None and getattr(depsgraph, "mode", "") == "RENDER":
        names = {o.original.name for o in depsgraph.objects}
        return obj.name in names and not obj.evaluated_get(depsgraph).hide_render
    if obj.hide_render:
        return False
    if obj.name in scene.collection.objects:
        return any(vl.use for vl in scene.view_layers)
    for vl in scene.view_layers:
        if vl.use and any(_layer_collection_visible(c, obj) for c in vl.layer_collection.children):
            return True
    return False


def volume_objects(
    scene: bpy.types.Scene,
    view_layer: bpy.types.ViewLayer | None,
    scope: str,
    depsgraph=None,
    allow_none: bool = False,
) -> list[bpy.types.Object]:
    """The CVR objects to render, in name order.

    ``VISIBLE``: those visible in the view layer; ``ACTIVE``: the active object;
    ``RENDER_WITH_SCENE``: those of the scene with *Render with Scene* on that the scene
    render shows (:func:`render_visible`, with ``depsgraph`` when given).  No object is a
    ``CvrInputError`` unless ``allow_none``.
    """
    errors = _errors()
    if scope not in SCOPES:
        raise errors.CvrSettingsError(f"scope must be one of {SCOPES}, got {scope!r}")
    if scope == "ACTIVE":
        obj = view_layer.objects.active if view_layer is not None else None
        if obj is None or not obj.cvr.is_cvr:
            raise errors.CvrInputError("the active object is not a compressed volume")
        return [obj]
    if scope == "RENDER_WITH_SCENE":
        objs = [
            o
            for o in scene.objects
            if o.cvr.is_cvr and o.cvr.render_with_scene and render_visible(scene, o, depsgraph)
        ]
    else:
        pool = view_layer.objects if view_layer is not None else scene.objects
        objs = [
            o
            for o in pool
            if o.cvr.is_cvr and (view_layer is None or o.visible_get(view_layer=view_layer))
        ]
    if not objs and not allow_none:
        what = "with Render with Scene on" if scope == "RENDER_WITH_SCENE" else "visible"
        raise errors.CvrInputError(f"there is no compressed volume {what} in scene '{scene.name}'")
    return sorted(objs, key=lambda o: o.name)


def mapping_for(scene: bpy.types.Scene, camera: bpy.types.Object, obj, shape, spacing):
    """The :class:`~cvr_addon.camera_map.ViewMapping` of ``camera`` for volume object ``obj``."""
    w, h = render_size_of(scene)
    frame = [tuple(v) for v in camera.data.view_frame(scene=scene)]
    return build_mapping(
        np.array(camera.matrix_world),
        frame,
        camera.data.type,
        w,
        h,
        np.array(obj.matrix_world),
        shape,
        spacing,
    )


def _job(scene, camera, obj, depsgraph=None) -> layers.VolumeJob:
    resample = getattr(getattr(scene, "cvr", None), "resample_magnified", True)
    cv = storage.load_compressed_cached(obj)  # the bytes live on the original data
    # Transforms and settings as evaluated for the frame (animation, drivers, parents).
    ev = obj.evaluated_get(depsgraph) if depsgraph is not None else obj
    mapping = mapping_for(scene, camera, ev, cv.shape, cv.spacing)
    s = ev.cvr
    return layers.VolumeJob(
        name=obj.name,
        compressed=cv,
        mapping=mapping,
        tf=transfer_function(ev),
        method=s.method,
        quality=s.quality,
        source=Path(s.source_path).name if s.source_path else obj.name,
        min_footprint=layers.DEFAULT_MIN_FOOTPRINT if resample else None,
    )


def _output_paths(scene, filepath: str, write_png: bool) -> tuple[Path, Path | None]:
    path = outputs.resolve_path(filepath, bpy.data.filepath, bpy.app.tempdir or None)
    exr_path = outputs.frame_path(path, scene.frame_current)
    return exr_path, (outputs.png_path_for(exr_path) if write_png else None)


def prepare(
    scene: bpy.types.Scene,
    view_layer: bpy.types.ViewLayer | None,
    scope: str = "VISIBLE",
    filepath: str = "",
    write_png: bool = False,
    depsgraph=None,
    skip_unreadable: bool = False,
) -> Prepared:
    """Read the scene into render jobs and resolve the output paths (changes nothing).

    With a ``depsgraph`` (the render's, in a frame-change handler) camera and object
    transforms, settings and render visibility are taken from its evaluated copies.
    A volume whose data cannot be read (a missing or damaged sidecar, say) raises its
    ``CvrError``; with ``skip_unreadable`` it is left out instead and the message kept
    in :attr:`Prepared.warnings`, and no volume at all gives a Prepared without jobs.
    """
    camera = scene_camera(scene)
    if depsgraph is not None:
        camera = camera.evaluated_get(depsgraph)
    objs = volume_objects(scene, view_layer, scope, depsgraph, allow_none=skip_unreadable)
    jobs, warnings = [], []
    for obj in objs:
        try:
            jobs.append(_job(scene, camera, obj, depsgraph))
        except _errors().CvrError as e:
            msg = str(e)
            if obj.name not in msg:
                msg = f"'{obj.name}': {msg}"
            if not skip_unreadable:
                raise type(e)(msg) from None
            warnings.append(f"volume {msg}; rendered without it")
    exr_path, png = _output_paths(scene, filepath, write_png)
    return Prepared(jobs, exr_path, png, scene.frame_current, tuple(warnings))


def job_key(prepared: Prepared) -> tuple:
    """Everything the layer's pixels and files depend on (to skip identical re-renders)."""
    parts = []
    for job in prepared.jobs:
        tf = job.tf
        tables = b"" if tf.opacity_table is None else tf.opacity_table.tobytes()
        if tf.color_table is not None:
            tables += tf.color_table.tobytes()
        parts.append(
            (
                job.name,
                id(job.compressed),
                job.mapping.pixel_to_index.tobytes(),
                job.mapping.width,
                job.mapping.height,
                tf.describe(),
                tables,
                job.method,
                job.quality,
                job.min_footprint,
            )
        )
    return (
        prepared.frame,
        str(prepared.exr_path),
        str(prepared.png_path),
        tuple(parts),
        prepared.warnings,
    )


def _write_files(prepared: Prepared, rgba, z, attrs) -> None:
    # The NumPy writer: the OpenEXR package would load a second OpenEXR library into
    # Blender beside its own.
    exr, png = core_module("image.exr_numpy"), core_module("image.png")
    errors = _errors()
    try:
        prepared.exr_path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise errors.CvrSettingsError(
            f"cannot create the output folder {prepared.exr_path.parent}: {e.strerror or e}"
        ) from None
    # One unit: a kill never leaves the new EXR beside the previous frame's PNG.
    with core_module("files.atomic").atomic_batch():
        exr.write_exr(
            prepared.exr_path, rgba, depth=layers.exr_depth(z), attributes=attrs, multilayer=True
        )
        if prepared.png_path is not None:
            if prepared.jobs and all(job.tf.kind == "xray" for job in prepared.jobs):
                # An X-ray image is emission only: shown over black, at an automatic exposure.
                flat = rgba.copy()
                flat[..., 3] = 1.0
                png.write_png(prepared.png_path, flat, exposure="auto")
            else:
                png.write_png(prepared.png_path, rgba)


def _image(name: str, width: int, height: int, is_data: bool, empty) -> bpy.types.Image:
    img = bpy.data.images.get(name)
    if img is not None and img.source != "GENERATED":
        raise _errors().CvrSettingsError(
            f"image '{name}' is not a generated image: rename or delete it, it is reserved "
            "for the CVR layer"
        )
    if img is None:
        img = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    elif tuple(img.size) != (width, height) or not img.use_generated_float:
        img.use_generated_float = True
        img.generated_width, img.generated_height = width, height
        img.scale(width, height)
    img.alpha_mode = "PREMUL"
    img.colorspace_settings.is_data = is_data
    # What Blender regenerates the image with when a saved .blend is opened (the pixels
    # of a generated image are not saved): an empty layer, never opaque black.
    if tuple(img.generated_color) != tuple(empty):
        img.generated_color = empty
    return img


def _fill(img: bpy.types.Image, pixels_top_down: np.ndarray) -> None:
    # Blender's image rows start at the bottom.
    flat = np.ascontiguousarray(pixels_top_down[::-1], dtype=np.float32).ravel()
    img.pixels.foreach_set(flat)
    img.update()


def store_images(rgba: np.ndarray, z: np.ndarray) -> tuple[bpy.types.Image, bpy.types.Image]:
    """Write the layer into the ``CVR Render`` and ``CVR Depth`` images (created if missing)."""
    h, w = rgba.shape[:2]
    img = _image(IMAGE_NAME, w, h, False, (0.0, 0.0, 0.0, 0.0))
    e = layers.EMPTY_Z
    dimg = _image(DEPTH_IMAGE_NAME, w, h, True, (e, e, e, 1.0))
    _fill(img, rgba)
    d = layers.exr_depth(z)
    _fill(dimg, np.stack([d, d, d, np.ones_like(d)], axis=-1))
    return img, dimg


def clear_images() -> None:
    """Make existing CVR layer images transparent and far away (after a failed render)."""
    img = bpy.data.images.get(IMAGE_NAME)
    if img is not None and img.source == "GENERATED":
        img.pixels.foreach_set(np.zeros(len(img.pixels), np.float32))
        img.update()
    dimg = bpy.data.images.get(DEPTH_IMAGE_NAME)
    if dimg is not None and dimg.source == "GENERATED":
        d = np.full((len(dimg.pixels) // 4, 4), layers.EMPTY_Z, np.float32)
        d[:, 3] = 1.0
        dimg.pixels.foreach_set(d.ravel())
        dimg.update()


def _reload_file_images(path: Path) -> None:
    """Reload images that show the file just written (Setup Compositing's file source)."""
    target = str(path.resolve())
    for img in bpy.data.images:
        if img.source == "FILE" and img.filepath:
            try:
                same = str(Path(bpy.path.abspath(img.filepath, library=img.library)).resolve())
            except (OSError, ValueError):
                continue
            if same == target:
                img.reload()


def publish(prepared: Prepared, rgba, z, rendered_layers, seconds: float) -> Outcome:
    """Write the files, then the images; returns the :class:`Outcome`."""
    attrs = layers.exr_attributes(prepared.jobs, rendered_layers, seconds, prepared.frame)
    if prepared.warnings:
        attrs["cvr.warnings"] = "; ".join(prepared.warnings)
    _write_files(prepared, rgba, z, attrs)
    store_images(rgba, z)
    _reload_file_images(prepared.exr_path)
    return Outcome(
        rgba, z, list(rendered_layers), seconds, prepared.exr_path, prepared.png_path, attrs
    )


def render_size_of(scene: bpy.types.Scene) -> tuple[int, int]:
    """``(width, height)`` in pixels of the scene's render (resolution times percentage)."""
    r = scene.render
    return render_size(r.resolution_x, r.resolution_y, r.resolution_percentage)


def publish_empty(prepared: Prepared, scene: bpy.types.Scene) -> Outcome:
    """An empty layer (transparent, depth :data:`~cvr_addon.layers.EMPTY_Z`) of the render
    size, written like a rendered one: the frame shows no volume, not a stale one."""
    w, h = render_size_of(scene)
    rgba = np.zeros((h, w, 4), np.float32)
    z = np.full((h, w), np.inf, np.float32)
    attrs = {"cvr.frame": int(prepared.frame), "cvr.volumes": "[]"}
    if prepared.warnings:
        attrs["cvr.warnings"] = "; ".join(prepared.warnings)
    _write_files(prepared, rgba, z, attrs)
    store_images(rgba, z)
    _reload_file_images(prepared.exr_path)
    return Outcome(rgba, z, [], 0.0, prepared.exr_path, prepared.png_path, attrs)


def render(prepared: Prepared, progress=None, cancel=None) -> Outcome:
    """Steps 2 and 3 in one go (blocking)."""
    t0 = time.perf_counter()
    rgba, z, rendered = layers.render_all(prepared.jobs, progress, cancel)
    return publish(prepared, rgba, z, rendered, time.perf_counter() - t0)
